"""Goal trajectories for EFOLD telemanipulation.

A *goal* is the target z-rotation angle of the block, in **radians**.  The
control loop runs at :data:`CONTROL_HZ` = 25 Hz, so one step lasts
:data:`DT` = 0.04 s.  A goal trajectory is any callable ``f(t: int) -> float``
that maps the integer step index ``t >= 0`` to a goal angle in radians (see
:class:`GoalFunction`).

The classes in this module are all plain, picklable objects (no lambdas or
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
"""

from __future__ import annotations

import math
import operator
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Literal, Protocol, Union, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from efold_lib.common import CONTROL_HZ, DT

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

#: Header line written by :func:`save_csv`.
CSV_HEADER: str = "step,goal_rad"
#: Segment kinds that :class:`HumanLike` strings together.
SEGMENT_KINDS: tuple[str, ...] = ("hold", "min_jerk", "ramp", "sinusoid")

FloatArray = NDArray[np.float64]
PathLike = Union[str, "os.PathLike[str]"]

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- #
# Helpers
# --------------------------------------------------------------------------- #
def _as_step(t: object, name: str = "t") -> int:
    """Return ``t`` as a Python int step index (>= 0), or raise TypeError/ValueError."""
    try:
        i = operator.index(t)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be an integer step index, got {t!r}") from None
    if i < 0:
        raise ValueError(f"{name} must be >= 0 (step index), got {i}")
    return int(i)


def _as_count(n: object, name: str = "n") -> int:
    """Return ``n`` as a non-negative int count."""
    try:
        i = operator.index(n)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {n!r}") from None
    if i < 0:
        raise ValueError(f"{name} must be >= 0, got {i}")
    return int(i)


def _finite(x: object, name: str) -> float:
    """Return ``x`` as a finite float, or raise ValueError."""
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v


def _range_pair(r: object, name: str, *, positive: bool = False) -> tuple[float, float]:
    """Validate a ``(low, high)`` pair with ``low <= high`` (and ``low > 0`` if positive)."""
    try:
        lo, hi = r  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair, got {r!r}") from None
    lo_f, hi_f = _finite(lo, f"{name}[0]"), _finite(hi, f"{name}[1]")
    if lo_f > hi_f:
        raise ValueError(f"{name} must satisfy low <= high, got {r!r}")
    if positive and lo_f <= 0.0:
        raise ValueError(f"{name} must be > 0, got {r!r}")
    return lo_f, hi_f


def _int_range_pair(r: object, name: str) -> tuple[int, int]:
    """Validate a ``(low, high)`` pair of step counts with ``1 <= low <= high``."""
    try:
        lo, hi = r  # type: ignore[misc]
        lo_i, hi_i = operator.index(lo), operator.index(hi)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair of integers, got {r!r}") from None
    if not 1 <= lo_i <= hi_i:
        raise ValueError(f"{name} must satisfy 1 <= low <= high, got {r!r}")
    return int(lo_i), int(hi_i)


def wrap_angle(x: ArrayLike) -> np.ndarray | float:
    """Wrap angle(s) ``x`` (radians) into the half-open interval (-pi, pi].

    Vectorised: a scalar gives a float, an array gives a float64 array of the
    same shape.  ``wrap_angle(pi) == pi``, ``wrap_angle(-pi) == pi``,
    ``wrap_angle(3*pi/2) == -pi/2``.  NaN stays NaN.
    """
    a = np.asarray(x, dtype=np.float64)
    # pi - mod(pi - x, 2 pi) lies in (-pi, pi] except when mod rounds up to 2 pi.
    y = math.pi - np.mod(math.pi - a, _TWO_PI)
    y = np.where(y <= -math.pi, y + _TWO_PI, y)
    if y.ndim == 0:
        return float(y)
    return y


# --------------------------------------------------------------------------- #
# Protocol and base class
# --------------------------------------------------------------------------- #
@runtime_checkable
class GoalFunction(Protocol):
    """Anything that maps an integer control step ``t`` (0.04 s each) to a goal angle in radians."""

    def __call__(self, t: int) -> float:  # pragma: no cover - protocol
        ...


