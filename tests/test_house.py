"""The house rules that keep the project easy to see and to change, checked on the tree itself."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "efold_lib"


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def _library_modules() -> list[Path]:
    return sorted(p for p in LIB.rglob("*.py") if "__pycache__" not in p.parts)


def _is_cli(module: str) -> bool:
    """The command-line layer: ``efold_lib.cli``, a package's ``cli`` and the ``*_cli`` modules."""
    last = module.rsplit(".", 1)[-1]
    return last == "cli" or last.endswith("_cli")


def test_the_readme_is_a_users_guide_that_names_no_issue_numbers():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    assert not re.search(r"\bissue\s*#?\d+|#\d{1,3}\b", text, re.IGNORECASE)


@pytest.mark.parametrize("path", _library_modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_library_module_is_over_700_lines(path):
    assert len(path.read_text().splitlines()) <= 700


def test_library_code_never_imports_the_command_line_layer():
    offenders = []
    for path in _library_modules():
        name = _module_name(path)
        if _is_cli(name) or name == "efold_lib.__main__":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            offenders += [f"{name} imports {t}" for t in targets if t.startswith("efold_lib") and _is_cli(t)]
    assert offenders == []
    assert sum(_is_cli(_module_name(p)) for p in _library_modules()) >= 5  # the layer exists and is found


def _readme_names(text: str) -> set[str]:
    """The names a README gives in backticks, with each row's shorthands written out: after
    ``paper-sparse-seed1.csv``, ``-seed2.csv`` names ``paper-sparse-seed2.csv``, and after ``bench.json``, ``.md``
    names ``bench.md``."""
    named: set[str] = set()
    for line in text.splitlines():
        prev = None
        for token in (t.strip().rstrip("/") for t in re.findall(r"`([^`]+)`", line)):
            short = re.match(r"(-[A-Za-z]+|\.)[A-Za-z0-9_.-]*$", token)
            if short and prev is not None and short.group(1) in prev:
                token = prev[: prev.rfind(short.group(1))] + token
            else:
                prev = token
            named.add(token)
    return named


def test_readme_shorthands_are_written_out():
    names = _readme_names("| `paper-sparse-seed1.csv`, `-seed2.csv` | `results/b.json`, `.md` |\n| `-seed3.csv` |")
    assert {"paper-sparse-seed2.csv", "results/b.md", "-seed3.csv"} <= names
    assert "paper-sparse-seed3.csv" not in names  # a shorthand reads its own row only


def test_every_file_in_data_is_named_in_its_readme():
    """A tracked file counts as indexed when ``data/README.md`` names it, in backticks, by its path under
    ``data/``, its file name, or a folder below the top level that it is in (a checkpoint or policy folder is one
    row; ``training/`` or ``results/`` alone indexes nothing)."""
    named = _readme_names((ROOT / "data" / "README.md").read_text())
    files = subprocess.run(["git", "ls-files", "data"], cwd=ROOT, capture_output=True, text=True, check=True)
    tracked = files.stdout.split()
    assert len(tracked) > 50
    missing = []
    for f in tracked:
        rel = PurePosixPath(f).relative_to("data")
        if str(rel) == "README.md":
            continue
        folders = [p for p in rel.parents if len(p.parts) >= 2]
        names = {str(rel), rel.name} | {str(p) for p in folders} | {p.name for p in folders}
        if not names & named:
            missing.append(str(rel))
    assert missing == [], f"not in data/README.md: {missing}"
