"""The serving benchmark runs end to end: every transport timed, the served agent's chunks
equal to the in-process ones, its added time and stages reported."""

import json

from benchmark_test_utils import run_script


def test_serving_benchmark_times_each_transport_and_the_served_agent(tmp_path):
    run_script("serving.py", "--calls", "10", "--warmup", "2", "--block", "5",
               "--out", str(tmp_path), timeout=600)  # fmt: skip
    result = json.loads((tmp_path / "serving.json").read_text())
    for row in result["transports"]:
        assert "skipped" in row or row["n"] == 10, row
    assert result["transports"][0]["transport"] == "websockets" and "n" in result["transports"][0]
    overhead = result["overhead"]
    assert overhead["chunks_equal_within_1e-5"]
    assert overhead["served"]["n"] == overhead["on_server"]["n"] == 10
    assert 0 < overhead["on_server"]["median_us"] < overhead["served"]["median_us"]
    report = (tmp_path / "serving.md").read_text()
    assert "**added by the server**" in report and "## Notes" in report