class GoalTrajectory:
    """Base class of the goal trajectories in this module.

    Subclasses implement :meth:`_eval`, a vectorised evaluation on an int64
    array of step indices (all ``>= 0``).  Every trajectory is defined for all
    steps ``t >= 0``; negative or non-integer steps are rejected.
    """

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        """Goal angles (rad) at the step indices ``t`` (int64 array, all >= 0)."""
        raise NotImplementedError

    @property
    def natural_length(self) -> int | None:
        """Number of steps that define the trajectory (None if it is infinite/analytic).

        Used by :func:`save_csv` when ``n`` is not given.
        """
        return None

    def __call__(self, t: int) -> float:
        """Goal angle in radians at step ``t`` (int, ``t >= 0``, one step = 0.04 s)."""
        i = _as_step(t)
        return float(self._eval(np.array([i], dtype=np.int64))[0])

    def values(self, n: int, start: int = 0) -> FloatArray:
        """Goal angles (rad) of the ``n`` steps ``start, ..., start + n - 1`` as a float64 array."""
        n_i = _as_count(n)
        s = _as_step(start, "start")
        return np.asarray(self._eval(np.arange(s, s + n_i, dtype=np.int64)), dtype=np.float64)

    def at(self, steps: ArrayLike) -> FloatArray:
        """Goal angles (rad) at arbitrary integer step indices (any shape, all >= 0)."""
        a = np.asarray(steps)
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise TypeError(f"steps must be integer step indices, got dtype {a.dtype}")
        a = a.astype(np.int64)
        if a.size and a.min() < 0:
            raise ValueError("steps must be >= 0 (step indices)")
        flat = np.asarray(self._eval(a.ravel()), dtype=np.float64)
        return flat.reshape(a.shape)


def evaluate(goal: GoalFunction, n: int, start: int = 0) -> FloatArray:
    """Goal angles (rad) of steps ``start .. start + n - 1`` for any goal callable.

    Uses the vectorised :meth:`GoalTrajectory.values` when available, otherwise
    calls ``goal(t)`` once per step.
    """
    n_i = _as_count(n)
    s = _as_step(start, "start")
    if isinstance(goal, GoalTrajectory):
        return goal.values(n_i, s)
    if not callable(goal):
        raise TypeError(f"goal must be callable f(t: int) -> float, got {type(goal).__name__}")
    return np.array([float(goal(t)) for t in range(s, s + n_i)], dtype=np.float64)


# --------------------------------------------------------------------------- #
# Analytic trajectories
# --------------------------------------------------------------------------- #
class Sinusoid(GoalTrajectory):
    """Sinusoidal goal ``G(t) = offset + alpha * sin(omega * t + phase)``.

    Parameters
    ----------
    alpha:
        Amplitude in radians (paper: 0.5 or 1.0 rad).
    omega:
        Angular frequency in **radians per step** (paper: 0.1 or 0.05 rad/step;
        multiply by :data:`CONTROL_HZ` for rad/s).
    offset:
        Centre angle in radians.
    phase:
        Phase at ``t = 0`` in radians.
    """

    def __init__(self, alpha: float, omega: float, offset: float = 0.0, phase: float = 0.0) -> None:
        self.alpha: float = _finite(alpha, "alpha")
        self.omega: float = _finite(omega, "omega")
        self.offset: float = _finite(offset, "offset")
        self.phase: float = _finite(phase, "phase")

    @property
    def max_speed(self) -> float:
        """Peak angular speed ``|alpha * omega| * CONTROL_HZ`` in rad/s."""
        return abs(self.alpha * self.omega) * CONTROL_HZ

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        return self.offset + self.alpha * np.sin(self.omega * t.astype(np.float64) + self.phase)

    def __repr__(self) -> str:
        return f"Sinusoid(alpha={self.alpha!r}, omega={self.omega!r}, offset={self.offset!r}, phase={self.phase!r})"


