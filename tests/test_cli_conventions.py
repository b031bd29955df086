"""Conventions of ``python -m efold_lib``: every ``--json`` takes ``-`` for stdout, help texts state the real
defaults, and the CLI layering holds.

With ``--json -`` the JSON is the whole of stdout (a human summary, if the command prints one, goes to stderr);
an unwritable ``--json`` path exits 2 with one line. The library never imports :mod:`efold_lib.cli`, and the
packages' ``__init__`` files import no CLI module.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from efold_lib.cli import COMMAND_MODULES, build_parser, main
from efold_lib.paths import PACKAGE_DIR


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _stdout_json(capsys) -> dict:
    out = capsys.readouterr().out
    return json.loads(out)  # the whole of stdout is one JSON document


def test_every_json_option_keeps_dash_as_text() -> None:
    """``type=Path`` would turn ``-`` into a file named ``-``: every ``--json`` takes the text as it is."""
    with_json = {}
    for name, sub in _subparsers(build_parser()).items():
        for action in sub._actions:
            if "--json" in action.option_strings:
                with_json[name] = action
    assert {"evaluate", "track", "bench", "soak", "teleop", "pong", "aruco-angle"} <= set(with_json)
    for name, action in with_json.items():
        assert action.type in (None, str), (name, action.type)
        assert "-" in (action.help or "") or action.default == "-", name  # the help says so


def test_evaluate_json_dash_is_stdout(capsys) -> None:
    argv = ["evaluate", "--policy", "zero", "--protocol", "step", "--trials", "1", "--no-progress", "--json", "-"]
    assert main(argv) == 0
    assert _stdout_json(capsys)["protocol"] == "step"
    assert not Path("-").exists()


def test_soak_json_dash_is_stdout(capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["soak", "--seconds", "2", "--fast", "--sample", "1", "--source", "script", "--json", "-"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert data["steps"] == 50 and "samples" in data
    assert json.loads(captured.err.strip().splitlines()[-1])["steps"] == 50  # the summary, on stderr
    assert not (tmp_path / "-").exists()


def test_bench_json_dash_is_stdout_not_a_file_named_dash(tmp_path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "efold_lib", "bench", "--quick", "--only", "reward", "--json", "-"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["results"]["reward"]["speedup"] > 0
    assert not (tmp_path / "-").exists()


def test_teleop_json_dash_is_stdout(capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["teleop", "--source", "script", "--seconds", "1", "--fast", "--json", "-"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert data["steps"] == 25 and data["policy"] == "efold-authors"
    assert json.loads(captured.err.strip().splitlines()[-1])["steps"] == 25  # the summary, on stderr
    assert not (tmp_path / "-").exists()


def test_pong_json_dash_is_stdout(capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["pong", "--control", "direct", "--sensor", "none", "--games", "1", "--json", "-"]) == 0
    data = _stdout_json(capsys)
    assert data["control"] == "direct" and "totals" in data
    assert not (tmp_path / "-").exists()


def test_aruco_angle_json_dash_prints_the_json_once(capsys, tmp_path, monkeypatch) -> None:
    pytest.importorskip("cv2")
    monkeypatch.chdir(tmp_path)
    png = tmp_path / "m.png"
    assert main(["marker", "--id", "3", "--out", str(png)]) == 0
    capsys.readouterr()
    assert main(["aruco-angle", str(png), "--json", "-"]) == 0
    data = _stdout_json(capsys)
    assert [m["id"] for m in data["markers"]] == [3]
    assert not (tmp_path / "-").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--policy", "zero", "--protocol", "step", "--trials", "1", "--no-progress"],
        ["soak", "--seconds", "1", "--fast", "--sample", "0.5", "--source", "script"],
    ],
)
def test_unwritable_json_exits_2_with_one_line(argv, capsys) -> None:
    assert main([*argv, "--json", "/proc/forbidden/x.json"]) == 2
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]  # progress lines may come before it
    assert "Traceback" not in err and len(errors) == 1, err
    assert errors[0].startswith("error: cannot write /proc/forbidden/x.json") and err.rstrip().endswith(errors[0])


# --------------------------------------------------------------------------- layering
def _imports(path: Path) -> set[str]:
    """Modules ``path`` imports anywhere (top level or inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}  # `from efold_lib import plots`
    return out


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR.parent).with_suffix("")
    return ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)


