"""Goal trajectories: the goal-function interface, the analytic and recorded trajectories, their factories.

A *goal* is the target z-rotation angle of the block, in **radians**.  The
control loop runs at :data:`CONTROL_HZ` = 25 Hz, so one step lasts
:data:`DT` = 0.04 s.  A goal trajectory is any callable ``f(t: int) -> float``
that maps the integer step index ``t >= 0`` to a goal angle in radians (see
:class:`GoalFunction`).

The classes here are plain, picklable objects (no lambdas or closures) derived
from :class:`GoalTrajectory`, which adds vectorised evaluation: ``f.values(n)``
returns the goals of steps ``0 .. n-1`` as a float64 array, ``f.at(steps)`` the
goals at arbitrary step indices.

* :class:`Sinusoid` -- ``offset + alpha * sin(omega * t + phase)`` (paper test goals).
* :class:`Step` -- ``initial`` before step ``t0``, ``amplitude`` from ``t0`` on.
* :class:`Constant` -- one fixed angle.
* :class:`SequentialGoals` -- piecewise-constant held goals (validation protocol,
  see :func:`validation_goals`).
* :class:`Recorded` -- a recorded array of goals; holds the last value past its end.
* :class:`GivenRate` -- another trajectory's goals with a measured rate (rad/s) that the env takes instead of its
  own estimate (a gyro's reading; a step measured at rest reads 0).

The seeded human-like generator is :class:`efold_lib.goal_humanlike.HumanLike`; goal
CSV files are :mod:`efold_lib.goal_csv`; :mod:`efold_lib.goals` re-exports all three.
"""

from __future__ import annotations

import math
import operator
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from efold_lib.common import CONTROL_HZ

__all__ = [
    "GoalFunction",
    "GoalTrajectory",
    "Sinusoid",
    "Step",
    "Constant",
    "SequentialGoals",
    "Recorded",
    "GivenRate",
    "sinusoid",
    "step",
    "constant",
    "piecewise",
    "validation_goals",
    "from_array",
    "evaluate",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]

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


class GivenRate(GoalTrajectory):
    """``inner``'s goals (rad), with the goal's rate a sensor measures, ``rate`` rad/s at every step.

    An env with ``goal_rate`` reads :meth:`rate_at` and puts it in ``desired_goal[7]`` in place of its causal
    estimate ``(g_{t+1} - g_t) / 0.04 s``. On a :class:`Step` that estimate reads ``amplitude / 0.04 s`` for the
    step of the jump (50 rad/s for 2 rad); a gyro on a block at rest before and after it reads 0, the default.
    """

    def __init__(self, inner: GoalTrajectory, rate: float = 0.0) -> None:
        if not isinstance(inner, GoalTrajectory):
            raise TypeError(f"inner must be a GoalTrajectory, got {type(inner).__name__}")
        self.inner: GoalTrajectory = inner
        self.rate: float = _finite(rate, "rate")

    def _eval(self, t: NDArray[np.int64]) -> FloatArray:
        return self.inner._eval(t)

    def rate_at(self, t: int) -> float:
        """The measured goal rate (rad/s) at step ``t``."""
        _as_step(t)
        return self.rate

    @property
    def natural_length(self) -> int | None:
        return self.inner.natural_length

    def __repr__(self) -> str:
        return f"GivenRate({self.inner!r}, rate={self.rate!r})"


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
