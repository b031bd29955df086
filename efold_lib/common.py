"""Helpers and constants shared by the library: one of each, imported from here.

* :data:`DT` -- the control period (s); every module that converts steps to seconds uses this one.
* Seed ranges -- the first environment seed of each use, apart from one another so that no table scores a
  policy on the trials it was picked on (:data:`VALIDATION_SEED`, :data:`TEST_SEED`, :data:`SELECTION_SEED`,
  :data:`SCREEN_SEED`).
* Thresholds -- the rotation errors (rad) at which success is recorded (:data:`SUCCESS_THRESHOLDS`).
* :func:`finite_or_none` -- the one finite-number check (never raises).
* :func:`json_safe`, :func:`write_json` and :func:`atomic_write` -- strict JSON data, one JSON writer (``"-"``:
  stdout), and the atomic file write both of them use.
* :func:`machine_info` -- where and with what a result was measured.

Nothing here imports the rest of the library (but :mod:`efold_lib.paths`), so every module can import it.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import sys
import tempfile
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

import numpy as np

from efold_lib.paths import REPO_DIR

__all__ = [
    "CONTROL_HZ",
    "NAME_PATTERN",
    "DT",
    "SCREEN_SEED",
    "SPEED_SEED",
    "SELECTION_SEED",
    "STDOUT",
    "SUCCESS_THRESHOLDS",
    "TABLE_IV_POLICIES",
    "TEST_SEED",
    "VALIDATION_SEED",
    "atomic_write",
    "replace_dir",
    "check_name",
    "cpu_model",
    "finite_or_none",
    "json_safe",
    "json_text",
    "machine_info",
    "machine_label",
    "write_json",
]

# --------------------------------------------------------------------------- time
DT: float = 0.04
"""Control period in seconds: 20 MuJoCo substeps of 2 ms, so control runs at :data:`CONTROL_HZ`."""
CONTROL_HZ: float = 25.0
"""Control rate in Hz (``1 / DT``)."""

# --------------------------------------------------------------------------- seed ranges (environment seeds)
VALIDATION_SEED: int = 10_000
"""First seed of training's validation (trial ``i`` uses ``VALIDATION_SEED + i``; 50 trials by default)."""
TEST_SEED: int = 20_000
"""First seed of the test protocols behind the tables (Tables II and III, the success rates)."""
SELECTION_SEED: int = 30_000
"""First seed of the selection set that ranks a run's kept epochs (``evaluate --rank``)."""
SCREEN_SEED: int = 50_000
"""First seed of the screen that gates a candidate before the tables (``evaluate --screen``)."""
SPEED_SEED: int = 60_000
"""First seed of the block-speed measurement (:func:`efold_lib.evaluation.speed.block_speed`)."""

# --------------------------------------------------------------------------- thresholds
SUCCESS_THRESHOLDS: tuple[float, float] = (0.1, 0.05)
"""Rotation errors (rad) under which a goal counts as achieved in the recorded success rates: upstream's
0.1 rad and the dense reward's 0.05 rad."""
MAX_LEAD: float = 0.5
"""Largest offset (rad) any lead puts between a goal and where it is predicted to be: the teleoperation layer's
command prediction (``SafetyConfig.max_lead``), the lead predictor (``LeadPolicy``) and the env's reward lead
(``reward_lead_s``). A one-step rate spike (a step goal) moves a led goal at most this far."""
MAX_REWARD_LEAD_S: float = 1.0
"""Largest reward lead (s; ``reward_lead_s`` of the env and of ``TrainConfig``): 25 control steps, more than any
policy here trails a goal."""


# --------------------------------------------------------------------------- policies of the tables
TABLE_IV_POLICIES: tuple[str, ...] = ("dense", "sparse", "mixed", "efold-authors", "best", "anticipate")
"""The policies of Table IV by default, both parts (``teleop-table`` and ``pong-table``)."""


# --------------------------------------------------------------------------- numbers
def finite_or_none(value: Any) -> float | None:
    """``float(value)`` when ``value`` is a finite real number, else ``None``; never raises.

    ``None``, booleans, text and bytes are not numbers here, NaN and infinities are not finite.
    """
    if value is None or isinstance(value, (bool, np.bool_, str, bytes)):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return x if math.isfinite(x) else None


# --------------------------------------------------------------------------- names
NAME_PATTERN: str = r"[A-Za-z0-9][A-Za-z0-9._-]*"
"""A run's or a policy's name: one folder name, letters, digits, '.', '_' and '-' (never a path)."""


def check_name(value: Any, what: str) -> str:
    """``value`` when it is a name of :data:`NAME_PATTERN`; else ``ValueError`` naming ``what`` (``"policy name"``)."""
    if not isinstance(value, str) or not re.fullmatch(NAME_PATTERN, value):
        raise ValueError(f"{what} {value!r}: use letters, digits, '.', '_' and '-' only")
    return value