class Step(GoalTrajectory):
    """Step goal: ``initial`` (rad) for steps ``t < t0``, ``amplitude`` (rad) for ``t >= t0``.

    Parameters
    ----------
    t0:
        Integer step index at which the goal switches (one step = 0.04 s).
    amplitude:
        Goal angle in radians from step ``t0`` on.
    initial:
        Goal angle in radians before step ``t0``.
    """

    def __init__(self, t0: int, amplitude: float, initial: float = 0.0) -> None:
        try:
            self.t0: int = int(operator.index(t0))
        except TypeError:
            raise TypeError(f"t0 must be an integer step index, got {t0!r}") from None
        self.amplitude: float = _finite(amplitude, "amplitude")
        self.initial: float = _finite(initial, "initial")

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        return np.where(t < self.t0, self.initial, self.amplitude).astype(np.float64)

    def __repr__(self) -> str:
        return f"Step(t0={self.t0!r}, amplitude={self.amplitude!r}, initial={self.initial!r})"


class Constant(GoalTrajectory):
    """Constant goal ``angle`` (radians) at every step."""

    def __init__(self, angle: float) -> None:
        self.angle: float = _finite(angle, "angle")

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        return np.full(t.shape, self.angle, dtype=np.float64)

    def __repr__(self) -> str:
        return f"Constant(angle={self.angle!r})"


class SequentialGoals(GoalTrajectory):
    """Piecewise-constant sequence of held goals.

    Goal ``angles[i]`` (rad) is held for ``hold_steps[i]`` steps (0.04 s each),
    one after the other, starting at step 0; after the last segment the last
    goal is held forever.

    Parameters
    ----------
    angles:
        Goal angles in radians (at least one, all finite).
    hold_steps:
        Steps each goal is held: one int (>= 1) for all goals, or one per goal.
    """

    def __init__(self, angles: ArrayLike, hold_steps: int | ArrayLike) -> None:
        a = np.asarray(angles, dtype=np.float64).reshape(-1)
        if a.size == 0:
            raise ValueError("angles must contain at least one goal")
        if not np.all(np.isfinite(a)):
            raise ValueError("angles must be finite")
        h_arr = np.asarray(hold_steps)
        if h_arr.size and not np.issubdtype(h_arr.dtype, np.integer):
            raise ValueError(f"hold_steps must be integers, got {hold_steps!r}")
        h = np.broadcast_to(h_arr.astype(np.int64), a.shape) if h_arr.ndim == 0 else h_arr.astype(np.int64)
        if h.shape != a.shape:
            raise ValueError(f"hold_steps must be one int or one per goal ({a.size}), got {h.size} values")
        if np.any(h < 1):
            raise ValueError("hold_steps must all be >= 1")
        self.angles: FloatArray = a.copy()
        self.hold_steps: NDArray[np.int64] = np.array(h, dtype=np.int64)
        self._ends: NDArray[np.int64] = np.cumsum(self.hold_steps)

    @property
    def total_steps(self) -> int:
        """Total number of steps covered by all segments (after this, the last goal is held)."""
        return int(self._ends[-1])

    @property
    def natural_length(self) -> int | None:
        return self.total_steps

    @property
    def switch_steps(self) -> NDArray[np.int64]:
        """Step index at which each goal starts (first is 0)."""
        return np.concatenate(([0], self._ends[:-1])).astype(np.int64)

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        idx = np.searchsorted(self._ends, t, side="right")
        return self.angles[np.minimum(idx, self.angles.size - 1)]

    def __repr__(self) -> str:
        return f"SequentialGoals(angles={self.angles.tolist()!r}, hold_steps={self.hold_steps.tolist()!r})"


