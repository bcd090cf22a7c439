"""The toy benchmark's quick mode reproduces the paper's ordering (it exits 1 otherwise)."""

import json

from benchmark_test_utils import run_script


def test_toy_quick_mode_shows_cot_below_ot_and_independent(tmp_path):
    run_script("toy.py", "--quick", "--out", str(tmp_path), one_thread=False)
    results = json.loads((tmp_path / "toy_quick.json").read_text())
    assert results["ordering_failures"] == []
    for task in ("moons", "fork"):
        cot = results["tasks"][task]["COT"][0]["euler-1"]
        independent = results["tasks"][task]["I-CFM"][0]["euler-1"]
        assert cot < 0.3 * independent
    assert (tmp_path / "toy_quick.md").read_text().startswith("# Toy benchmark")
