"""The safety layer between an operator source and the policy's end-effect goal.

What trusted teleoperation stacks do (MoveIt Servo halts on stale commands, libfranka
refuses discontinuous or non-finite ones), for one z angle:

* **validation**: ``None``, strings, booleans, non-numeric objects, NaN/inf and absurd
  magnitudes (``|x| > max_abs``, default 1e3 rad) are rejected, counted and reported as
  an event; a rejected command is "no fresh data", never a goal;
* **HOLD**: when the source has not delivered fresh data for ``stale_after`` seconds
  (default 0.12 s, 3 control steps), or says its data is stale, the goal becomes the
  block's current angle and stays there; HOLD is left only on fresh data;
* **wrap-around**: commands are unwrapped (each one is put on the 2 pi branch nearest the
  previous one), so a reading that jumps from +pi to -pi moves the goal by a hair, not 2 pi;
* **goal-rate limit**: ``|goal_k - goal_{k-1}| <= max_rate * dt`` (default 3 rad/s);
* **bumpless transfer**: after a source switch and when HOLD ends, the goal starts where it
  was and blends into the new command over ``blend_s`` seconds (the command's branch is
  chosen nearest the goal, so the blend is never longer than pi);
* **command prediction** (opt-in, ``lead_s > 0``): the goal leads the command by ``lead_s`` seconds along its
  velocity, a least-squares line through the last ``lead_window`` fresh commands, the lead capped at ``max_lead``
  rad. It offsets the policy's own lag behind a moving goal (a lead compensator, as predictive displays and
  command predictors do for delayed teleoperation); it is off during HOLD, the bumpless blend and an e-stop, and
  the rate limit still bounds the goal sent;
* **self-tuning lead** (opt-in, ``auto_lead``): the prediction's ``lead_s`` is not fixed but the hand's lag behind
  the goal sent, estimated online from the last 4 s of goal and block (:class:`efold_lib.teleop.lag.LagEstimator`;
  ``lead_s`` is its starting value), so no lead is tuned by hand per policy;
* **goal leash** (opt-in, ``leash > 0``): the goal sent stays within ``leash`` rad of the block's angle, on the
  side the operator went (a reference governor: the policy chases a carrot that moves ahead of the block instead of
  a goal far away). A goal nearly pi away is ambiguous to a policy that sees it as a quaternion: it may turn the
  long way round or stall between the two ways. Applied before the rate limit, off in HOLD and after an e-stop;
* **stall release** (opt-in, ``stall_release > 0``): a leash that acts only after a stall. The layer watches its
  own goals sent and the block; when the last :data:`~efold_lib.metrics.STALL_MIN_STEPS` goals (1 s) were all more
  than :data:`~efold_lib.metrics.STALL_GAP` rad from the block while the block spanned less than
  :data:`~efold_lib.metrics.STALL_STILL` rad (:func:`efold_lib.metrics.stall_mask`'s stall, seen causally), the
  goal sent is held within ``stall_release`` rad of the block, on the operator's side, until the goal it would
  send is that close again. It acts after the lead and the leash and before the rate limit; off in HOLD and after
  an e-stop. ``stall_releases`` counts the stalls it acted on, ``released_steps`` the steps;
* **goal rate** (:attr:`SafetyOutput.rate`, the eighth goal entry of a policy trained with ``goal_rate``): the
  rotational speed (rad/s) of the goal sent. While the goal follows the command it is the sensor's own rate when
  the source measures one (an IMU's gyro, passed as ``rate``), else the least-squares slope of the last
  ``lead_window`` fresh commands: a causal filter whose estimate is ``(lead_window - 1) / 2`` command periods old
  (1.5 steps, 60 ms, for the default 4 commands at 25 Hz). While the rate limit, the bumpless blend or the leash
  shape the goal, it is the goal's own change over the step; 0 in HOLD and after an e-stop. Always within
  ``max_rate``;
* **emergency stop**: :meth:`SafetyLayer.estop` freezes the goal at the block's angle and
  latches; every later :meth:`SafetyLayer.update` reports ``estop`` until :meth:`SafetyLayer.reset`.

All angles are in rad, times in s. The layer holds no clock of its own: the caller passes
the control time ``t`` of every update.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from efold_lib.common import MAX_LEAD
from efold_lib.goals import DT
from efold_lib.metrics import STALL_GAP, STALL_MIN_STEPS, STALL_STILL
from efold_lib.teleop.lag import LagEstimator

__all__ = ["SafetyConfig", "SafetyLayer", "SafetyOutput", "validate_command"]

TWO_PI = 2.0 * math.pi


def validate_command(value: Any, max_abs: float = 1e3) -> tuple[float | None, str | None]:
    """``(angle, None)`` for an acceptable command (a finite real number, ``|x| <= max_abs`` rad),
    else ``(None, reason)``. Never raises."""
    if value is None:
        return None, "command is None"
    if isinstance(value, (str, bytes)):
        return None, f"command is text {value!r:.40}, not a number"
    if isinstance(value, (bool, np.bool_)):
        return None, f"command is a boolean ({value!r}), not an angle"
    if isinstance(value, np.ndarray):
        if value.size != 1 or value.dtype.kind not in "iuf":
            return None, f"command is an array of shape {value.shape} and dtype {value.dtype}, not one number"
        value = value.reshape(()).item()
    if not isinstance(value, numbers.Real):
        return None, f"command of type {type(value).__name__} is not a real number"
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        return None, f"command {value!r:.40} does not convert to a float"
    if not math.isfinite(x):
        return None, f"command {x!r} is not finite"
    if abs(x) > max_abs:
        return None, f"command {x:.3g} rad is absurd (|x| > {max_abs:g} rad)"
    return x, None


@dataclass
class SafetyConfig:
    """Parameters of :class:`SafetyLayer` (rad, s)."""

    max_abs: float = 1e3
    """Commands with ``|x|`` above this (rad) are absurd and rejected."""
    stale_after: float = 0.12
    """Seconds without fresh data after which the layer HOLDs (0.12 s = 3 control steps)."""
    max_rate: float | None = 3.0
    """Goal-rate limit (rad/s); ``None`` or ``inf`` disables it."""
    blend_s: float = 0.5
    """Duration (s) of the bumpless blend after a source switch or the end of a HOLD (0: none)."""
    dt: float = DT
    """Control period (s): one :meth:`SafetyLayer.update` per period."""
    lead_s: float = 0.0
    """Command prediction: the goal leads the command by this many seconds along its estimated velocity (0: off)."""
    lead_window: int = 4
    """Fresh commands in the least-squares line that estimates the command's velocity (>= 2)."""
    max_lead: float = MAX_LEAD
    """Cap of the prediction's offset from the command (rad)."""
    leash: float = 0.0
    """Goal leash: the goal sent is at most this far from the block's angle (rad; 0: off)."""
    stall_release: float = 0.0
    """Stall release: after a stall the goal sent is held this close to the block until the goal is that close
    again (rad; 0: off)."""
    auto_lead: bool = False
    """The command prediction tunes itself: its lead is the hand's lag behind the goal sent, estimated online
    (:class:`efold_lib.teleop.lag.LagEstimator`), starting from ``lead_s``."""

    def __post_init__(self) -> None:
        if not isinstance(self.auto_lead, (bool, np.bool_)):
            raise ValueError(f"SafetyConfig.auto_lead must be True or False, got {self.auto_lead!r}")
        if (
            isinstance(self.lead_window, bool)
            or not isinstance(self.lead_window, numbers.Integral)
            or self.lead_window < 2
        ):
            raise ValueError(f"SafetyConfig.lead_window must be an integer >= 2, got {self.lead_window!r}")
        for name in ("max_abs", "stale_after", "blend_s", "dt", "lead_s", "max_lead", "leash", "stall_release"):
            v = getattr(self, name)
            if not isinstance(v, numbers.Real) or not math.isfinite(float(v)) or float(v) < 0:
                raise ValueError(f"SafetyConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.dt <= 0:
            raise ValueError(f"SafetyConfig.dt must be > 0, got {self.dt!r}")
        if self.max_rate is not None:
            r = float(self.max_rate)
            if math.isnan(r) or r <= 0:
                raise ValueError(f"SafetyConfig.max_rate must be > 0 rad/s (or None), got {self.max_rate!r}")

    @property
    def max_step(self) -> float:
        """Largest goal change per update (rad), ``inf`` without a rate limit."""
        return math.inf if self.max_rate is None else float(self.max_rate) * self.dt


@dataclass
class SafetyOutput:
    """What one :meth:`SafetyLayer.update` decided."""

    goal: float
    """The goal to send (rad, continuous)."""
    raw: Any
    """The command as received (anything)."""
    value: float | None
    """The accepted command (rad, unwrapped), ``None`` when rejected or absent."""
    hold: bool
    """The layer is in HOLD (no fresh data) or e-stopped."""
    estop: bool
    """The emergency stop is latched: do not move."""
    rejected: bool
    """The command was rejected (``reason`` says why)."""
    reason: str | None = None
    limited: bool = False
    """The rate limit cut this step's goal change."""
    events: list[str] = field(default_factory=list)
    """Events of this update: ``reject: ...``, ``hold``, ``resume``, ``switch: a -> b``, ``estop``."""
    lead: float = 0.0
    """The command prediction's offset in this goal (rad; 0 when ``lead_s`` is 0 or the prediction is off)."""
    leashed: bool = False
    """The goal leash held this step's goal back toward the block."""
    rate: float = 0.0
    """The goal's rotational speed (rad/s; see the module docstring's *goal rate*)."""
    released: bool = False
    """The stall release held this step's goal back toward the block."""


class SafetyLayer:
    """Validates operator commands and turns them into a safe, continuous end-effect goal (see module doc).

    Typical use, once per control step::

        out = safety.update(raw, t, block_angle, fresh=True, stale=False, source="imu")
        if not out.estop:
            env.set_goal(out.goal)

    The layer starts in HOLD (no data yet): the goal is ``initial_goal``, then the block's angle of every
    update until the first fresh command; that first HOLD is not counted in :attr:`hold_events`.
    """

    def __init__(self, config: SafetyConfig | None = None, initial_goal: float = 0.0, **overrides: Any) -> None:
        if config is None:
            config = SafetyConfig(**overrides)
        elif overrides:
            config = SafetyConfig(**{**config.__dict__, **overrides})
        self.config = config
        self.reset(initial_goal)

    # ------------------------------------------------------------------ state
    def reset(self, block_angle: float = 0.0) -> None:
        """Clear everything, the e-stop latch included: HOLD at ``block_angle`` (rad) until fresh data."""
        a, _ = validate_command(block_angle, math.inf)
        self.goal: float = 0.0 if a is None else a
        self.hold: bool = True
        self.estopped: bool = False
        self.source: str | None = None
        self.last_fresh_t: float | None = None
        self.last_t: float | None = None
        self._cmd: float | None = None  # last accepted command, unwrapped (its own frame)
        self._shift = 0.0  # multiple of 2 pi added to the command's frame (branch nearest the goal)
        self._offset = 0.0  # bumpless-transfer offset: goal - command, decaying to 0
        self._offset_rate = 0.0  # rad per update of that decay
        self._transfer_pending = True  # next fresh command: choose its branch nearest the goal
        self._recent: deque[tuple[float, float]] = deque(maxlen=int(self.config.lead_window))  # (t, command)
        self.lag: LagEstimator | None = None
        """With ``auto_lead``: the online estimate of the hand's lag, the prediction's lead (``lag.lag_s``)."""
        self.set_auto_lead(self.config.auto_lead)
        self._started = False  # the first fresh data has arrived
        self.rejected = 0
        self.hold_events = 0
        self.switches = 0
        self.limited_steps = 0
        self.leashed_steps = 0
        self.stall_releases = 0
        self.released_steps = 0
        self._stall_watch: deque[tuple[float, float]] = deque(maxlen=STALL_MIN_STEPS)  # (goal sent, block) per step
        self._releasing = False
        self.estops = 0
        self.events: list[tuple[float | None, str]] = []
        """All events so far as ``(t, text)``."""

    @property
    def command(self) -> float | None:
        """The last accepted command in the goal's frame (rad), ``None`` before the first."""
        return None if self._cmd is None else self._cmd + self._shift

    def _event(self, out: list[str], t: float | None, text: str) -> None:
        out.append(text)
        self.events.append((t, text))

    def switch_source(self, name: str, t: float | None = None, force: bool = False) -> list[str]:
        """Declare that commands now come from source ``name``: bumpless transfer on the next fresh command.

        Nothing happens when ``name`` is the current source, unless ``force`` (a new source of the same name)."""
        ev: list[str] = []
        if name != self.source or force:
            if self.source is not None:
                self.switches += 1
                self._event(ev, t, f"switch: {self.source} -> {name}")
            self.source = name
            self._cmd = None  # a new source has its own frame
            self._recent.clear()
            self._end_release()
            self._transfer_pending = True
        return ev

    def estop(self, block_angle: float | None = None, t: float | None = None) -> list[str]:
        """Emergency stop: freeze the goal at ``block_angle`` (rad; default the current goal) and latch."""
        ev: list[str] = []
        a, _ = validate_command(block_angle, math.inf)
        if a is not None:
            self.goal = a
        if not self.estopped:
            self.estopped = True
            self.estops += 1
            self._event(ev, t, "estop")
        self._record_lag(None)  # a frozen goal says nothing about the hand's lag
        self._end_release()
        return ev

    # ------------------------------------------------------------------ update
    def update(
        self,
        raw: Any,
        t: float,
        block_angle: float,
        *,
        fresh: bool = True,
        stale: bool = False,
        source: str | None = None,
        rate: Any = None,
    ) -> SafetyOutput:
        """One control step: the command ``raw`` from ``source`` at time ``t`` (s), the block at ``block_angle`` (rad).

        ``fresh``: ``raw`` is a new measurement (not a held value); ``stale``: the source itself says its data is
        too old; ``rate``: the command's rotational speed (rad/s) when the sensor measures it (a gyro), else
        ``None`` (a non-finite one counts as ``None``). Returns the goal to send and what happened.
        """
        cfg = self.config
        ev: list[str] = []
        if source is not None:
            ev += self.switch_source(source, t)
        self.last_t = t
        value, reason = validate_command(raw, cfg.max_abs)
        rejected = reason is not None
        if self.estopped:
            return SafetyOutput(self.goal, raw, None, True, True, rejected, reason, False, ev)
        if rejected:
            self.rejected += 1
            self._event(ev, t, f"reject: {reason}")
        is_fresh = bool(fresh) and value is not None and not stale
        if is_fresh:
            assert value is not None
            self._cmd = value if self._cmd is None else self._cmd + _wrap(value - self._cmd)
            self.last_fresh_t = t
        age = math.inf if self.last_fresh_t is None else t - self.last_fresh_t
        if stale or age >= cfg.stale_after - 1e-9 or (self.hold and not is_fresh):
            if not self.hold:
                self.hold = True
                self.hold_events += 1
                why = "source says stale" if stale else f"no fresh data for {age:.3f} s"
                self._event(ev, t, f"hold: {why}")
                here, _ = validate_command(block_angle, math.inf)
                if here is not None:
                    self.goal = here
                self._transfer_pending = True
            self._recent.clear()
            self._record_lag(None)  # the goal does not follow a command in HOLD
            self._end_release()
            if not self._started:  # no data yet: the goal follows the block (HOLD = where the block is)
                here, _ = validate_command(block_angle, math.inf)
                if here is not None:
                    self.goal = here
            return SafetyOutput(self.goal, raw, None, True, False, rejected, reason, False, ev)
        if self._cmd is None:  # just switched, the new source has not delivered yet: keep the goal
            return SafetyOutput(self.goal, raw, None, False, False, rejected, reason, False, ev)
        if self.hold:  # fresh data: leave HOLD
            self.hold = False
            if not self._started:  # the very first data: start from where the block is
                here, _ = validate_command(block_angle, math.inf)
                if here is not None:
                    self.goal = here
            self._event(ev, t, "resume" if self._started else "start")
            self._started = True
        cmd = self._cmd + self._shift
        if self._transfer_pending:
            self._transfer_pending = False
            k = round((self.goal - cmd) / TWO_PI)
            self._shift += k * TWO_PI
            cmd += k * TWO_PI
            self._offset = self.goal - cmd
            n = cfg.blend_s / cfg.dt
            self._offset_rate = abs(self._offset) / n if n >= 1 else math.inf
            self._recent.clear()
        if self._offset:
            step = min(abs(self._offset), self._offset_rate)
            self._offset -= math.copysign(step, self._offset)
        lead = 0.0
        if is_fresh:
            self._recent.append((t, cmd))
        if self._offset:  # blending in: no prediction until the goal has joined the command
            self._recent.clear()
        velocity = self._velocity() if len(self._recent) >= 2 else 0.0
        measured, _ = validate_command(rate, math.inf)
        lead_s = cfg.lead_s if self.lag is None else self.lag.lag_s
        if lead_s > 0 and len(self._recent) >= 2:
            lead = max(-cfg.max_lead, min(cfg.max_lead, velocity * lead_s))
        target = cmd + self._offset + lead
        leashed = released = False
        here = validate_command(block_angle, math.inf)[0] if cfg.leash > 0 or cfg.stall_release > 0 else None
        if cfg.leash > 0 and here is not None:
            target, leashed = leash_target(target, here, cfg.leash)
            self.leashed_steps += leashed
        if cfg.stall_release > 0:
            target, released = self._release(target, here, t, ev)
        delta = target - self.goal
        limited = abs(delta) > cfg.max_step
        if limited:
            delta = math.copysign(cfg.max_step, delta)
            self.limited_steps += 1
        self.goal += delta
        if limited or leashed or released or self._offset:
            goal_rate = delta / cfg.dt  # the layer shapes the goal: its own motion
        else:
            goal_rate = measured if measured is not None and is_fresh else velocity
        if cfg.max_rate is not None:
            goal_rate = max(-float(cfg.max_rate), min(float(cfg.max_rate), goal_rate))
        self._record_lag(None if self._offset else block_angle)  # blending in: not the hand following its goal
        return SafetyOutput(
            self.goal,
            raw,
            cmd if is_fresh else None,
            False,
            False,
            rejected,
            reason,
            limited,
            ev,
            lead,
            leashed,
            goal_rate,
            released,
        )

    def _release(self, target: float, here: float | None, t: float, ev: list[str]) -> tuple[float, bool]:
        """The stall release for one step: watch the previous step's goal sent and the block ``here`` (rad) for a
        stall; while releasing, hold ``target`` within ``stall_release`` rad of the block. Returns the target and
        whether the release acted."""
        if here is None:  # no block reading: nothing to watch or to hold the goal to
            self._end_release()
            return target, False
        radius = float(self.config.stall_release)
        if not self._releasing:
            w = self._stall_watch
            w.append((self.goal, here))  # the goal sent last step, the block after that step
            if len(w) == w.maxlen:
                blocks = [b for _, b in w]
                far = all(abs(_wrap(g - b)) > STALL_GAP for g, b in w)
                if far and max(blocks) - min(blocks) < STALL_STILL:
                    self._releasing = True
                    self.stall_releases += 1
                    self._event(ev, t, f"stall release: goal held within {radius:g} rad of the block")
        if not self._releasing:
            return target, False
        held, acted = leash_target(target, here, radius)
        if not acted:  # the goal is close again: the release ends, the watch starts afresh
            self._end_release()
            return target, False
        self.released_steps += 1
        return held, True

    def _end_release(self) -> None:
        """Stop a stall release (if any) and forget the watched steps."""
        self._releasing = False
        self._stall_watch.clear()

    def set_auto_lead(self, on: bool) -> None:
        """Turn the self-tuning lead on (a fresh estimate, starting from ``lead_s``) or off (back to ``lead_s``)."""
        self.config.auto_lead = bool(on)
        if not on:
            self.lag = None
        elif getattr(self, "lag", None) is None:
            self.lag = LagEstimator(initial_s=self.config.lead_s, dt=self.config.dt)

    def _record_lag(self, block_angle: Any) -> None:
        """With ``auto_lead``: one step of the goal sent and the block for the lag estimate (``None`` or a bad
        reading: the window starts again)."""
        if self.lag is None:
            return
        here, _ = validate_command(block_angle, math.inf)
        if here is None:
            self.lag.clear_history()
        else:
            self.lag.update(self.goal, here)

    def _velocity(self) -> float:
        """Least-squares slope (rad/s) of the recent fresh commands (at least two)."""
        t = np.fromiter((p[0] for p in self._recent), dtype=np.float64)
        x = np.fromiter((p[1] for p in self._recent), dtype=np.float64)
        t -= t.mean()
        den = float(t @ t)
        return float(t @ (x - x.mean()) / den) if den > 0 else 0.0

    def summary(self) -> dict[str, Any]:
        """Counters as a dict: ``rejected``, ``hold_events``, ``switches``, ``limited_steps``, ``leashed_steps``,
        ``stall_releases``, ``released_steps``, ``estops``, ``hold``, ``estopped``."""
        return {
            "rejected": self.rejected,
            "hold_events": self.hold_events,
            "switches": self.switches,
            "limited_steps": self.limited_steps,
            "leashed_steps": self.leashed_steps,
            "stall_releases": self.stall_releases,
            "released_steps": self.released_steps,
            "estops": self.estops,
            "hold": self.hold,
            "estopped": self.estopped,
        }


def leash_target(target: float, here: float, leash: float) -> tuple[float, bool]:
    """The goal leash: ``target`` held to at most ``leash`` rad from the block's angle ``here`` (both unwrapped, rad),
    on the target's side of the block; and whether it acted. ``leash <= 0`` is off."""
    if leash > 0 and abs(target - here) > leash:
        return here + math.copysign(leash, target - here), True
    return target, False


def _wrap(x: float) -> float:
    return math.pi - (math.pi - x) % TWO_PI
