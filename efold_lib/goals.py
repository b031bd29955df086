"""Goal trajectories for EFOLD telemanipulation.

A *goal* is the target z-rotation angle of the block, in **radians**.  The
control loop runs at :data:`CONTROL_HZ` = 25 Hz, so one step lasts
:data:`DT` = 0.04 s.  A goal trajectory is any callable ``f(t: int) -> float``
that maps the integer step index ``t >= 0`` to a goal angle in radians (see
:class:`GoalFunction`).

The trajectories are all plain, picklable objects (no lambdas or
closures) derived from :class:`GoalTrajectory`, which adds vectorised
evaluation: ``f.values(n)`` returns the goals of steps ``0 .. n-1`` as a float64
array, ``f.at(steps)`` the goals at arbitrary step indices.

* :class:`Sinusoid` -- ``offset + alpha * sin(omega * t + phase)`` (paper test goals).
* :class:`Step` -- ``initial`` before step ``t0``, ``amplitude`` from ``t0`` on.
* :class:`Constant` -- one fixed angle.
* :class:`SequentialGoals` -- piecewise-constant held goals (validation protocol,
  see :func:`validation_goals`).
* :class:`Recorded` -- a recorded array of goals; holds the last value past its end.
* :class:`HumanLike` -- seeded random operator-like goals (holds, minimum-jerk moves,
  ramps, sinusoids) with bounded range and bounded angular speed.

CSV files (:func:`save_csv` / :func:`load_csv`) hold one goal angle in radians
per 0.04 s step, with the header ``step,goal_rad``.

This module re-exports the parts, one concept per module:
:mod:`efold_lib.goal_trajectories` (the interface, the analytic and recorded
trajectories, their factories, :func:`validation_goals`),
:mod:`efold_lib.goal_humanlike` (:class:`HumanLike`, :func:`random_human_like`) and
:mod:`efold_lib.goal_csv` (:func:`save_csv`, :func:`load_csv`).
"""

from __future__ import annotations

from efold_lib.common import CONTROL_HZ, DT
from efold_lib.goal_csv import CSV_HEADER, MAX_GOAL_ABS, PathLike, load_csv, save_csv  # noqa: F401
from efold_lib.goal_humanlike import SEGMENT_KINDS, HumanLike, random_human_like
from efold_lib.goal_trajectories import (  # noqa: F401
    Constant,
    FloatArray,
    GivenRate,
    GoalFunction,
    GoalTrajectory,
    Recorded,
    SequentialGoals,
    Sinusoid,
    Step,
    constant,
    evaluate,
    from_array,
    piecewise,
    sinusoid,
    step,
    validation_goals,
    wrap_angle,
)

__all__ = [
    "CONTROL_HZ",
    "DT",
    "CSV_HEADER",
    "SEGMENT_KINDS",
    "GoalFunction",
    "GoalTrajectory",
    "Sinusoid",
    "Step",
    "Constant",
    "SequentialGoals",
    "Recorded",
    "GivenRate",
    "HumanLike",
    "sinusoid",
    "step",
    "constant",
    "piecewise",
    "validation_goals",
    "from_array",
    "random_human_like",
    "evaluate",
    "wrap_angle",
    "save_csv",
    "load_csv",
]
