"""Results files name paths relative to the repository, so they read the same in any checkout."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_common():
    path = ROOT / "benchmarks" / "_common.py"
    spec = importlib.util.spec_from_file_location("bench_common", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_paths_inside_the_repository_are_written_relative_to_it(tmp_path, monkeypatch):
    common = load_common()
    assert common.repo_relative(ROOT / "runs" / "clusters") == "runs/clusters"
    monkeypatch.chdir(ROOT / "docs")  # a relative path is resolved from the working directory
    assert common.repo_relative(Path("..") / "runs" / "x") == "runs/x"
    # Outside the repository there is nothing to be relative to: the path stays whole.
    assert common.repo_relative(tmp_path / "q") == str((tmp_path / "q").resolve())


def test_committed_results_name_no_absolute_path_of_this_checkout():
    root = str(ROOT)
    offending = [
        path.relative_to(ROOT).as_posix()
        for path in sorted((ROOT / "docs" / "results").glob("*"))
        if path.suffix in (".md", ".json") and root in path.read_text()
    ]
    assert not offending, f"absolute paths of {root} in {offending}"
