"""The shared machine record: every result file names its machine through ``efold_lib.common``."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from efold_lib.common import cpu_model, machine_info, machine_label

LIB = Path(__file__).resolve().parents[1] / "efold_lib"

ZEN3 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n\n" * 2


def test_cpu_model_names_family_and_model_where_cpuinfo_gives_them(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(ZEN3)
    assert cpu_model(f) == "AMD EPYC (family 25, model 1)"
    f.write_text("processor : 0\nmodel name : Intel(R) Xeon(R) Processor\n")
    assert cpu_model(f) == "Intel(R) Xeon(R) Processor"


def test_cpu_model_without_cpuinfo_does_not_raise(tmp_path):
    name = cpu_model(tmp_path / "missing")
    assert name is None or isinstance(name, str)


def test_machine_info_names_the_cpu_and_its_label_reads_it():
    m = machine_info()
    assert m["cpu_count"] >= 1 and m["python"].startswith("3.")
    assert machine_label(m).endswith(f"({m['cpu_count']} CPUs)")
    if m["cpu"]:
        assert machine_label(m).startswith(m["cpu"])


def test_machine_label_reads_the_older_records():
    assert machine_label({"cpu": "Intel(R) Xeon(R) Processor", "cpus": 2}) == "Intel(R) Xeon(R) Processor (2 CPUs)"
    assert machine_label({"platform": "Linux-first-run", "cpus": 2, "processor": "x86_64"}) == (
        "Linux-first-run (2 CPUs)"
    )
    assert machine_label({"processor": "x86_64"}) == "x86_64 (? CPUs)"
    assert machine_label({}) == "? (? CPUs)"


def test_no_other_module_builds_its_own_machine_record():
    """A result's machine comes from machine_info(): no other library module calls platform.platform() or
    platform.processor(), or reads /proc/cpuinfo's model name."""
    offenders = []
    for path in LIB.rglob("*.py"):
        if path.name == "common.py" and path.parent == LIB:
            continue
        text = path.read_text(encoding="utf-8")
        if '"model name"' in text or "'model name'" in text:
            offenders.append(f"{path.name}: model name")
        for node in ast.walk(ast.parse(text)):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "platform"
                and node.func.attr in ("platform", "processor")
            ):
                offenders.append(f"{path.relative_to(LIB)}:{node.lineno} platform.{node.func.attr}()")
    assert not offenders, offenders


def test_a_subprocess_imports_this_checkouts_library(tmp_path):
    """Kernels and CLI subprocesses run the code under test, not another install (tests/conftest.py)."""
    out = subprocess.run(
        [sys.executable, "-c", "import efold_lib; print(efold_lib.__file__)"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert Path(out.stdout.strip()).resolve().parent == LIB
