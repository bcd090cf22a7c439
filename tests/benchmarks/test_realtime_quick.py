"""The real-time benchmark's quick mode runs end to end and reports every part it measures."""

import json

import pytest
from benchmark_test_utils import run_script


@pytest.mark.slow  # about 3 CPU minutes: three agents, five samplers, 30 evaluations
def test_realtime_quick_mode_writes_latencies_curves_and_jerk(tmp_path):
    run_script("realtime.py", "--quick", "--out", str(tmp_path))
    data = json.loads((tmp_path / "realtime_quick.json").read_text())
    assert set(data["latency_ms"]) == {
        "COT euler-1", "COT midpoint-2", "CFM midpoint-4", "DP ddim-20", "DP ddim-100"
    }  # fmt: skip
    joins = {(r["sampler"], r["join"]) for r in data["results"]}
    assert {("COT midpoint-2", j) for j in ("switch", "ensemble", "rtc", "best_of_n")} <= joins
    for row in data["results"]:
        assert 0 <= row["coverage"] <= 1 and row["jerk_max"] >= row["jerk_mean"] >= 0
    text = (tmp_path / "realtime_quick.md").read_text()
    assert "Does COT keep its d = 0 success up to d = 4?" in text
    assert (tmp_path / "realtime_quick.png").stat().st_size > 0
    # Resumable: a second call finds every cell cached and evaluates nothing.
    again = run_script("realtime.py", "--quick", "--out", str(tmp_path))
    assert "coverage" not in again.stdout.split("size tiny")[-1]
