"""The toy benchmark's quick mode reproduces the paper's ordering (it exits 1 otherwise)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_toy_quick_mode_shows_cot_below_ot_and_independent(tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "toy.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    results = json.loads((tmp_path / "toy_quick.json").read_text())
    assert results["ordering_failures"] == []
    for task in ("moons", "fork"):
        cot = results["tasks"][task]["COT"][0]["euler-1"]
        independent = results["tasks"][task]["I-CFM"][0]["euler-1"]
        assert cot < 0.3 * independent
    assert (tmp_path / "toy_quick.md").read_text().startswith("# Toy benchmark")
