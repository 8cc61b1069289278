"""Write the documents' node parameter tables and the SLAM settings table from their declarations.

    python scripts/parameter_tables.py           # rewrite README.md and docs/*.md between the markers
    python scripts/parameter_tables.py --check   # exit 1 if a document is out of date

Each table sits between `<!-- parameters: NODE -->` and `<!-- /parameters -->` (NODE `slam`:
the SLAM settings of gs_core/config.py); the text around them is left alone.
tests/test_parameters.py runs the check, so a parameter or setting added, renamed or
redescribed without this script fails the suite.
"""
from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import readme_blocks  # noqa: E402

# node name -> (module, class): the nodes whose `python -m MODULE` a user runs.
NODES = {"rig_driver": ("rig_driver.node", "RigDriver"), "gs_tracker": ("gs_tracker.node", "GsTracker"),
         "gs_mapper": ("gs_mapper.node", "GsMapper"), "gs_loop": ("gs_loop.node", "GsLoop")}
SETTINGS = "slam"
BLOCK = re.compile(r"(<!-- parameters: (\w+) -->\n).*?(<!-- /parameters -->)", re.S)


def declared(node: str) -> dict:
    module_name, class_name = NODES[node]
    module = importlib.import_module(module_name)
    return getattr(module, class_name).parameters(module.PARAMETERS)


def render(text: str) -> str:
    """`text` with every marked table rewritten from the declarations."""
    from gs_node.parameters import parameter_table
    seen = []

    def table(match: re.Match) -> str:
        node = match.group(2)
        seen.append(node)
        if node == SETTINGS:
            from gs_core.config import settings_table
            return match.group(1) + settings_table() + match.group(3)
        if node not in NODES:
            raise SystemExit(f"the documents: a parameter table for {node!r}, which is none of "
                             f"{', '.join([*NODES, SETTINGS])}")
        return match.group(1) + parameter_table(declared(node)) + match.group(3)
    rendered = BLOCK.sub(table, text)
    missing = sorted({*NODES, SETTINGS} - set(seen))
    if missing:
        raise SystemExit(f"the documents: no '<!-- parameters: NODE -->' table for {', '.join(missing)}")
    return rendered


def main(argv: list[str] | None = None) -> int:
    return readme_blocks.main(render, __doc__.split("\n")[0], "parameter tables", "scripts/parameter_tables.py", argv)


if __name__ == "__main__":
    sys.exit(main())
