"""Static checks of the notebooks as a student opens them: cell ids, no stored outputs, a parameters cell, figures
shown with alt text in the shared palette, no stray outputs, live apps closed only under the CI budget."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
# the notebooks whose figures and apps follow the conventions checked below (03 is maintained separately)
STYLED = [p for p in NOTEBOOKS if not p.name.startswith("03_")]
FIGURE_CALLS = ("plt.subplots(", "plt.figure(", "plots.frame_strip(", "plots.plot_rewards_vs_error(")


def _cells(path: Path) -> list[dict]:
    return json.loads(path.read_text())["cells"]


def _code(cell: dict) -> str:
    return "".join(cell["source"])


def _tree(cell: dict) -> ast.Module:
    return ast.parse(_code(cell).replace("await ", ""))  # top-level await is fine in a notebook


def test_there_are_notebooks():
    assert len(NOTEBOOKS) == 6 and len(STYLED) == 5


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_every_cell_has_a_unique_id_and_no_stored_output(path):
    nb = json.loads(path.read_text())
    assert (nb["nbformat"], nb["nbformat_minor"]) >= (4, 5)  # cell ids exist from format 4.5 on
    ids = [c.get("id") for c in nb["cells"]]
    assert all(isinstance(i, str) and i for i in ids), f"cells without id: {[k for k, i in enumerate(ids) if not i]}"
    assert len(set(ids)) == len(ids)
    for k, c in enumerate(nb["cells"]):
        if c["cell_type"] == "code":
            assert c["outputs"] == [] and c["execution_count"] is None, f"cell {k} keeps its output"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_the_parameters_cell_reads_the_smoke_budget(path):
    tagged = [c for c in _cells(path) if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1 and 'os.environ.get("EFOLD_SMOKE"' in _code(tagged[0])


@pytest.mark.parametrize("path", STYLED, ids=lambda p: p.stem)
def test_every_figure_is_shown_with_alt_text(path):
    for k, c in enumerate(_cells(path)):
        if c["cell_type"] != "code" or not any(f in _code(c) for f in FIGURE_CALLS):
            continue
        made = sum(_code(c).count(f) for f in FIGURE_CALLS)
        calls = [
            n for n in ast.walk(_tree(c)) if isinstance(n, ast.Call) and ast.unparse(n.func) == "plots.show_figure"
        ]
        assert len(calls) == made, f"cell {k}: {made} figure(s), {len(calls)} shown with alt text"
        for call in calls:
            alt = call.args[1] if len(call.args) > 1 else None
            text = alt.value if isinstance(alt, ast.Constant) else None
            assert isinstance(text, str) and len(text.split()) >= 8, f"cell {k}: alt text too short: {text!r}"


@pytest.mark.parametrize("path", STYLED, ids=lambda p: p.stem)
def test_lines_of_block_goal_and_operator_use_the_palette(path):
    checked = 0
    for k, c in enumerate(_cells(path)):
        if c["cell_type"] != "code":
            continue
        for n in ast.walk(_tree(c)):
            if not (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in ("plot", "step")):
                continue
            kw = {a.arg: a.value for a in n.keywords}
            label = kw.get("label")
            text = (label.value if isinstance(label, ast.Constant) else ast.unparse(label) if label else "").lower()
            want = next((q for q in ("operator", "goal", "block") if q in text), None)
            if want is None:
                continue
            checked += 1
            assert "color" in kw and ast.unparse(kw["color"]) == f"plots.PALETTE['{want}']", (
                f"cell {k}: the {want} line {text!r} is not drawn in plots.PALETTE[{want!r}]"
            )
    if path.name.startswith(("04_", "05_")):
        assert checked >= 4


@pytest.mark.parametrize("path", STYLED, ids=lambda p: p.stem)
def test_no_cell_ends_with_a_stray_matplotlib_value(path):
    for k, c in enumerate(_cells(path)):
        if c["cell_type"] != "code" or not c["source"]:
            continue
        last = _tree(c).body[-1]
        if isinstance(last, ast.Expr) and isinstance(last.value, ast.Call):
            head = ast.unparse(last.value.func).split(".")[0]
            assert head not in ("ax", "axes", "fig", "plt"), f"cell {k} ends with {ast.unparse(last)[:60]}"


@pytest.mark.parametrize("name", ["05_human_online_teleop", "06_pong"])
def test_live_apps_are_closed_only_under_the_ci_budget(name):
    path = next(p for p in NOTEBOOKS if p.stem == name)
    closes = 0
    for c in _cells(path):
        if c["cell_type"] != "code":
            continue
        tree = _tree(c)
        guarded = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "SMOKE" in ast.unparse(node.test) and "KEEP_APPS" in ast.unparse(node.test):
                guarded |= {id(n) for n in ast.walk(node)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "app.close":
                assert id(node) in guarded, f"{name}: app.close() outside the smoke-budget closing cell"
                closes += 1
    assert closes == 1
    last = _code(_cells(path)[-1])
    assert "app.close()" in last or "app.close()" in _code(_cells(path)[-2])
