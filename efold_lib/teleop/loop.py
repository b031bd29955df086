"""The human-online control loop at 25 Hz: operator -> sensor -> goal -> safety -> policy -> env.step -> view.

:class:`TeleopLoop` runs one control step per :meth:`TeleopLoop.step` and, around it, either

* :meth:`TeleopLoop.run` -- headless, for a given number of seconds, paced in real time
  (``realtime=True``: it sleeps to the next 40 ms deadline) or as fast as possible
  (``realtime=False``: no sleep, for tests and measurements); or
* :meth:`TeleopLoop.run_async` -- the same, paced with ``await asyncio.sleep`` so that it can
  run as an asyncio task in Jupyter without blocking the widgets.

The control time of step ``k`` is ``k * DT`` (the simulated operator and sensors run on it);
the **clock** (injectable: :class:`MonotonicClock`, or :class:`FakeClock` in tests) measures
compute time and paces real time. Compute time of a step = source (sensor) + safety + policy
+ ``env.step`` (20 physics substeps), without rendering or the view; a step whose compute time
exceeds the 40 ms budget is an **overrun**; a real-time step that starts more than one period
late is **late** (the schedule then resyncs instead of bursting).

**Garbage-collector pauses.** CPython's full (generation 2) collection walks every tracked object; after
importing torch, MuJoCo and the sensors that is about 200,000 objects, and one such collection took 83 ms
on the 2-core test machine, once every 28,000 steps or so (about 19 minutes of teleoperation): the one
overrun of the first 30-minute soaks. With ``freeze_gc=True`` (default) :meth:`run` and :meth:`run_async`
call :func:`gc.collect` and then :func:`gc.freeze` when they start (before the first deadline), which moves every object
that exists then into a permanent
generation the collector no longer walks; a full collection then walks only what the session itself made
(its records). Objects are still freed by reference counting as usual; only reference cycles among the
frozen objects would wait for :func:`gc.unfreeze`.

A dropped block, a block that has turned over on the palm (tilted more than ``tip_tilt`` for ``tip_steps`` steps:
its z angle, the end effect, no longer means anything) or a MuJoCo divergence stops the loop:
``loop.stopped_reason`` says so and
:meth:`TeleopLoop.reset` starts over. :meth:`TeleopLoop.estop` latches the safety layer's
emergency stop: the simulation is frozen (no policy, no physics) until :meth:`TeleopLoop.reset`.
"""

from __future__ import annotations

import asyncio
import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from efold_lib.goals import DT
from efold_lib.teleop.safety import SafetyLayer
from efold_lib.teleop.sources import Command

__all__ = ["Clock", "FakeClock", "MonotonicClock", "StepRecord", "TeleopLoop", "session_metrics", "timing_verdict"]

SATURATION_LEVEL = 0.99


class Clock(Protocol):
    def now(self) -> float:  # pragma: no cover - protocol
        ...

    def sleep(self, seconds: float) -> None:  # pragma: no cover - protocol
        ...