class Recorded(GoalTrajectory):
    """A recorded goal trajectory: ``values[t]`` (rad) at step ``t``; holds the last value past the end.

    Parameters
    ----------
    values:
        One-dimensional array of goal angles in radians, one per 0.04 s step
        (non-empty, all finite).
    """

    def __init__(self, values: ArrayLike) -> None:
        a = np.array(values, dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"recorded goals must be a 1-D array, got shape {a.shape}")
        if a.size == 0:
            raise ValueError("recorded goals must contain at least one value")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise ValueError(f"recorded goals must be finite; step {int(bad[0])} is {a[bad[0]]!r}")
        a.setflags(write=False)
        self.samples: FloatArray = a

    def __len__(self) -> int:
        return int(self.samples.size)

    @property
    def natural_length(self) -> int | None:
        return len(self)

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        return self.samples[np.minimum(t, self.samples.size - 1)]

    def __repr__(self) -> str:
        return f"Recorded(<{self.samples.size} steps>)"


# --------------------------------------------------------------------------- #
# Human-like random goals
# --------------------------------------------------------------------------- #
_DEFAULT_WEIGHTS: dict[str, float] = {"hold": 0.3, "min_jerk": 0.35, "ramp": 0.15, "sinusoid": 0.2}
_SPEED_SAFETY = 1.0 - 1e-9  # design speeds a hair below the bound, so rounding never exceeds it


def _min_jerk_profile(s: FloatArray) -> FloatArray:
    """Minimum-jerk position profile ``10 s^3 - 15 s^4 + 6 s^5`` for ``s`` in [0, 1]."""
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def _rate_limit(start: float, seg: FloatArray, max_step: float) -> FloatArray:
    """Limit ``|seg[k] - seg[k-1]|`` (with ``seg[-1] := start``) to ``max_step``; safety net only."""
    out = np.empty_like(seg)
    prev = start
    for k, v in enumerate(seg):
        prev = prev + min(max(v - prev, -max_step), max_step)
        out[k] = prev
    return out


