"""The policy's lag behind its goal, estimated online, for a command prediction that tunes itself.

The command prediction of :class:`efold_lib.teleop.safety.SafetyLayer` leads the operator's command by ``lead_s``
seconds along its velocity, to offset the lag of the hand (policy and physics) behind the goal it is sent. That
lag differs per policy (about 0.17 s for ``best``, 0.22 s for the authors' actor in Table IV), so a fixed
``lead_s`` has to be tuned by hand for each. :class:`LagEstimator` measures it while the session runs instead:

* it keeps the last ``window`` control steps of the goal sent and the block's angle (rad);
* every ``every`` steps, when the goal moved enough in the window (std at least ``min_motion`` rad), it finds the
  delay ``d`` (whole steps, 0 to ``max_lag_s``) that minimises the mean squared wrapped difference between the block
  at ``t`` and the goal at ``t - d``, refines it between steps with a parabola through the neighbouring errors, and
  moves its estimate a fraction ``gain`` of the way there.

The goal sent already holds the lead, so what is measured is the hand's lag behind its own input, which the lead
does not change: the estimate does not chase its own correction (a loop that measured the block against the
operator would see its lag fall to zero and drop the lead). The estimate starts at ``initial_s`` and stays there
until the first window with enough motion. Everything is causal: only past steps are used.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from efold_lib.common import finite_or_none
from efold_lib.goals import DT
from efold_lib.metrics import wrapped_mse

__all__ = ["LagEstimator"]


class LagEstimator:
    """Online estimate of the block's lag (s) behind the goal sent; see the module docstring."""

    def __init__(
        self,
        initial_s: float = 0.0,
        window: int = 100,
        every: int = 25,
        max_lag_s: float = 0.4,
        min_motion: float = 0.05,
        gain: float = 0.5,
        dt: float = DT,
    ) -> None:
        for name, v in (("initial_s", initial_s), ("max_lag_s", max_lag_s), ("min_motion", min_motion), ("dt", dt)):
            x = finite_or_none(v)
            if x is None or x < 0:
                raise ValueError(f"LagEstimator {name} must be a finite number >= 0, got {v!r}")
        if dt <= 0 or max_lag_s <= 0:
            raise ValueError("LagEstimator dt and max_lag_s must be > 0")
        if not (isinstance(gain, (int, float)) and 0.0 < gain <= 1.0):
            raise ValueError(f"LagEstimator gain must be in (0, 1], got {gain!r}")
        self.dt = float(dt)
        self.max_steps = max(1, int(round(max_lag_s / self.dt)))
        for name, v in (("window", window), ("every", every)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"LagEstimator {name} must be an integer >= 1, got {v!r}")
        if window < 2 * self.max_steps + 2:
            raise ValueError(f"LagEstimator window ({window} steps) must be at least twice the largest lag + 2")
        self.initial_s = float(initial_s)
        self.window, self.every = int(window), int(every)
        self.min_motion, self.gain = float(min_motion), float(gain)
        self._goal: deque[float] = deque(maxlen=self.window)
        self._block: deque[float] = deque(maxlen=self.window)
        self.reset()

    def reset(self) -> None:
        """Forget the history and go back to ``initial_s``."""
        self.lag_s = min(self.initial_s, self.max_steps * self.dt)
        """The current estimate (s)."""
        self.updates = 0
        """Windows that moved the estimate."""
        self.last_measured_s: float | None = None
        """The lag the last such window measured (before the smoothing)."""
        self._goal.clear()
        self._block.clear()
        self._since = 0

    def clear_history(self) -> None:
        """Drop the window (after a HOLD, a switch or a blend the goal did not follow the command); keep the
        estimate."""
        self._goal.clear()
        self._block.clear()
        self._since = 0

    def measure(self, goal: np.ndarray, block: np.ndarray) -> float | None:
        """The lag (s) of ``block`` behind ``goal`` (equal-length arrays of rad, oldest first), or ``None`` when the
        goal moves too little to tell."""
        g, b = np.asarray(goal, dtype=np.float64), np.asarray(block, dtype=np.float64)
        if g.shape != b.shape or g.ndim != 1 or g.size < 2 * self.max_steps + 2:
            raise ValueError("measure needs two 1-D arrays of the same length, at least twice the largest lag + 2")
        if not (np.isfinite(g).all() and np.isfinite(b).all()) or float(np.std(g)) < self.min_motion:
            return None
        n, m = g.size, self.max_steps
        # the same samples of the block (the last n - m steps) against the goal shifted by each delay 0..m
        shifted = np.stack([g[m - d : n - d] for d in range(m + 1)])
        errs = wrapped_mse(b[m:], shifted)
        d = int(np.argmin(errs))
        frac = 0.0
        if 0 < d < m:
            lo, mid, hi = errs[d - 1], errs[d], errs[d + 1]
            den = lo - 2.0 * mid + hi
            if den > 0:
                frac = float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))
        return (d + frac) * self.dt

    def update(self, goal: float, block: float) -> float:
        """Record one step (the goal sent and the block's angle, rad) and return the current estimate (s)."""
        if finite_or_none(goal) is None or finite_or_none(block) is None:
            self.clear_history()
            return self.lag_s
        self._goal.append(float(goal))
        self._block.append(float(block))
        self._since += 1
        if len(self._goal) == self.window and self._since >= self.every:
            self._since = 0
            lag = self.measure(np.fromiter(self._goal, float), np.fromiter(self._block, float))
            if lag is not None:
                self.last_measured_s = lag
                self.lag_s += self.gain * (lag - self.lag_s)
                self.updates += 1
        return self.lag_s
