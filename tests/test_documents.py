"""The documents a newcomer reads: a short README that starts with the two commands, and
links that lead somewhere."""
from __future__ import annotations

import re

from tests.helpers import load_script
from tests.ros_processes import REPO

BLOCKS = load_script("readme_blocks")
LINK = re.compile(r"\]\(([^)\s]+)\)")
MAX_README_LINES = 300


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def test_the_readme_is_short_and_starts_with_the_two_commands():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= MAX_README_LINES
    commands = [line.split("#")[0].strip() for line in text.split("```sh\n", 1)[1].split("```")[0].splitlines()]
    assert commands == ["make demo", "make test"]


def test_every_relative_link_in_the_documents_leads_to_a_file_and_heading():
    broken = []
    for document in BLOCKS.documents():
        for target in LINK.findall(document.read_text()):
            if "://" in target:
                continue
            path, _, anchor = target.partition("#")
            resolved = (document.parent / path) if path else document
            if not resolved.exists():
                broken.append(f"{document.name}: {target}")
            elif anchor and resolved.suffix == ".md":
                headings = {_anchor(line.lstrip("#")) for line in resolved.read_text().splitlines()
                            if line.startswith("#")}
                if anchor not in headings:
                    broken.append(f"{document.name}: {target} (no such heading)")
    assert not broken, broken