class HumanLike(GoalTrajectory):
    """Seeded random goal trajectory that mimics a human operator.

    The trajectory strings together random segments, each starting where the
    previous one ended (no jumps):

    * ``"hold"`` -- keep the current angle for a random number of steps;
    * ``"min_jerk"`` -- move to a random target with the minimum-jerk profile
      ``10 s^3 - 15 s^4 + 6 s^5`` (``s`` = normalised time);
    * ``"ramp"`` -- move to a random target at a random constant speed;
    * ``"sinusoid"`` -- oscillate ``c + alpha * sin(omega * k + phi)`` with random
      ``alpha``, ``omega``, phase chosen so the segment starts at the current angle.

    Guarantees for every step ``t``: ``angle_range[0] <= G(t) <= angle_range[1]``
    and ``|G(t+1) - G(t)| <= max_speed * DT`` (durations, amplitudes and
    frequencies are chosen to respect the bound; the result is also clipped).

    Determinism: everything is drawn from ``np.random.default_rng(seed)`` in
    sequence, so ``G(t)`` depends only on the parameters, never on the order in
    which steps are queried.  The first ``horizon`` steps are generated at
    construction; beyond them ``after_horizon`` decides.

    Parameters
    ----------
    seed:
        Integer seed of ``np.random.default_rng`` (required; same seed and
        parameters give the same trajectory).
    horizon:
        Number of steps (0.04 s each) generated up front; default 1000 (40 s).
    angle_range:
        ``(low, high)`` in radians; the trajectory never leaves this closed
        interval.  Default ``(-pi, pi)``.
    max_speed:
        Bound on the goal's angular speed in **rad/s** (default 2.0 rad/s,
        i.e. 0.08 rad per step).
    weights:
        Relative probabilities of the segment kinds, a mapping with keys from
        :data:`SEGMENT_KINDS`; kinds left out get weight 0.  Default
        ``{"hold": 0.3, "min_jerk": 0.35, "ramp": 0.15, "sinusoid": 0.2}``.
    start:
        Angle at step 0 in radians (must lie in ``angle_range``); ``None``
        draws it uniformly from ``angle_range``.
    hold_steps:
        ``(min, max)`` duration of a hold, in steps (default (10, 75), i.e. 0.4-3 s).
    move_steps:
        ``(min, max)`` duration of a minimum-jerk move, in steps (default
        (15, 100), i.e. 0.6-4 s); lengthened when needed to respect ``max_speed``
        (peak speed of the profile is 1.875 * distance / duration).
    ramp_speed:
        ``(min, max)`` constant speed of a ramp in rad/s (default (0.5, 1.5));
        the upper end is capped at ``max_speed``.
    sin_alpha:
        ``(min, max)`` sinusoid amplitude in radians (default (0.1, 1.0));
        capped so that ``alpha * omega <= max_speed * DT`` and the oscillation
        fits in ``angle_range``.
    sin_omega:
        ``(min, max)`` sinusoid angular frequency in rad/step (default (0.02, 0.1)).
    sin_periods:
        ``(min, max)`` duration of a sinusoid segment in periods (default (0.5, 2.0)).
    after_horizon:
        ``"continue"`` (default): keep generating segments lazily past
        ``horizon``; ``"hold"``: hold the angle of step ``horizon - 1`` forever.
    """

    def __init__(
        self,
        seed: int,
        horizon: int = 1000,
        angle_range: tuple[float, float] = (-math.pi, math.pi),
        max_speed: float = 2.0,
        weights: Mapping[str, float] | None = None,
        start: float | None = None,
        hold_steps: tuple[int, int] = (10, 75),
        move_steps: tuple[int, int] = (15, 100),
        ramp_speed: tuple[float, float] = (0.5, 1.5),
        sin_alpha: tuple[float, float] = (0.1, 1.0),
        sin_omega: tuple[float, float] = (0.02, 0.1),
        sin_periods: tuple[float, float] = (0.5, 2.0),
        after_horizon: Literal["continue", "hold"] = "continue",
    ) -> None:
        try:
            self.seed: int = int(operator.index(seed))
        except TypeError:
            raise TypeError(f"seed must be an integer, got {seed!r}") from None
        self.horizon: int = _as_count(horizon, "horizon")
        if self.horizon < 1:
            raise ValueError("horizon must be >= 1 step")
        lo, hi = _range_pair(angle_range, "angle_range")
        if not lo < hi:
            raise ValueError(f"angle_range must satisfy low < high, got {angle_range!r}")
        self.angle_range: tuple[float, float] = (lo, hi)
        self.max_speed: float = _finite(max_speed, "max_speed")
        if self.max_speed <= 0.0:
            raise ValueError(f"max_speed must be > 0 rad/s, got {max_speed!r}")

        w = dict(_DEFAULT_WEIGHTS) if weights is None else dict(weights)
        unknown = set(w) - set(SEGMENT_KINDS)
        if unknown:
            raise ValueError(f"unknown segment kinds in weights: {sorted(unknown)}; use {SEGMENT_KINDS}")
        wv = np.array([_finite(w.get(k, 0.0), f"weights[{k!r}]") for k in SEGMENT_KINDS])
        if np.any(wv < 0.0) or wv.sum() <= 0.0:
            raise ValueError(f"weights must be >= 0 with a positive sum, got {w!r}")
        self.weights: dict[str, float] = {k: float(v) for k, v in zip(SEGMENT_KINDS, wv)}
        self._probs: FloatArray = wv / wv.sum()

        self.hold_steps: tuple[int, int] = _int_range_pair(hold_steps, "hold_steps")
        self.move_steps: tuple[int, int] = _int_range_pair(move_steps, "move_steps")
        self.ramp_speed: tuple[float, float] = _range_pair(ramp_speed, "ramp_speed", positive=True)
        self.sin_alpha: tuple[float, float] = _range_pair(sin_alpha, "sin_alpha", positive=True)
        self.sin_omega: tuple[float, float] = _range_pair(sin_omega, "sin_omega", positive=True)
        self.sin_periods: tuple[float, float] = _range_pair(sin_periods, "sin_periods", positive=True)
        if after_horizon not in ("continue", "hold"):
            raise ValueError(f"after_horizon must be 'continue' or 'hold', got {after_horizon!r}")
        self.after_horizon: str = after_horizon

        self._rng: np.random.Generator = np.random.default_rng(self.seed)
        if start is None:
            s0 = float(self._rng.uniform(lo, hi))
        else:
            s0 = _finite(start, "start")
            if not lo <= s0 <= hi:
                raise ValueError(f"start={s0!r} rad lies outside angle_range {self.angle_range!r}")
        self.start: float = s0
        self._buf: FloatArray = np.array([s0], dtype=np.float64)
        #: (kind, first step, number of steps) of every generated segment.
        self.segments: list[tuple[str, int, int]] = []
        self._extend(self.horizon)

    # -- properties ---------------------------------------------------------
    @property
    def max_step_change(self) -> float:
        """Largest allowed change of the goal between consecutive steps, ``max_speed * DT`` (rad)."""
        return self.max_speed * DT

    @property
    def natural_length(self) -> int | None:
        return self.horizon

    # -- generation ---------------------------------------------------------
    def _extend(self, length: int) -> None:
        """Generate whole segments until at least ``length`` steps exist."""
        if self._buf.size >= length:
            return
        chunks = [self._buf]
        size = self._buf.size
        cur = float(self._buf[-1])
        while size < length:
            kind = SEGMENT_KINDS[int(self._rng.choice(len(SEGMENT_KINDS), p=self._probs))]
            seg = self._segment(kind, cur)
            self.segments.append((kind, size, int(seg.size)))
            chunks.append(seg)
            size += seg.size
            cur = float(seg[-1])
        self._buf = np.concatenate(chunks)

    def _segment(self, kind: str, cur: float) -> FloatArray:
        """Values of one segment for its steps 1..D (step 0 is ``cur``, the previous end)."""
        rng = self._rng
        lo, hi = self.angle_range
        vstep = self.max_step_change * _SPEED_SAFETY  # rad/step
        if kind == "hold":
            d = int(rng.integers(self.hold_steps[0], self.hold_steps[1] + 1))
            return np.full(d, cur, dtype=np.float64)
        if kind == "min_jerk":
            target = float(rng.uniform(lo, hi))
            dist = abs(target - cur)
            d_req = math.ceil(1.875 * dist / vstep) if dist > 0.0 else 1
            d = max(int(rng.integers(self.move_steps[0], self.move_steps[1] + 1)), d_req, 1)
            s = np.arange(1, d + 1, dtype=np.float64) / d
            seg = cur + (target - cur) * _min_jerk_profile(s)
        elif kind == "ramp":
            target = float(rng.uniform(lo, hi))
            v_hi = min(self.ramp_speed[1], self.max_speed)
            v_lo = min(self.ramp_speed[0], v_hi)
            speed = float(rng.uniform(v_lo, v_hi)) * DT * _SPEED_SAFETY  # rad/step
            dist = abs(target - cur)
            d = max(1, math.ceil(dist / speed))
            seg = cur + (target - cur) * (np.arange(1, d + 1, dtype=np.float64) / d)
        elif kind == "sinusoid":
            omega = float(rng.uniform(*self.sin_omega))
            a_hi = min(self.sin_alpha[1], vstep / omega, 0.5 * (hi - lo) * _SPEED_SAFETY)
            a_lo = min(self.sin_alpha[0], a_hi)
            alpha = float(rng.uniform(a_lo, a_hi))
            # sin(phi) = u, centre c = cur - alpha*u; the oscillation [c - alpha, c + alpha]
            # must fit in [lo, hi]: u in [1 - (hi-cur)/alpha, (cur-lo)/alpha - 1] (non-empty
            # because 2 alpha <= hi - lo).
            u_lo = max(-1.0, 1.0 - (hi - cur) / alpha)
            u_hi = min(1.0, (cur - lo) / alpha - 1.0)
            u = float(rng.uniform(min(u_lo, u_hi), max(u_lo, u_hi)))
            phi = math.asin(u)
            if rng.random() < 0.5:  # other branch: start moving the other way
                phi = math.pi - phi
            centre = cur - alpha * u
            periods = float(rng.uniform(*self.sin_periods))
            d = max(1, int(round(periods * _TWO_PI / omega)))
            k = np.arange(1, d + 1, dtype=np.float64)
            seg = centre + alpha * np.sin(omega * k + phi)
        else:  # pragma: no cover - kinds are validated
            raise ValueError(f"unknown segment kind {kind!r}")
        seg = np.clip(seg, lo, hi)
        steps = np.abs(np.diff(seg, prepend=cur))
        if steps.max() > self.max_step_change:  # pragma: no cover - safety net for rounding
            seg = np.clip(_rate_limit(cur, seg, self.max_step_change), lo, hi)
        return seg

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        if t.size == 0:
            return np.empty(0, dtype=np.float64)
        if self.after_horizon == "hold":
            return self._buf[np.minimum(t, self.horizon - 1)]
        self._extend(int(t.max()) + 1)
        return self._buf[t]

    def __repr__(self) -> str:
        return (
            f"HumanLike(seed={self.seed!r}, horizon={self.horizon!r}, angle_range={self.angle_range!r}, "
            f"max_speed={self.max_speed!r}, after_horizon={self.after_horizon!r})"
        )


