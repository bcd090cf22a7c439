"""Run the notebooks top to bottom at their full budget and save them with their outputs.

The notebooks are committed executed, figures included, so they read without running;
after a change to a notebook or to what it plots, run (from the repository root)

    python notebooks/execute.py                     # every notebook
    python notebooks/execute.py quickstart realtime # some of them

Each runs in ``notebooks/`` with one torch thread; what a notebook trains goes to a
temporary folder (``COT_GYM_NOTEBOOK_OUT``), not into the checkout. Outputs that only say
something about this machine (absolute paths in warnings of the kernel's environment) are
dropped before saving, and a progress bar is kept as its last state.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import time
from pathlib import Path

import nbclient
import nbformat

NOTEBOOKS = Path(__file__).resolve().parent
#: stderr text that describes the kernel's environment, not the notebook's work.
ENVIRONMENT_NOISE = re.compile(r"TqdmWarning: IProgress not found")


def as_committed(notebook: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """``notebook`` without the stderr outputs that match :data:`ENVIRONMENT_NOISE`."""
    for cell in notebook.cells:
        if cell.cell_type == "code":
            cell.outputs = [
                o
                for o in cell.outputs
                if not (
                    o.output_type == "stream"
                    and o.name == "stderr"
                    and ENVIRONMENT_NOISE.search(o.text)
                )
            ]
    return notebook


def execute(path: Path, timeout_s: int = 3600) -> float:
    """Execute the notebook at ``path`` in place at its full budget; returns wall seconds."""
    notebook = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        os.environ["COT_GYM_NOTEBOOK_OUT"] = str(Path(out) / "run")
        # coalesce_streams joins a cell's stream messages and applies their carriage
        # returns: a progress bar is kept as its last state, not one output per update.
        client = nbclient.NotebookClient(
            notebook, timeout=timeout_s, kernel_name="python3", coalesce_streams=True,
            resources={"metadata": {"path": str(NOTEBOOKS)}},
        )  # fmt: skip
        client.execute()
    nbformat.write(as_committed(notebook), path)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("names", nargs="*", help="notebook names without .ipynb (default: all)")
    args = parser.parse_args(argv)
    found = {p.stem: p for p in sorted(NOTEBOOKS.glob("*.ipynb"))}
    unknown = sorted(set(args.names) - set(found))
    if unknown:
        parser.error(f"no notebook named {unknown}; there are {sorted(found)}")
    os.environ.pop("COT_GYM_NOTEBOOK_BUDGET", None)  # the full budget
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for name in args.names or list(found):
        print(f"{name}: {execute(found[name]):.0f} s", flush=True)


if __name__ == "__main__":
    main()