def check_rate_option(value: Any, name: str, upper: float, unit: str, needs: str, goal_rate: bool) -> float:
    """``value`` as a reward option ``name`` that reads a goal's rate: a number in ``[0, upper]`` (``unit``), and
    above 0 only with ``goal_rate`` (``needs`` says what it reads); else ``ValueError``."""
    x = finite_or_none(value)
    if x is None or not 0.0 <= x <= upper:
        raise ValueError(f"{name} must be a number in [0, {upper:g}] {unit}, got {value!r}")
    if x > 0 and not goal_rate:
        raise ValueError(f"{name} {needs}: it needs goal_rate")
    return float(x)


def check_reward_lead(value: Any, goal_rate: bool) -> float:
    """``value`` as a reward lead (s, in ``[0, MAX_REWARD_LEAD_S]``; it needs the goal's rate); else ``ValueError``."""
    return check_rate_option(value, "reward_lead_s", MAX_REWARD_LEAD_S, "s", "leads the goal along its rate", goal_rate)


# --------------------------------------------------------------------------- JSON and files
STDOUT = "-"
"""The output name that means standard output (every ``--json`` accepts it)."""


def json_safe(value: Any) -> Any:
    """``value`` as strict-JSON data: numpy scalars and arrays to Python, NaN/inf to ``None``, paths to str."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return finite_or_none(value)
    if isinstance(value, Path):
        return str(value)
    return value


def json_text(data: Any) -> str:
    """``data`` as indented strict JSON (NaN/inf written as ``null``), with a final newline."""
    return json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n"


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any] | str | bytes) -> Path:
    """Write ``path`` all at once: to a temp file in the same folder, flushed and synced, then ``os.replace``.

    ``write`` is the content (``str``, written as UTF-8, or ``bytes``) or a callable that writes to the
    binary file object it is given (``lambda f: torch.save(obj, f)``). A reader never sees a half-written
    file, and a failed write leaves the old one in place (the temp file is removed). Parent folders are
    created; the file gets the usual mode (``0o666`` less the umask). Returns the path.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(write, str):
        data = write.encode("utf-8")
        write = lambda f: f.write(data)  # noqa: E731
    elif isinstance(write, (bytes, bytearray)):
        blob = bytes(write)
        write = lambda f: f.write(blob)  # noqa: E731
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        mask = os.umask(0o022)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp creates 0600
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def replace_dir(dest: str | os.PathLike[str], fill: Callable[[Path], Any]) -> Path:
    """Make the folder ``dest`` anew: ``fill(tmp)`` writes a hidden sibling folder, which then replaces ``dest``.

    A failure in ``fill`` leaves ``dest`` as it was (the half-written sibling is removed); readers never see a
    half-filled ``dest``, only, for a moment, none at all."""
    import shutil

    d = Path(dest)
    tmp = d.parent / f".{d.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        fill(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(d, ignore_errors=True)
    os.replace(tmp, d)
    return d


def write_json(data: Any, out: str | os.PathLike[str]) -> Path | None:
    """Write ``data`` as indented strict JSON to ``out``, atomically; ``"-"`` writes it to stdout.

    Returns the path written (``None`` for stdout).
    """
    text = json_text(data)
    if os.fspath(out) == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return None
    return atomic_write(out, text)


def cpu_model(cpuinfo: str | Path = "/proc/cpuinfo") -> str | None:
    """The CPU's model name, with its family and model numbers where ``/proc/cpuinfo`` gives them (a bare
    "AMD EPYC" names several generations); ``platform.processor()`` or ``None`` where the file cannot be read."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return platform.processor() or None
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("model name", "cpu family", "model") and key.strip() not in fields:
            fields[key.strip()] = value.strip()
    name = fields.get("model name") or platform.processor() or None
    if name and "cpu family" in fields and "model" in fields:
        name = f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def machine_label(machine: Mapping[str, Any]) -> str:
    """One line naming the machine of a result file: its CPU (or platform) and CPU count. Reads the records of
    :func:`machine_info` and the older ones that said ``cpus`` and ``processor``."""
    what = machine.get("cpu") or machine.get("platform") or machine.get("processor") or "?"
    cpus = machine.get("cpu_count", machine.get("cpus", "?"))
    return f"{what} ({cpus} CPUs)"


def machine_info() -> dict[str, Any]:
    """Where and with what a result was measured: platform, CPU count, library versions, UTC time, git commit."""
    import mujoco

    info: dict[str, Any] = {
        "utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    head = REPO_DIR / ".git" / "HEAD"
    try:
        ref = head.read_text().strip()
        if ref.startswith("ref: "):
            ref = (REPO_DIR / ".git" / ref[5:]).read_text().strip()
        info["git_commit"] = ref
    except OSError:
        info["git_commit"] = None
    return info