def test_only_cli_modules_import_efold_lib_cli() -> None:
    cli_modules = {*COMMAND_MODULES, "efold_lib.cli", "efold_lib.__main__"}
    importers = {_module_name(p) for p in PACKAGE_DIR.rglob("*.py") if "efold_lib.cli" in _imports(p)}
    assert importers, "the scan found nothing: it would pass whatever the code does"
    assert importers <= cli_modules, sorted(importers - cli_modules)


def test_package_inits_import_no_cli_module() -> None:
    for init in PACKAGE_DIR.rglob("__init__.py"):
        assert not any(m.endswith(".cli") or m == "efold_lib.cli" for m in _imports(init)), init


def test_importing_the_packages_loads_no_cli() -> None:
    code = (
        "import sys, efold_lib.evaluate, efold_lib.sensors, efold_lib.teleop, efold_lib.pong, efold_lib.bench, "
        "efold_lib.plots; print(sorted(m for m in sys.modules if m.endswith('cli')))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_the_evaluation_library_does_not_import_plots() -> None:
    """plots may name evaluation's Rollout; evaluation never imports plots back (only its CLI draws a plot)."""
    lib = PACKAGE_DIR
    modules = [lib / "evaluate.py", *(p for p in (lib / "evaluation").glob("*.py") if p.name != "cli.py")]
    assert len(modules) >= 7
    for path in modules:
        assert "efold_lib.plots" not in _imports(path), path
    assert "efold_lib.plots" in _imports(lib / "evaluation" / "cli.py")  # the scan sees an import where there is one


# --------------------------------------------------------------------------- help texts
def _options() -> list[tuple[str, argparse.Action]]:
    return [(name, a) for name, sub in _subparsers(build_parser()).items() for a in sub._actions if a.option_strings]


def _shown(default: object) -> str:
    if isinstance(default, (list, tuple)):
        return " ".join(map(str, default))
    return f"{default:g}" if isinstance(default, float) else str(default)


def test_every_default_a_help_text_states_is_the_real_one() -> None:
    import re

    from efold_lib.paths import REPO_DIR

    checked = 0
    for name, action in _options():
        said = re.search(r"default:? ([^);,]+)", action.help or "")
        if said is None or action.default in (None, False, argparse.SUPPRESS):
            continue  # no default stated, or one filled in later (the help says which)
        real = _shown(action.default).replace(str(REPO_DIR) + "/", "")
        assert real in said.group(1), (name, action.option_strings, said.group(1), real)
        checked += 1
    assert checked >= 15  # the check reads a good part of the help texts (19 stated defaults today)


def test_tables_help_names_every_default_table_policy() -> None:
    from efold_lib.evaluation.reporting import TABLE_POLICIES

    action = next(a for n, a in _options() if n == "tables" and "--policies" in a.option_strings)
    assert "mixed" in TABLE_POLICIES and " ".join(TABLE_POLICIES) in action.help


def test_teleop_table_and_pong_table_agree_on_their_default_policies() -> None:
    from efold_lib.common import TABLE_IV_POLICIES

    defaults = {
        n: a.default for n, a in _options() if n in ("teleop-table", "pong-table") and "--policies" in a.option_strings
    }
    assert defaults == {"teleop-table": list(TABLE_IV_POLICIES), "pong-table": list(TABLE_IV_POLICIES)}
    helps = [a.help for n, a in _options() if n in defaults and "--policies" in a.option_strings]
    assert all(" ".join(TABLE_IV_POLICIES) in h for h in helps)
