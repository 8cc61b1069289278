"""The command line of the scripts that rewrite generated blocks of the documents, README.md
and docs/*.md (parameter_tables.py, readme_figures.py): rewrite them, or --check that they
are current. A block may sit in any document; the scripts see them as one text (joined by
DOCUMENT_BREAK), so that "no block for X" is checked across all of them."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCUMENT_BREAK = "\n<!-- rigsplat: the next document starts here -->\n"


def documents() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def read_documents() -> str:
    """Every document's text, joined by DOCUMENT_BREAK (what render functions take)."""
    return DOCUMENT_BREAK.join(path.read_text() for path in documents())


def write_documents(text: str) -> None:
    parts = text.split(DOCUMENT_BREAK)
    paths = documents()
    if len(parts) != len(paths):
        raise SystemExit("a generated block swallowed a document break")
    for path, part in zip(paths, parts):
        if path.read_text() != part:
            path.write_text(part)


def main(render: Callable[[str], str], description: str, what: str, script: str,
         argv: list[str] | None = None) -> int:
    """`render` maps the documents' text to the regenerated text; `what` names the blocks in
    the message a stale document gets, `script` the command that regenerates them."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--check", action="store_true", help="only check; exit 1 if a document is out of date")
    args = parser.parse_args(argv)
    text = read_documents()
    rendered = render(text)
    if args.check:
        if rendered != text:
            print(f"the documents' {what} are out of date: run python {script} (or make readme)", file=sys.stderr)
            return 1
        return 0
    write_documents(rendered)
    return 0