class MonotonicClock:
    """The host's clock: ``time.perf_counter`` and ``time.sleep``."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class FakeClock:
    """A clock for tests: ``now()`` only moves by :meth:`advance` and :meth:`sleep` (no real waiting).

    ``tick``: seconds added on every ``now()`` call (a crude stand-in for compute time).
    """

    def __init__(self, start: float = 0.0, tick: float = 0.0) -> None:
        self.t = float(start)
        self.tick = float(tick)
        self.slept = 0.0

    def now(self) -> float:
        self.t += self.tick
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += float(seconds)

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.t += float(seconds)
            self.slept += float(seconds)


@dataclass(slots=True)
class StepRecord:
    """One control step (angles rad, times s, compute in ms)."""

    step: int
    t: float
    source: str
    raw: Any
    goal: float
    angle: float
    true_angle: float | None
    fresh: bool
    stale: bool
    hold: bool
    estop: bool
    rejected: bool
    saturation: float
    """Fraction of the 20 actuator commands with ``|a| >= 0.99`` (nan when no action ran)."""
    compute_ms: float
    dropped: bool = False
    diverged: bool = False
    events: list[str] = field(default_factory=list)
    action: np.ndarray | None = None
    sensor_ms: float = math.nan
    """The part of ``compute_ms`` spent reading the source (a simulated camera: frame synthesis + ArUco detection)."""
    tipped: bool = False
    """The block has turned over on the palm (this step ended the session)."""
    tilt: float = math.nan
    """The block's tilt after the step (rad, the env's ``info["tilt"]``: the angle between its z axis and the palm's
    normal; nan when no step ran)."""


def _percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


def session_metrics(
    goal: np.ndarray,
    angle: np.ndarray,
    actions: np.ndarray,
    true_angle: np.ndarray | None = None,
    dt: float = DT,
    tilt: np.ndarray | None = None,
) -> dict[str, float]:
    """Tracking numbers of a session: ``mse`` (rad^2, block vs goal sent), ``mse_operator`` (block vs the operator's
    true angle, when known), ``saturation_pct``, ``latency_steps``/``latency_s`` (phase lag of the block behind the
    goal at the goal's dominant frequency, positive = lag), ``latency_operator_*`` (behind the operator), and
    ``stalls`` / ``stall_s`` (spans where the block held still far from the goal sent, :func:`metrics.stall_mask`)
    and ``mse_operator_stalled`` (the part of ``mse_operator`` that those steps contribute). With the block's
    ``tilt`` per step (rad): ``tilt_max_deg`` over the session and ``tilt_stall_max_deg`` over its stalled steps
    (nan without a stall): whether the block was tipped up on the palm while it stalled; ``tipped_longest_s``, the
    longest spell with the block tilted over :data:`metrics.TIPPED_DEG`, and ``tipped_stall_longest_s``, the longest
    such spell that overlaps a stall (nan without a stall).

    Uses :mod:`efold_lib.metrics` (wrapped MSE, FFT phase latency, saturation).
    """
    from efold_lib import metrics as M

    out: dict[str, float] = {}
    goal = np.asarray(goal, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    n = goal.size
    out["mse"] = float(M.wrapped_mse(angle, goal)) if n else math.nan
    out["saturation_pct"] = float(M.saturation_pct(actions)) if len(actions) else math.nan
    lat = float(-M.latency_steps(angle, goal)) if n >= 8 else math.nan
    out["latency_steps"] = lat
    out["latency_s"] = lat * dt
    stalled = M.stall_mask(angle, goal) if n else np.zeros(0, dtype=bool)
    out["stalls"] = int(M.stall_count(stalled)) if n else 0
    out["stall_s"] = float(np.count_nonzero(stalled) * dt)
    if tilt is not None and np.asarray(tilt).size == n and n:
        deg = np.degrees(np.asarray(tilt, dtype=np.float64))
        out["tilt_max_deg"] = float(np.nanmax(deg)) if np.isfinite(deg).any() else math.nan
        in_stall = deg[stalled & np.isfinite(deg)]
        out["tilt_stall_max_deg"] = float(in_stall.max()) if in_stall.size else math.nan
        tipped = np.nan_to_num(deg, nan=0.0) > M.TIPPED_DEG
        out["tipped_longest_s"] = M.longest_run(tipped) * dt
        out["tipped_stall_longest_s"] = M.longest_run(tipped, stalled) * dt if stalled.any() else math.nan
    if true_angle is not None and np.asarray(true_angle).size == n and n and np.all(np.isfinite(true_angle)):
        tr = np.asarray(true_angle, dtype=np.float64)
        out["mse_operator"] = float(M.wrapped_mse(angle, tr))
        out["mse_operator_stalled"] = float(np.mean(np.where(stalled, M.wrapped_error(angle, tr) ** 2, 0.0)))
        lo = float(-M.latency_steps(angle, tr)) if n >= 8 else math.nan
        out["latency_operator_steps"] = lo
        out["latency_operator_s"] = lo * dt
    else:
        out["mse_operator"] = out["latency_operator_steps"] = out["latency_operator_s"] = math.nan
        out["mse_operator_stalled"] = math.nan
    return out


def timing_verdict(
    m: dict[str, Any], target_ms: float = 10.0, load: float | None = None, cores: int | None = None
) -> str:
    """A sentence on a session's compute-time p99 (``m["loop_ms_p99"]``, ``m["overruns"]``) against ``target_ms``.

    A miss names the machine's load (``load``: the 1-minute load average, default :func:`os.getloadavg`; ``cores``:
    default :func:`os.cpu_count`): with other processes on every core the p99 measures preemption, not the loop.
    """
    import os

    p99 = float(m["loop_ms_p99"])
    if not math.isfinite(p99):
        raise ValueError("the session has no timed steps")
    over = int(m.get("overruns", 0))
    if p99 <= target_ms:
        return f"p99 {p99:.1f} ms: within the {target_ms:g} ms target ({over} overruns of the 40 ms budget)"
    if load is None:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    cores = cores or os.cpu_count() or 1
    why = (
        f"the machine was busy (load average {load:.1f} on {cores} cores): other processes preempted the loop, so "
        "this p99 measures the machine, not the loop; rerun on an idle machine to check the target"
        if math.isfinite(load) and load >= 0.75 * cores
        else f"the machine was not busy (load average {load:.1f} on {cores} cores): the loop itself is too slow here"
    )
    return f"p99 {p99:.1f} ms misses the {target_ms:g} ms target ({over} overruns of the 40 ms budget); {why}"


class TeleopLoop:
    """Operator source -> safety layer -> policy -> environment, one step per 0.04 s (see the module doc).

    Args:
        policy: anything with ``act(obs) -> action`` (:func:`efold_lib.load_policy`).
        source: an operator source (:mod:`efold_lib.teleop.sources`).
        env: an :class:`~efold_lib.env.EfoldBlockEnv` (default: a new dense one without time limit).
        safety: a :class:`SafetyLayer` (default settings if ``None``).
        clock: measures compute time and paces real time (default :class:`MonotonicClock`).
        log: an optional :class:`~efold_lib.teleop.runlog.RunLog` to append every step to.
        view: optional callback ``view(record, loop)`` after every step (the live view; not timed as compute).
        seed: environment seed of :meth:`reset`.
        initial_angle: the robot block's angle (and first goal) at reset (rad); ``None``: 0.
        budget_s: the real-time budget per step (s), 0.04.
        keep_actions: keep every action (for saturation and plots).
        max_records: keep at most about this many step records (and actions), the newest (``None``: all). Long
            sessions (a 30-minute soak) set it so that memory stays bounded; the tracking metrics then cover the
            kept window, while step counts, overruns and safety counters cover the whole session.
        freeze_gc: call :func:`gc.freeze` when a run starts (see the module docstring: it keeps full garbage
            collections, which otherwise cost more than a 40 ms step here, out of the loop).
        tip_tilt: tilt (rad, the env's ``info["tilt"]``) above which the block counts as turning over; default 60
            degrees (in normal teleoperation the block tilts up to about 35 degrees).
        tip_steps: consecutive steps above ``tip_tilt`` that stop the session as *tipped* (default 5, 0.2 s).
    """

    def __init__(
        self,
        policy: Any,
        source: Any,
        env: Any = None,
        safety: SafetyLayer | None = None,
        clock: Clock | None = None,
        log: Any = None,
        view: Callable[[StepRecord, TeleopLoop], None] | None = None,
        seed: int = 0,
        initial_angle: float | None = 0.0,
        budget_s: float = DT,
        keep_actions: bool = True,
        max_records: int | None = None,
        freeze_gc: bool = True,
        tip_tilt: float = math.radians(60.0),
        tip_steps: int = 5,
    ) -> None:
        if not (isinstance(tip_tilt, (int, float)) and not isinstance(tip_tilt, bool) and 0.0 < tip_tilt <= math.pi):
            raise ValueError(f"tip_tilt must be an angle in (0, pi] rad, got {tip_tilt!r}")
        if isinstance(tip_steps, bool) or not isinstance(tip_steps, int) or tip_steps < 1:
            raise ValueError(f"tip_steps must be an integer >= 1, got {tip_steps!r}")
        self.tip_tilt = float(tip_tilt)
        self.tip_steps = int(tip_steps)
        if env is None:
            from efold_lib.env import make_env

            env = make_env(reward="dense", max_steps=None, goal_rate=True)
            self._own_env = True
        else:
            self._own_env = False
        if not callable(getattr(policy, "act", None)):
            raise TypeError(f"policy must have act(obs), got {type(policy).__name__}")
        self.env = env
        self.policy = policy
        self.source = source
        self.safety = safety or SafetyLayer()
        self.clock = clock or MonotonicClock()
        self.log = log
        self.view = view
        self.seed = seed
        self.initial_angle = initial_angle
        self.budget_s = float(budget_s)
        self.keep_actions = keep_actions
        if max_records is not None and (isinstance(max_records, bool) or int(max_records) < 1):
            raise ValueError(f"max_records must be >= 1 or None, got {max_records!r}")
        self.max_records = None if max_records is None else int(max_records)
        self.freeze_gc = bool(freeze_gc)
        self._pending_events: list[str] = []
        self.reset()

    # ------------------------------------------------------------------ control
    def reset(self, seed: int | None = None, initial_angle: float | None = None) -> dict[str, np.ndarray]:
        """Reset the environment, the safety layer (clears an e-stop), the source and the records."""
        if seed is not None:
            self.seed = seed
        if initial_angle is not None:
            self.initial_angle = initial_angle
        if hasattr(self.source, "reset"):
            self.source.reset()
        start = self.initial_angle
        obs, info = self.env.reset(
            seed=self.seed,
            options={"initial_angle": 0.0 if start is None else start, "goal_angle": 0.0 if start is None else start},
        )
        self.obs = obs
        self.block_angle = float(info["angle"])
        self.safety.reset(self.block_angle)
        self.safety.switch_source(getattr(self.source, "name", "source"))
        self.k = 0
        self.running = True
        self.stopped_reason: str | None = None
        self.records: list[StepRecord] = []
        self.actions: list[np.ndarray] = []
        self.trimmed = 0
        """Records dropped from the front of :attr:`records` (``max_records``)."""
        self.overrun_total = 0
        self.dropped_any = False
        self.diverged_any = False
        self.tipped_any = False
        self._tilted_steps = 0
        self.late_steps = 0
        self.next_deadline: float | None = None
        """Clock time by which the current step should end (real-time runs; ``None`` otherwise): a view may skip
        a frame that would not fit."""
        self.render_ms: list[float] = []
        if self.log is not None:
            self.log.write_event(0.0, ["reset"], getattr(self.source, "name", ""))
        return obs

    def switch_source(self, source: Any) -> None:
        """Take commands from ``source`` from the next step on (bumpless: the goal does not jump)."""
        self.source = source
        ev = self.safety.switch_source(getattr(source, "name", "source"), self.k * DT, force=True)
        if ev and self.log is not None:
            self.log.write_event(self.k * DT, ev, source.name)
        self._pending_events += ev

    def estop(self) -> None:
        """Emergency stop: freeze the goal at the block's angle and the simulation; latched until :meth:`reset`."""
        ev = self.safety.estop(self.block_angle, self.k * DT)
        if ev and self.log is not None:
            self.log.write_event(self.k * DT, ev, getattr(self.source, "name", ""))
        self._pending_events += ev

    def stop(self, reason: str = "stopped") -> None:
        """Stop :meth:`run` / :meth:`run_async` after the current step."""
        self.running = False
        self.stopped_reason = reason

    @property
    def estopped(self) -> bool:
        return self.safety.estopped

    @property
    def t(self) -> float:
        """Control time of the next step (s)."""
        return self.k * DT

    # ------------------------------------------------------------------ one step
    def step(self) -> StepRecord:
        """One control step (never sleeps). Returns its record; a drop stops the loop."""
        clock = self.clock
        t0 = clock.now()
        t = self.k * DT
        events = list(self._pending_events)  # switch / e-stop between steps: already in the log
        self._pending_events = []
        logged = len(events)
        cmd: Command = self.source.read(t)
        sensor_ms = 1000.0 * (clock.now() - t0)
        out = self.safety.update(
            cmd.value,
            t,
            self.block_angle,
            fresh=cmd.fresh,
            stale=cmd.stale,
            source=cmd.source if cmd.source else None,
            rate=cmd.extra.get("rate"),
        )
        events += out.events
        dropped = diverged = tipped = False
        action = None
        tilt = math.nan
        if out.estop:
            saturation = math.nan
        else:
            if getattr(self.env, "goal_rate", False):  # the goal's rate is a goal entry: the safety layer's estimate
                obs = self.env.set_goal(out.goal, rate=out.rate)
            else:
                obs = self.env.set_goal(out.goal)
            action = np.asarray(self.policy.act(obs), dtype=np.float64)
            obs, _, _terminated, _, info = self.env.step(action)
            self.obs = obs
            self.block_angle = float(info["angle"])
            dropped, diverged = bool(info["dropped"]), bool(info["diverged"])
            tilt = float(info.get("tilt", 0.0))
            self._tilted_steps = self._tilted_steps + 1 if tilt > self.tip_tilt else 0
            tipped = not (dropped or diverged) and self._tilted_steps >= self.tip_steps
            saturation = float(np.mean(np.abs(np.clip(action, -1, 1)) >= SATURATION_LEVEL))
        compute_ms = 1000.0 * (clock.now() - t0)
        if dropped or diverged or tipped:
            if dropped:
                why = "drop: the block left the palm"
            elif diverged:
                why = "diverged: MuJoCo state reset"
            else:
                why = (
                    f"tipped: the block turned over on the palm (tilted more than {math.degrees(self.tip_tilt):.0f}"
                    f" deg for {self.tip_steps} steps)"
                )
            events.append(why)
            self.safety.events.append((t, why))
            self.stop(why + "; press Reset")
        rec = StepRecord(
            self.k,
            t,
            cmd.source,
            cmd.value,
            out.goal,
            self.block_angle,
            cmd.true_angle,
            cmd.fresh,
            cmd.stale,
            out.hold,
            out.estop,
            out.rejected,
            saturation,
            compute_ms,
            dropped,
            diverged,
            events,
            action,
            sensor_ms,
            tipped,
            tilt,
        )
        if not out.estop:
            self.records.append(rec)
            if self.keep_actions and action is not None:
                self.actions.append(np.clip(action, -1, 1).astype(np.float32))
            self.k += 1
            self.overrun_total += compute_ms > 1000.0 * self.budget_s
            self.dropped_any |= dropped
            self.diverged_any |= diverged
            self.tipped_any |= tipped
            if self.max_records is not None and len(self.records) > self.max_records + 500:
                cut = len(self.records) - self.max_records  # trim in chunks: amortised O(1) per step
                del self.records[:cut]
                del self.actions[: max(0, len(self.actions) - self.max_records)]
                self.trimmed += cut
        if self.log is not None:
            self.log.write_step(
                rec.step,
                t,
                cmd.source,
                cmd.value,
                out.goal,
                self.block_angle,
                cmd.true_angle,
                saturation,
                out.hold,
                out.estop,
                compute_ms,
                events[logged:],
            )
        if self.view is not None:
            self.view(rec, self)
        return rec

    # ------------------------------------------------------------------ runs
    def _prepare_run(self) -> None:
        self.running = True
        if self.freeze_gc:  # collect once now, before the first deadline, then freeze what is left:
            gc.collect()  # no full-collection pause mid-session (see the module docstring)
            gc.freeze()

    def run(
        self, seconds: float, realtime: bool = False, should_stop: Callable[[], bool] | None = None
    ) -> dict[str, Any]:
        """Run ``seconds`` of control time (``round(seconds / DT)`` steps) or until stopped; returns :meth:`metrics`.

        ``realtime``: sleep on the clock to each 40 ms deadline; otherwise run as fast as possible. While
        e-stopped the loop keeps ticking (nothing moves) until the time is up.
        """
        n = int(round(float(seconds) / DT))
        self._prepare_run()
        clock = self.clock
        deadline = clock.now()
        for _ in range(n):
            if not self.running or (should_stop is not None and should_stop()):
                break
            deadline += DT
            self.next_deadline = deadline if realtime else None
            self.step()
            if realtime:
                wait = deadline - clock.now()
                if wait > 0:
                    clock.sleep(wait)
                elif wait < -DT:
                    self.late_steps += 1
                    deadline = clock.now()
        self.next_deadline = None
        return self.metrics()

    async def run_async(self, seconds: float | None = None, realtime: bool = True) -> dict[str, Any]:
        """:meth:`run` for an asyncio task: yields to the event loop (``await asyncio.sleep``) between steps.

        ``seconds=None`` runs until :meth:`stop`. With ``realtime=False`` it still yields (``sleep(0)``) every step.
        """
        n = math.inf if seconds is None else int(round(float(seconds) / DT))
        self._prepare_run()
        clock = self.clock
        deadline = clock.now()
        done = 0
        try:
            while self.running and done < n:
                deadline += DT
                self.next_deadline = deadline if realtime else None
                self.step()
                done += 1
                wait = 0.0
                if realtime:
                    wait = deadline - clock.now()
                    if wait < -DT:
                        self.late_steps += 1
                        deadline = clock.now()
                await asyncio.sleep(max(0.0, wait))
        finally:
            self.next_deadline = None
        return self.metrics()

    # ------------------------------------------------------------------ results
    def arrays(self) -> dict[str, np.ndarray]:
        """The session's records as arrays (``t``, ``goal``, ``angle``, ``true_angle``, ``raw`` (nan if not a number),
        ``hold``, ``fresh``, ``saturation``, ``compute_ms``, ``sensor_ms``, ``tilt`` (rad), ``actions`` (steps, 20))."""
        r = self.records

        def num(x: Any) -> float:
            try:
                v = float(x)
            except (TypeError, ValueError, OverflowError):
                return math.nan
            return v if not isinstance(x, (bool, str)) else math.nan

        return {
            "t": np.array([x.t for x in r]),
            "goal": np.array([x.goal for x in r]),
            "angle": np.array([x.angle for x in r]),
            "true_angle": np.array([math.nan if x.true_angle is None else x.true_angle for x in r]),
            "raw": np.array([num(x.raw) for x in r]),
            "hold": np.array([x.hold for x in r], dtype=bool),
            "fresh": np.array([x.fresh for x in r], dtype=bool),
            "saturation": np.array([x.saturation for x in r]),
            "compute_ms": np.array([x.compute_ms for x in r]),
            "sensor_ms": np.array([x.sensor_ms for x in r]),
            "tilt": np.array([x.tilt for x in r]),
            "actions": np.array(self.actions, dtype=np.float32).reshape(-1, 20),
        }

    def timing(self, last: int | None = 250) -> dict[str, float]:
        """Cheap live numbers over the ``last`` steps (all when ``None``): ``p50``, ``p99`` compute (ms), ``overruns``
        (all steps), ``seconds`` of control time. No FFT: fit for a status line refreshed several times a second."""
        recs = self.records if last is None else self.records[-int(last) :]
        c = np.fromiter((r.compute_ms for r in recs), dtype=np.float64, count=len(recs))
        return {
            "p50": _percentile(c, 50),
            "p99": _percentile(c, 99),
            "overruns": int(self.overrun_total),
            "seconds": self.k * DT,
        }

    def metrics(self) -> dict[str, Any]:
        """Loop timing, tracking and safety numbers of the session so far (JSON-able)."""
        a = self.arrays()
        c = a["compute_ms"]
        out: dict[str, Any] = {
            "source": getattr(self.source, "name", None),
            "steps": int(self.k),
            "seconds": float(self.k * DT),
            "window_steps": int(len(self.records)),
            "loop_ms_p50": _percentile(c, 50),
            "loop_ms_p99": _percentile(c, 99),
            "loop_ms_max": float(c.max()) if c.size else math.nan,
            "overruns": int(self.overrun_total),
            "late_steps": int(self.late_steps),
            "budget_ms": 1000.0 * self.budget_s,
            "sensor_ms_p50": _percentile(a["sensor_ms"], 50),
            "sensor_ms_p99": _percentile(a["sensor_ms"], 99),
        }
        out.update(session_metrics(a["goal"], a["angle"], a["actions"], a["true_angle"], tilt=a["tilt"]))
        s = self.safety
        out.update(
            {
                "dropped": bool(self.dropped_any),
                "diverged": bool(self.diverged_any),
                "tipped": bool(self.tipped_any),
                "hold_events": int(s.hold_events),
                "hold_steps": int(np.count_nonzero(a["hold"])),
                "fresh_pct": float(100.0 * np.mean(a["fresh"])) if a["fresh"].size else math.nan,
                "rejected": int(s.rejected),
                "switches": int(s.switches),
                "rate_limited_steps": int(s.limited_steps),
                "leashed_steps": int(s.leashed_steps),
                "stall_releases": int(s.stall_releases),
                "released_steps": int(s.released_steps),
                "estop": bool(s.estopped),
                "stopped_reason": self.stopped_reason,
            }
        )
        if self.render_ms:
            r = np.asarray(self.render_ms)
            out["render_ms_p50"] = _percentile(r, 50)
        return out

    def close(self) -> None:
        """Close the run log and, if this loop made it, the environment."""
        if self.log is not None:
            self.log.close()
        if self._own_env:
            self.env.close()