# --------------------------------------------------------------------------- #
# Factories
# --------------------------------------------------------------------------- #
def sinusoid(alpha: float, omega: float, offset: float = 0.0, phase: float = 0.0) -> Sinusoid:
    """Sinusoidal goal ``offset + alpha*sin(omega*t + phase)``; alpha, offset, phase in rad, omega in rad/step."""
    return Sinusoid(alpha, omega, offset, phase)


def step(t0: int, amplitude: float, initial: float = 0.0) -> Step:
    """Step goal: ``initial`` rad before step ``t0``, ``amplitude`` rad from ``t0`` on."""
    return Step(t0, amplitude, initial)


def constant(angle: float) -> Constant:
    """Constant goal of ``angle`` radians."""
    return Constant(angle)


def piecewise(angles: ArrayLike, hold_steps: int | ArrayLike) -> SequentialGoals:
    """Held goals: ``angles[i]`` (rad) for ``hold_steps`` (int or per goal) steps each, then hold the last."""
    return SequentialGoals(angles, hold_steps)


def _make_rng(rng_or_seed: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def validation_goals(
    rng_or_seed: np.random.Generator | int | None = None,
    n_goals: int = 3,
    hold_steps: int = 100,
    angle_range: tuple[float, float] = (-math.pi, math.pi),
) -> SequentialGoals:
    """Validation protocol: ``n_goals`` goals drawn uniformly from ``angle_range`` (rad), each held ``hold_steps``.

    Defaults follow the paper: 3 sequential goals uniform in (-pi, pi), each
    held 100 steps (4 s).  A Generator is advanced; an int/None seeds a new one.
    """
    n = _as_count(n_goals, "n_goals")
    if n < 1:
        raise ValueError("n_goals must be >= 1")
    lo, hi = _range_pair(angle_range, "angle_range")
    rng = _make_rng(rng_or_seed)
    return SequentialGoals(rng.uniform(lo, hi, size=n), hold_steps)


def from_array(values: ArrayLike) -> Recorded:
    """Recorded trajectory from an array of goal angles (rad), one per 0.04 s step."""
    return Recorded(values)


def random_human_like(rng_or_seed: np.random.Generator | int | None, **kw: object) -> HumanLike:
    """A :class:`HumanLike` goal; ``kw`` are its parameters (except ``seed``).

    An int is used as the seed directly; a Generator (advanced by one draw) or
    None (fresh OS entropy) supplies a 63-bit seed, so the result is still a
    plain, picklable, reproducible object (its ``seed`` attribute says which).
    """
    if isinstance(rng_or_seed, (int, np.integer)) and not isinstance(rng_or_seed, bool):
        seed = int(rng_or_seed)
    else:
        seed = int(_make_rng(rng_or_seed).integers(0, 2**63 - 1))
    return HumanLike(seed, **kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- #
# CSV
# --------------------------------------------------------------------------- #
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
