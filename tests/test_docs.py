"""The documentation site builds with ``--strict``: a broken link, a missing page or an API
reference to a name that no longer exists fails here, not on a reader's screen."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("mkdocs", reason="the docs extra is not installed: pip install -e '.[docs]'")
pytest.importorskip("mkdocstrings", reason="the docs extra is not installed")
pytest.importorskip("material", reason="the docs extra is not installed")


def test_site_builds_strict_with_the_api_reference_and_cli_help(tmp_path):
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
    for verb in ("collect", "train", "eval", "export", "bench", "quickstart"):
        assert f"usage: cot-gym {verb}" in cli, verb
    # Every results page is reachable from the site.
    for page in (ROOT / "docs" / "results").glob("*.md"):
        assert (site / "results" / page.stem / "index.html").is_file(), page.name
