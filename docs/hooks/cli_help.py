"""MkDocs hook: the command-line reference is the parser's own ``--help``, so it cannot go stale.

A page line ``<!-- cot-gym help -->`` becomes the top-level help followed by each subcommand's,
rendered by `cot_gym.cli.build_parser` at build time.
"""

from __future__ import annotations

import argparse
import os

MARKER = "<!-- cot-gym help -->"
#: argparse wraps help to the terminal's width; a fixed one keeps the page the same everywhere.
WIDTH = "100"


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def cli_reference() -> str:
    """Markdown: the ``cot-gym --help`` text, then one section per subcommand."""
    from cot_gym.cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        parser = build_parser()
        parts = [f"```text\n{parser.format_help().rstrip()}\n```"]
        for name, sub in _subcommands(parser).items():
            parts.append(f"## `cot-gym {name}`\n\n```text\n{sub.format_help().rstrip()}\n```")
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return "\n\n".join(parts)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, cli_reference())
