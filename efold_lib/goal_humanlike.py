"""Human-like random goals: :class:`HumanLike`, seeded operator-like trajectories with bounded range and speed.

A :class:`HumanLike` strings together holds, minimum-jerk moves, ramps and
sinusoids (:data:`SEGMENT_KINDS`), each starting where the previous one ended;
:func:`random_human_like` draws one from a seed or a generator. Angles are in
radians, one step is :data:`~efold_lib.common.DT` = 0.04 s.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from efold_lib.common import DT
from efold_lib.goal_trajectories import (
    _TWO_PI,
    FloatArray,
    GoalTrajectory,
    _as_count,
    _finite,
    _int_range_pair,
    _make_rng,
    _range_pair,
)

__all__ = [
    "SEGMENT_KINDS",
    "HumanLike",
    "random_human_like",
]

#: Segment kinds that :class:`HumanLike` strings together.
SEGMENT_KINDS: tuple[str, ...] = ("hold", "min_jerk", "ramp", "sinusoid")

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
