"""Operator moves beyond the paper's sinusoids and steps: chirps, triangles, fast swings with holds, steps across pi.

Each is a :class:`~efold_lib.goal_trajectories.GoalTrajectory` (angles in rad, one step = 0.04 s), used by the
anticipation comparison (:mod:`efold_lib.evaluation.anticipation`) to see how a policy follows the moves a person
makes that the paper's protocols leave out: a rising frequency, constant-speed sweeps with sudden reversals, large
minimum-jerk swings as fast as the hand can turn the block, and held goals on either side of the +-pi seam.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from efold_lib.goal_humanlike import HumanLike
from efold_lib.goal_trajectories import FloatArray, GoalTrajectory, SequentialGoals, _finite

__all__ = ["MOTIONS", "Chirp", "Triangle", "fast_swings", "motion", "seam_steps"]


class Chirp(GoalTrajectory):
    """``alpha * sin(phi(t))`` with the frequency rising linearly from ``omega0`` to ``omega1`` (rad/step) over
    ``steps`` steps, then held at ``omega1``: ``phi(t) = omega0 t + (omega1 - omega0) t^2 / (2 steps)``."""

    def __init__(self, alpha: float, omega0: float, omega1: float, steps: int) -> None:
        self.alpha = _finite(alpha, "alpha")
        self.omega0 = _finite(omega0, "omega0")
        self.omega1 = _finite(omega1, "omega1")
        self.steps = int(steps)
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps!r}")

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        x = np.minimum(t.astype(np.float64), self.steps)
        k = (self.omega1 - self.omega0) / (2.0 * self.steps)
        phase = self.omega0 * x + k * x * x + self.omega1 * (t - x)
        return self.alpha * np.sin(phase)

    def __repr__(self) -> str:
        return f"Chirp(alpha={self.alpha!r}, omega0={self.omega0!r}, omega1={self.omega1!r}, steps={self.steps!r})"


class Triangle(GoalTrajectory):
    """A constant-speed sweep between ``-amplitude`` and ``+amplitude`` rad at ``speed`` rad/s, starting at 0 and
    going up first; it reverses instantly at each end (a triangle wave)."""

    def __init__(self, amplitude: float, speed: float, dt: float = 0.04) -> None:
        self.amplitude = _finite(amplitude, "amplitude")
        self.speed = _finite(speed, "speed")
        if self.amplitude <= 0 or self.speed <= 0:
            raise ValueError(f"amplitude and speed must be > 0, got {amplitude!r}, {speed!r}")
        self.dt = float(dt)

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        a = self.amplitude
        s = (t.astype(np.float64) * self.speed * self.dt + a) % (4.0 * a)  # 0 .. 4a over one period, 0 at -a
        return np.where(s < 2.0 * a, s - a, 3.0 * a - s)

    def __repr__(self) -> str:
        return f"Triangle(amplitude={self.amplitude!r}, speed={self.speed!r})"


def fast_swings(seed: int, max_speed: float = 5.0) -> HumanLike:
    """Large minimum-jerk swings with holds between them, as fast as ``max_speed`` rad/s (seeded)."""
    return HumanLike(
        int(seed),
        horizon=400,
        max_speed=max_speed,
        weights={"min_jerk": 0.6, "hold": 0.4},
        start=0.0,
        hold_steps=(10, 40),
        move_steps=(15, 40),
    )


def seam_steps(seed: int, hold: int = 60, n: int = 6) -> SequentialGoals:
    """Held goals on either side of the +-pi seam: from 0 to ``pi - d``, then back and forth across pi, ``pi + d``,
    ``pi - d``, ... with each ``d`` drawn in 0.45-0.75 rad, so each jump is 0.9-1.5 rad the short way round and
    crosses the seam (on the ``-pi`` side for half the seeds); ``hold`` steps each (seeded)."""
    rng = np.random.default_rng(int(seed))
    side = 1.0 if rng.random() < 0.5 else -1.0
    d = rng.uniform(0.45, 0.75, n - 1)
    angles = [0.0] + [side * (math.pi + (d[k] if k % 2 else -d[k])) for k in range(n - 1)]
    return SequentialGoals(angles, [hold] * len(angles))


JUMP_HOLD_STEPS: tuple[int, int] = (20, 50)
"""Steps each goal of :func:`held_jumps` is held, drawn uniformly in this range (both ends included)."""


def held_jumps(seed: int, horizon: int, hold_steps: tuple[int, int] = JUMP_HOLD_STEPS) -> SequentialGoals:
    """Held goals that jump: uniform random angles in [-pi, pi), each held for a uniform random ``hold_steps``
    count, covering ``horizon`` steps (seeded). A step of up to pi from a block that has been holding a goal, as the
    large steps and the validation's later goals ask, which upstream's one held goal per episode only asks from the
    reset pose (the training option ``jump_fraction``)."""
    lo, hi = (int(hold_steps[0]), int(hold_steps[1]))
    if not 1 <= lo <= hi or horizon < 1:
        raise ValueError(f"need 1 <= hold_steps[0] <= hold_steps[1] and horizon >= 1, got {hold_steps!r}, {horizon!r}")
    rng = np.random.default_rng(int(seed))
    holds: list[int] = []
    while sum(holds) < horizon:
        holds.append(int(rng.integers(lo, hi + 1)))
    angles = rng.uniform(-math.pi, math.pi, len(holds))
    return SequentialGoals(angles, holds)


MOTIONS: dict[str, str] = {
    "chirp": "0.6 rad sinusoid, frequency rising 0.03 -> 0.2 rad/step over 300 steps (peak 3 rad/s)",
    "triangle": "sweeps between -1.5 and 1.5 rad at 3 rad/s, reversing instantly",
    "swings": "minimum-jerk swings with holds, up to 5 rad/s (HumanLike, seeded)",
    "seam": "held goals jumping 0.9-1.5 rad across the +-pi seam, 60 steps each (seeded)",
}
"""The motion suite: name -> what the goal does."""


def motion(name: str, seed: int) -> GoalTrajectory:
    """The goal of motion ``name`` (:data:`MOTIONS`) for trial seed ``seed``."""
    if name == "chirp":
        return Chirp(0.6, 0.03, 0.2, 300)
    if name == "triangle":
        return Triangle(1.5, 3.0)
    if name == "swings":
        return fast_swings(seed)
    if name == "seam":
        return seam_steps(seed)
    raise ValueError(f"unknown motion {name!r}; expected one of {', '.join(MOTIONS)}")
