"""The documents' measured figures are bench/results/*.json (scripts/readme_figures.py), and a
benchmark's --check holds a run to them (bench/common.py CLAIMS): both fail when they should."""
from __future__ import annotations

import copy
import json

import pytest

from bench import common
from tests.helpers import load_script


FIGURES = load_script("readme_figures")


def test_the_readme_figures_are_the_results_files():
    readme = load_script("readme_blocks").read_documents()
    assert FIGURES.render(readme) == readme, "run python scripts/readme_figures.py (make readme)"
    for name in ("slam", "encoder_alone", "ablation", "raster", "sim", "state", "transport"):
        assert f"<!-- figures: {name} -->" in readme


def test_a_regenerated_results_file_makes_the_readme_stale():
    readme = load_script("readme_blocks").read_documents()
    slam = common.claimed("slam")
    changed = copy.deepcopy(slam)
    changed["runs"][0]["ate_cm_mid_first_pose_known"] += 0.01
    shown = f"| {slam['runs'][0]['sequence']} | rigsplat | {slam['runs'][0]['frames']} | "
    assert shown in readme
    assert FIGURES.render(readme, {"slam": changed}) != readme
    with pytest.raises(SystemExit, match="no '<!-- figures: NAME -->' block for transport"):
        FIGURES.render(readme.replace("<!-- figures: transport -->", "<!-- transport -->"))


@pytest.mark.parametrize("claim", sorted(common.CLAIMS))
def test_the_committed_results_meet_their_own_claims(claim):
    lines, misses = common.check_figures(claim, common.claimed(claim))
    assert not misses, "\n".join(lines)
    assert any(line.lstrip().startswith("ok") for line in lines)


def _worse(claim: str, figure: common.Figure, factor: float) -> dict:
    """The committed results with `figure` moved just past its bound in the first checked row."""
    results = copy.deepcopy(common.claimed(claim))
    claims = common.CLAIMS[claim]
    row = next(r for r in claims.table(results)
               if isinstance(r.get(figure.key), (int, float)) and all(r.get(k) == v for k, v in figure.where))
    was = row[figure.key]
    if factor > 1:
        row[figure.key] = was * figure.at_most[0] + figure.at_most[1] + max(1e-6, 0.01 * abs(was))
    else:
        row[figure.key] = was * figure.at_least[0] - figure.at_least[1] - max(1e-6, 0.01 * abs(was))
    return results


CHECKED = [(claim, figure, direction) for claim, claims in sorted(common.CLAIMS.items())
           for figure in claims.figures if figure.value is None
           for direction, bound in (("up", figure.at_most), ("down", figure.at_least)) if bound is not None]


@pytest.mark.parametrize("claim,figure,direction", CHECKED,
                         ids=[f"{c}-{f.key}-{d}" for c, f, d in CHECKED])
def test_a_figure_past_its_bound_is_a_miss(claim, figure, direction):
    try:
        results = _worse(claim, figure, 2.0 if direction == "up" else 0.5)
    except StopIteration:
        pytest.skip(f"bench/results has no {figure.key} for {claim} yet")
    lines, misses = common.check_figures(claim, results)
    assert len(misses) == 1 and figure.label in misses[0], "\n".join(lines)


def test_a_run_of_nothing_claimed_or_of_another_size_is_a_miss():
    run = {"size": [320, 240], "runs": [{"sequence": "room9", "variant": "rigsplat", "frames": 3,
                                         "ate_cm_mid_first_pose_known": 0.0}]}
    _, misses = common.check_figures("slam", run)
    assert misses == ["slam: the run measured no figure the README claims"]
    other_size = {**copy.deepcopy(common.claimed("slam")), "size": [160, 120]}
    _, misses = common.check_figures("slam", other_size)
    assert misses and "size" in misses[0]


def test_check_leaves_the_committed_results_alone(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS_DIR", tmp_path)
    monkeypatch.setattr(common, "CHECKS_DIR", tmp_path / "checks")
    path = common.write_results("sim", {"size": [1, 1]}, check=True)
    assert path == tmp_path / "checks" / "sim.json" and not (tmp_path / "sim.json").exists()
    assert json.loads(path.read_text())["size"] == [1, 1]
