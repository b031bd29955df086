"""A scripted stand-in for the human operator: the true z angle (rad) of the operator's block over time.

:class:`StandInOperator` moves like a person turning a block on a table:

* **reaction delay**: it reacts to a new target about 0.2 s (seeded jitter) after it appears;
* **minimum-jerk moves**: every move is a quintic from the current position, velocity and
  acceleration to rest at the target (for a start at rest, the classic
  ``10 s^3 - 15 s^4 + 6 s^5`` profile), lasting ``a + b |distance|`` seconds (a Fitts-like law),
  lengthened so the peak speed stays under ``max_speed``; a new target mid-move re-plans smoothly;
* **tremor**: physiological tremor (two components at 8-12 Hz, a few milliradians) plus a slow
  postural sway, a deterministic function of time;
* **occasional holds**: pauses between moves, now and then a long one.

Two modes. Left alone (``target is None``) it picks its own random targets in ``angle_range``.
Given a ``target`` (``op.target = x`` or ``op.set_target(x, t)``; Pong sets it to where the ball
will be), it chases it: the target it acts on is the one of ``reaction_s`` ago, and it re-plans
whenever that perceived target is more than ``deadband`` away from where its current move ends.

Query it with non-decreasing times: ``op.angle(t)`` (s) returns the block's true angle. The same
seed and the same query times give the same angles.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from efold_lib.goals import DT

__all__ = ["StandInOperator", "quintic_coefficients"]


def quintic_coefficients(p0: float, v0: float, a0: float, pf: float, duration: float) -> np.ndarray:
    """Coefficients ``c[0..5]`` of ``p(s) = sum c_i s^i`` (s in seconds from the start) that go from
    position/velocity/acceleration ``(p0, v0, a0)`` to rest at ``pf`` in ``duration`` s (minimum jerk)."""
    T = float(duration)
    if not T > 0:
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    c0, c1, c2 = p0, v0, 0.5 * a0
    # remaining three from p(T) = pf, p'(T) = 0, p''(T) = 0
    d = pf - (c0 + c1 * T + c2 * T * T)
    e = -(c1 + 2 * c2 * T)
    f = -(2 * c2)
    T3, T4, T5 = T**3, T**4, T**5
    A = np.array([[T3, T4, T5], [3 * T * T, 4 * T3, 5 * T4], [6 * T, 12 * T * T, 20 * T3]])
    c3, c4, c5 = np.linalg.solve(A, np.array([d, e, f]))
    return np.array([c0, c1, c2, c3, c4, c5], dtype=np.float64)


class _Move:
    __slots__ = ("t0", "duration", "coef", "end")

    def __init__(self, t0: float, duration: float, coef: np.ndarray, end: float) -> None:
        self.t0, self.duration, self.coef, self.end = t0, duration, coef, end

    def state(self, t: float) -> tuple[float, float, float]:
        s = min(max(t - self.t0, 0.0), self.duration)
        c = self.coef
        p = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
        v = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
        a = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
        if t - self.t0 >= self.duration:
            return self.end, 0.0, 0.0
        return float(p), float(v), float(a)


class StandInOperator:
    """Scripted, seeded, human-like operator (see the module docstring). Angles in rad, times in s.

    Args:
        seed: seed of every random draw (targets, holds, reaction jitter, tremor phases).
        start: the block's angle at ``t = 0``.
        angle_range: ``(low, high)`` of the targets it picks itself (rad).
        reaction_s: mean reaction delay (s); ``reaction_jitter_s`` its standard deviation.
        move_time: ``(a, b)`` of the movement time ``a + b * |distance|`` (s, s/rad).
        max_speed: upper bound on the planned peak speed (rad/s).
        min_move: smallest distance of a self-chosen move (rad).
        hold_s: ``(min, max)`` of the pauses between its own moves (s); with probability ``long_hold_prob``
            a pause lasts ``long_hold_s`` instead.
        tremor_rad: amplitude (rad) of each of the two tremor components; ``sway_rad`` of the slow sway.
        deadband: chasing re-plans when the perceived target moves this far (rad) from the planned end.
        pause_rate: in chase mode, pauses per second (the operator looks away), each ``pause_s`` long.
        target: initial target (``None``: self-driven).
    """

    def __init__(
        self,
        seed: int = 0,
        start: float = 0.0,
        angle_range: tuple[float, float] = (-2.0, 2.0),
        reaction_s: float = 0.2,
        reaction_jitter_s: float = 0.03,
        move_time: tuple[float, float] = (0.45, 0.35),
        max_speed: float = 2.5,
        min_move: float = 0.3,
        hold_s: tuple[float, float] = (0.3, 1.2),
        long_hold_prob: float = 0.2,
        long_hold_s: tuple[float, float] = (1.5, 3.0),
        tremor_rad: float = 0.003,
        sway_rad: float = 0.01,
        deadband: float = 0.03,
        pause_rate: float = 0.05,
        pause_s: tuple[float, float] = (0.3, 0.8),
        target: float | None = None,
    ) -> None:
        lo, hi = (float(x) for x in angle_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"angle_range must be finite with low < high, got {angle_range!r}")
        for name, v in (
            ("start", start),
            ("reaction_s", reaction_s),
            ("max_speed", max_speed),
            ("tremor_rad", tremor_rad),
            ("sway_rad", sway_rad),
        ):
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if max_speed <= 0 or reaction_s < 0:
            raise ValueError("max_speed must be > 0 and reaction_s >= 0")
        self.seed = int(seed)
        self.start = float(start)
        self.angle_range = (lo, hi)
        self.reaction_s = float(reaction_s)
        self.reaction_jitter_s = float(reaction_jitter_s)
        self.move_time = (float(move_time[0]), float(move_time[1]))
        self.max_speed = float(max_speed)
        self.min_move = float(min_move)
        self.hold_s = (float(hold_s[0]), float(hold_s[1]))
        self.long_hold_prob = float(long_hold_prob)
        self.long_hold_s = (float(long_hold_s[0]), float(long_hold_s[1]))
        self.tremor_rad = float(tremor_rad)
        self.sway_rad = float(sway_rad)
        self.deadband = float(deadband)
        self.pause_rate = float(pause_rate)
        self.pause_s = (float(pause_s[0]), float(pause_s[1]))
        self._initial_target = target
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to ``t = 0`` at ``start`` with the same seed (the same future)."""
        self.rng = np.random.default_rng(self.seed)
        tr = np.random.default_rng([self.seed, 1])  # tremor: its own stream, so it never shifts the moves
        self._tremor = [(float(tr.uniform(8.0, 12.0)), float(tr.uniform(0, 2 * math.pi))) for _ in range(2)]
        self._sway = [(float(tr.uniform(0.15, 0.45)), float(tr.uniform(0, 2 * math.pi))) for _ in range(2)]
        self._move = _Move(0.0, 1e-9, np.array([self.start, 0, 0, 0, 0, 0.0]), self.start)
        self._t = 0.0
        self._target: float | None = None
        self._targets: deque[tuple[float, float | None]] = deque()  # (time seen, target) history
        self._perceived: float | None = None
        self._paused_until = -math.inf
        self._next_pause = self._draw_pause_gap(0.0)
        self._next_decision = self._draw_hold(0.0)
        self.moves = 0
        if self._initial_target is not None:
            self.set_target(self._initial_target, 0.0)

    @property
    def t(self) -> float:
        """Time (s) of the last query."""
        return self._t

    @property
    def target(self) -> float | None:
        """The target it chases (rad), ``None`` when it moves on its own. Setting it stamps the change with the
        time of the last query (use :meth:`set_target` to give the time)."""
        return self._target

    @target.setter
    def target(self, value: float | None) -> None:
        self.set_target(value, None)

    def set_target(self, value: float | None, t: float | None = None) -> None:
        """Chase ``value`` (rad; ``None``: back to self-driven), seen at time ``t`` (s; default the last query)."""
        if value is not None:
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"target must be finite or None, got {value!r}")
        when = self._t if t is None else max(float(t), self._t)
        self._target = value
        self._targets.append((when, value))

    def _reaction(self) -> float:
        return max(0.05, self.reaction_s + self.reaction_jitter_s * float(self.rng.standard_normal()))

    def _draw_hold(self, t: float) -> float:
        if self.rng.random() < self.long_hold_prob:
            return t + float(self.rng.uniform(*self.long_hold_s))
        return t + float(self.rng.uniform(*self.hold_s))

    def _draw_pause_gap(self, t: float) -> float:
        return t + (float(self.rng.exponential(1.0 / self.pause_rate)) if self.pause_rate > 0 else math.inf)

    def _plan(self, t: float, target: float) -> None:
        p, v, a = self._move.state(t)
        dist = abs(target - p)
        duration = self.move_time[0] + self.move_time[1] * dist
        duration = max(duration, 1.875 * dist / self.max_speed, 2 * DT)
        self._move = _Move(t, duration, quintic_coefficients(p, v, a, target, duration), target)
        self.moves += 1

    # ------------------------------------------------------------------ queries
    def _advance(self, t: float) -> None:
        if t < self._t - 1e-12:
            raise ValueError(f"StandInOperator is queried with non-decreasing times; got {t} after {self._t}")
        if self._target is None and not (self._targets and self._targets[-1][1] is not None):
            # self-driven: process the decisions due up to t, in order
            while self._next_decision <= t:
                td = self._next_decision
                p_end = self._move.end
                lo, hi = self.angle_range
                for _ in range(20):
                    goal = float(self.rng.uniform(lo, hi))
                    if abs(goal - p_end) >= self.min_move:
                        break
                start = td + self._reaction()
                self._plan(start, goal)
                self._next_decision = self._draw_hold(self._move.t0 + self._move.duration)
        else:
            # chase: the target perceived now is the one shown reaction_s ago
            delay = self.reaction_s
            while self._targets and self._targets[0][0] <= t - delay:
                self._perceived = self._targets.popleft()[1]
            if self._perceived is None:
                if self._target is None:
                    self._next_decision = max(self._next_decision, t)
            else:
                if t >= self._next_pause:
                    self._paused_until = t + float(self.rng.uniform(*self.pause_s))
                    self._next_pause = self._draw_pause_gap(self._paused_until)
                if t >= self._paused_until and abs(self._perceived - self._move.end) > self.deadband:
                    self._plan(t, self._perceived)
        self._t = max(self._t, t)

    def planned(self, t: float) -> float:
        """The intended angle at time ``t`` (rad), without tremor."""
        self._advance(float(t))
        return self._move.state(float(t))[0]

    def tremor(self, t: float) -> float:
        """Tremor and sway at time ``t`` (rad)."""
        tt = float(t)
        x = sum(self.tremor_rad * math.sin(2 * math.pi * f * tt + ph) for f, ph in self._tremor)
        x += sum(self.sway_rad * math.sin(2 * math.pi * f * tt + ph) for f, ph in self._sway)
        return x

    def angle(self, t: float) -> float:
        """The operator block's true angle (rad) at time ``t`` (s; non-decreasing across calls)."""
        return self.planned(t) + self.tremor(t)

    __call__ = angle

    def values(self, n: int, dt: float = DT, t0: float = 0.0) -> np.ndarray:
        """Angles (rad) at ``t0 + k dt`` for ``k = 0 .. n-1`` (advances the operator)."""
        return np.array([self.angle(t0 + k * dt) for k in range(int(n))], dtype=np.float64)

    def __repr__(self) -> str:
        mode = "self-driven" if self._target is None else f"chasing {self._target:.3f}"
        return f"StandInOperator(seed={self.seed}, t={self._t:.2f} s, {mode})"

    def describe(self) -> dict[str, Any]:
        """Parameters as a dict (for logs)."""
        return {
            "seed": self.seed,
            "start": self.start,
            "angle_range": list(self.angle_range),
            "reaction_s": self.reaction_s,
            "move_time": list(self.move_time),
            "max_speed": self.max_speed,
            "tremor_rad": self.tremor_rad,
            "sway_rad": self.sway_rad,
        }
