"""The command line of the scripts that rewrite generated blocks of README.md
(parameter_tables.py, readme_figures.py): rewrite the file, or --check that it is current."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

README = Path(__file__).resolve().parents[1] / "README.md"


def main(render: Callable[[str], str], description: str, what: str, script: str,
         argv: list[str] | None = None) -> int:
    """`render` maps the README's text to the regenerated text; `what` names the blocks in
    the message a stale README gets, `script` the command that regenerates them."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--check", action="store_true", help="only check; exit 1 if README.md is out of date")
    args = parser.parse_args(argv)
    text = README.read_text()
    rendered = render(text)
    if args.check:
        if rendered != text:
            print(f"README.md's {what} are out of date: run python {script} (or make readme)", file=sys.stderr)
            return 1
        return 0
    README.write_text(rendered)
    return 0
