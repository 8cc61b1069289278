"""Write the documents' measured figures from bench/results/*.json.

    python scripts/readme_figures.py           # rewrite README.md and docs/*.md between the markers
    python scripts/readme_figures.py --check   # exit 1 if a document is out of date

Each table sits between `<!-- figures: NAME -->` and `<!-- /figures -->`, NAME a results
file (bench/results/NAME.json); the text around them is left alone. Which figures a table
shows, and the bounds a benchmark's `--check` holds a new run to, are bench/common.py's
CLAIMS, so the README and the checks read the same claims. tests/test_readme_figures.py
runs the check: a results file regenerated without this script fails the suite.
`make readme` runs this and scripts/parameter_tables.py.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "scripts")]

import readme_blocks  # noqa: E402
from bench.common import CLAIM_FILES, CLAIMS, RESULTS_DIR, Claims, Figure, claimed  # noqa: E402
BLOCK = re.compile(r"(<!-- figures: (\w+) -->\n).*?(<!-- /figures -->)", re.S)


def _claims_of(name: str) -> list[str]:
    return [claim for claim in CLAIMS if CLAIM_FILES.get(claim, claim) == name]


def _format(value, digits: int) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool) or isinstance(value, str):
        return str(value)
    if isinstance(value, (list, tuple)):
        return ", ".join(_format(v, digits) for v in value) if value else "none"
    if isinstance(value, int) and digits == 0:
        return str(value)
    return f"{value:.{digits}f}"


def _table(claims: Claims, results: dict) -> list[str]:
    header = [*claims.keys, *(f.label for f in claims.figures)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in claims.table(results):
        cells = [_format(row.get(k), 0) for k in claims.keys] + [_format(f.of(row), f.digits) for f in claims.figures]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _sentences(claims: Claims, results: dict) -> list[str]:
    return [f"{f.label}: {_format(f.of(results), f.digits)}" + ("x" if "speed-up" in f.label else "") + "."
            for f in claims.figures]


def _checked(figures: tuple[Figure, ...]) -> list[str]:
    return [f"{f.label} {f.bounds()}" for f in figures if f.at_most is not None or f.at_least is not None]


def _machine(results: dict) -> str:
    machine = results.get("machine", {})
    parts = [f"{machine.get('cpu_count', '?')} CPU cores"]
    if "torch_threads" in machine:
        parts.append(f"{machine['torch_threads']} torch threads")
    parts.append(machine.get("cuda") or "no GPU")
    return ", ".join(parts)


def block(name: str, results: dict | None = None) -> str:
    """The README text for results file `name` (default: the committed bench/results/NAME.json)."""
    claims = _claims_of(name)
    if not claims:
        raise SystemExit(f"the documents: a figures block for {name!r}, which no claim in bench/common.py reads")
    results = claimed(claims[0]) if results is None else results
    lines: list[str] = []
    checked: list[str] = []
    for claim in claims:
        c = CLAIMS[claim]
        lines += (_table(c, results) if c.rows or c.keys else _sentences(c, results)) + [""]
        checked += _checked(c.figures)
    size = results.get("size")
    lines.append(f"From `bench/results/{name}.json` ({results.get('date', '?')}"
                 + (f", {size[0]}x{size[1]}" if size else "") + f"; {_machine(results)}).")
    for note in ("how", "note"):
        if results.get(note):
            lines.append(f"How it was run: {results[note]}.")
    if checked:
        command = CLAIMS[claims[0]].command or f"python -m bench.bench_{name} --check"
        lines.append(f"`{command}` fails a run beyond: " + "; ".join(checked) + ".")
    return "\n".join(lines) + "\n"


def render(text: str, results: dict[str, dict] | None = None) -> str:
    """`text` with every marked block rewritten from the results files (`results`, by name,
    replaces the committed ones; for tests)."""
    results = results or {}
    seen = []

    def replace(match: re.Match) -> str:
        name = match.group(2)
        seen.append(name)
        return match.group(1) + block(name, results.get(name)) + match.group(3)
    rendered = BLOCK.sub(replace, text)
    wanted = sorted({CLAIM_FILES.get(c, c) for c in CLAIMS if (RESULTS_DIR / f"{CLAIM_FILES.get(c, c)}.json").exists()})
    missing = sorted(set(wanted) - set(seen))
    if missing:
        raise SystemExit(f"the documents: no '<!-- figures: NAME -->' block for {', '.join(missing)}")
    return rendered


def main(argv: list[str] | None = None) -> int:
    return readme_blocks.main(render, __doc__.split("\n")[0], "measured figures", "scripts/readme_figures.py", argv)


if __name__ == "__main__":
    sys.exit(main())
