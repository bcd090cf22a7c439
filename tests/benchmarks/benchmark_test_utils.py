"""Run a benchmark script as a user would: a subprocess from the repository root."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_script(
    script: str, *args: str, timeout: int = 900, check: bool = True, one_thread: bool = True
) -> subprocess.CompletedProcess:
    """``python benchmarks/<script> <args>``; with ``check``, a non-zero exit fails the test
    with the tail of its output. ``one_thread`` sets ``OMP_NUM_THREADS=1``, as the scripts'
    own training runs are launched (their jobs share the cores)."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, **({"OMP_NUM_THREADS": "1"} if one_thread else {})},
    )
    if check:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result
