"""The documentation site builds with ``--strict``: a broken link, a missing page or an API
reference to a name that no longer exists fails here, not on a reader's screen. The README,
outside the site, links into it: its links must resolve too."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: A markdown link's target: ``[text](target)`` or ``[text](target#anchor)``.
LINK = re.compile(r"\]\(([^)#\s]*)(?:#[^)\s]*)?\)")


def test_site_builds_strict_with_the_api_reference_and_cli_help(tmp_path):
    for package in ("mkdocs", "mkdocstrings", "material"):
        pytest.importorskip(
            package, reason="the docs extra is not installed: pip install -e '.[docs]'"
        )
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    # The reference is generated from the docstrings: the agents' inherited API is on the page.
    agents = (site / "api" / "agents" / "index.html").read_text()
    for name in ("agents.CotAgent.learn", "agents.CotAgent.predict", "agents.DiffusionAgent"):
        assert f'id="{name}"' in agents, name
    # The command-line page is the parser's own help, one section per subcommand.
    cli = (site / "cli" / "index.html").read_text()
    for verb in ("collect", "train", "eval", "export", "serve", "bench", "quickstart"):
        assert f"usage: cot-gym {verb}" in cli, verb
    # Every results page is reachable from the site.
    for page in (ROOT / "docs" / "results").glob("*.md"):
        assert (site / "results" / page.stem / "index.html").is_file(), page.name


def test_readme_links_resolve_to_files_of_the_repository():
    targets = [t for t in LINK.findall((ROOT / "README.md").read_text()) if t]
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert local, "the README links to no file of the repository"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_the_results_index_links_every_results_file():
    index = (ROOT / "docs" / "results.md").read_text()
    linked = {Path(t).name for t in LINK.findall(index) if t.startswith("results/")}
    files = {p.name for p in (ROOT / "docs" / "results").glob("*.md")}
    assert files <= linked, f"docs/results.md does not list {sorted(files - linked)}"
