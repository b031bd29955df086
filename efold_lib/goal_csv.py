"""Goal CSV files: one goal angle in radians per 0.04 s step, with the header ``step,goal_rad``.

:func:`save_csv` writes an array or a goal trajectory so that :func:`load_csv`
reproduces it bit for bit; :func:`load_csv` reads that layout and a few compatible
ones into a :class:`~efold_lib.goal_trajectories.Recorded`, and names the file and
line of anything it refuses.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Union

import numpy as np
from numpy.typing import ArrayLike

from efold_lib.goal_trajectories import GoalFunction, GoalTrajectory, Recorded, evaluate

__all__ = [
    "CSV_HEADER",
    "MAX_GOAL_ABS",
    "save_csv",
    "load_csv",
]

#: Header line written by :func:`save_csv`.
CSV_HEADER: str = "step,goal_rad"
PathLike = Union[str, "os.PathLike[str]"]


_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_ ()\[\]/.\-]*$")


def save_csv(path: PathLike, values_or_trajectory: ArrayLike | GoalFunction, n: int | None = None) -> Path:
    """Write goals to a CSV file: header ``step,goal_rad``, then ``t,angle`` per 0.04 s step.

    Parameters
    ----------
    path:
        Output file (overwritten).
    values_or_trajectory:
        Either an array of goal angles (rad), or a goal callable ``f(t) -> float``.
    n:
        Number of steps to write.  Defaults to the array length, or the
        trajectory's :attr:`GoalTrajectory.natural_length` (Recorded length,
        SequentialGoals total, HumanLike horizon); required for other callables.
        For an array, ``n`` beyond its length holds the last value.

    Values are written with ``repr`` (shortest exact round trip), so
    :func:`load_csv` reproduces them bit for bit.  Returns the path.
    """
    p = Path(path)
    if callable(values_or_trajectory) and not isinstance(values_or_trajectory, np.ndarray):
        goal = values_or_trajectory
        if n is None:
            n = goal.natural_length if isinstance(goal, GoalTrajectory) else None
            if n is None:
                raise ValueError(f"save_csv({str(p)!r}): n (number of steps) is required for {goal!r}")
        vals = evaluate(goal, n)
    else:
        rec = Recorded(values_or_trajectory)  # validates 1-D, non-empty, finite
        vals = rec.samples if n is None else rec.values(n)
    vals = np.asarray(vals, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(vals))
    if bad.size:
        raise ValueError(f"save_csv({str(p)!r}): goal at step {int(bad[0])} is {vals[bad[0]]!r}, not finite")
    lines = [CSV_HEADER] + [f"{i},{float(v)!r}" for i, v in enumerate(vals.tolist())]
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def _parse_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


MAX_GOAL_ABS = 1e3
"""Largest goal magnitude (rad) a goal file may hold, as the teleoperation safety layer's ``max_abs``: beyond it a
value is a unit mix-up or garbage, not an operator's angle."""


def load_csv(path: PathLike) -> Recorded:
    """Read a goal CSV written by :func:`save_csv` (or compatible) into a :class:`Recorded`.

    Accepted layouts (commas separate fields, blank lines and ``#`` comments
    are ignored):

    * ``step,goal_rad`` header then ``t,angle`` rows (any 2-column header names);
    * a 2-column ``step,goal`` file without header;
    * a single column of goal angles, with or without a one-word header.

    Angles are in radians, one per 0.04 s step; steps must be integers
    ``0, 1, 2, ...`` in order.  Any problem (empty file, non-numeric field,
    NaN/inf, an absurd angle beyond ``MAX_GOAL_ABS``, wrong column count, missing/out-of-order/repeated step) raises a
    ``ValueError`` whose message names the file and the line number.
    """
    p = Path(path)
    where = str(p)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{where}: not a UTF-8 text file ({exc})") from None

    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        rows.append((lineno, [f.strip() for f in s.split(",")]))
    if not rows:
        raise ValueError(f"{where}: empty file, no goal values")

    first_no, first = rows[0]
    is_header = all(_parse_float(f) is None and _NAME_RE.match(f) for f in first)
    ncol = len(first)
    if ncol not in (1, 2):
        raise ValueError(
            f"{where}: line {first_no}: expected 1 column (goal_rad) or 2 columns (step,goal_rad), got {ncol}"
        )
    data = rows[1:] if is_header else rows
    if not data:
        raise ValueError(f"{where}: header only, no goal values")

    goals = np.empty(len(data), dtype=np.float64)
    for i, (lineno, fields) in enumerate(data):
        if len(fields) != ncol:
            raise ValueError(f"{where}: line {lineno}: expected {ncol} column(s), got {len(fields)}")
        if ncol == 2:
            st = _parse_float(fields[0])
            if st is None or not math.isfinite(st) or not st.is_integer():
                raise ValueError(f"{where}: line {lineno}: step {fields[0]!r} is not an integer")
            if int(st) != i:
                raise ValueError(
                    f"{where}: line {lineno}: steps must be consecutive from 0 in order; "
                    f"expected step {i}, got {int(st)}"
                )
        g_text = fields[-1]
        g = _parse_float(g_text)
        if g is None:
            raise ValueError(f"{where}: line {lineno}: goal {g_text!r} is not a number")
        if not math.isfinite(g):
            raise ValueError(f"{where}: line {lineno}: goal {g_text!r} is not finite")
        if abs(g) > MAX_GOAL_ABS:
            raise ValueError(f"{where}: line {lineno}: goal {g_text!r} is absurd (|goal| > {MAX_GOAL_ABS:g} rad)")
        goals[i] = g
    return Recorded(goals)
