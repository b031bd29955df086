"""The anticipation comparison: policies that trail the operator, lead them, or see where they are going.

One run (:func:`compare`) measures each policy on

* the paper's Table II (sinusoids) and Table III (1 rad steps), with :func:`~efold_lib.evaluation.protocols.
  sinusoid_protocol` and :func:`~efold_lib.evaluation.protocols.step_protocol`;
* large steps of 2 and 3 rad (:func:`~efold_lib.evaluation.speed.block_speed`: 5 % settling, turn speed);
* the motion suite of :mod:`efold_lib.goal_moves` (chirp, triangle, fast swings with holds, steps across the +-pi
  seam): wrapped MSE, the best-fit delay of the block behind the goal (:func:`delay_steps`), saturation, drops;

and checks the targets of an anticipating policy against the reference policies (:func:`targets`).

A policy is given by name or path, or as ``NAME+leadS``: policy ``NAME`` behind the lead predictor
(:class:`LeadPolicy`) with a lead of ``S`` seconds, the teleoperation safety layer's command prediction applied to
the goal the policy sees; or as ``NAME+autolead``: the same predictor with the lead the safety layer's
``auto_lead`` sets, the hand's lag behind the goal shown, estimated online in each trial (:class:`AutoLeadPolicy`).
Any of them may go on with ``+errK``: an error gain, the goal shown turned further by ``K`` times the block's wrapped
error to the real goal, a proportional outer loop around the policy (:class:`LeadPolicy`); ``+errKmovingR`` scales
that gain by ``min(1, |goal rate| / R)`` (R in rad/s), so it acts only while the goal moves, and ``+errKmovingRtoM``
gives no gain above ``M`` rad/s either (a jump's rate spike, faster than any goal the teleoperation layer lets
through). Any of them may end in ``+leashR``: the safety layer's goal leash of ``R`` rad applied after the lead and
the gain, so the goal shown stays within ``R`` rad of the block on the side the goal went (``best+leash1.5``,
``best+autolead+leash1.5``, ``best+autolead+err0.5moving0.5to3``).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import DT, MAX_LEAD, TEST_SEED, finite_or_none, machine_label
from efold_lib.env import quat_yaw
from efold_lib.evaluation.parallel import check_positive_int
from efold_lib.evaluation.protocols import sinusoid_protocol, step_protocol
from efold_lib.evaluation.rollouts import rollout
from efold_lib.evaluation.speed import block_speed
from efold_lib.evaluation.trials import SINUSOID_CONDITIONS, SINUSOID_STEPS, resolve_policy
from efold_lib.goal_moves import MOTIONS, motion
from efold_lib.goals import Sinusoid
from efold_lib.metrics import saturation_pct, wrap_angle, wrapped_mse
from efold_lib.paths import RESULTS_DIR
from efold_lib.rotations import turn_about_z
from efold_lib.sensors.base import Unwrapper
from efold_lib.teleop.lag import LagEstimator
from efold_lib.teleop.safety import leash_target

ANTICIPATE_SEED: int = 70_000
"""First seed of the motion suite's trials (apart from the tables' and the speed test's)."""

ERR_GAIN_REACH: float = 2.0
"""Farthest (rad) the error gain puts the goal shown from the block: past it the gain adds nothing, so a goal that
is already this far (a large step) is shown as it is, and the shown goal never nears the +-pi offset whose
direction a policy cannot tell."""


class LeadPolicy:
    """``policy`` shown a goal that leads the real one by ``lead_s`` seconds along the goal's rate.

    It reads the goal's rate from the eighth goal entry (an env made with ``goal_rate=True``: the causal backward
    difference of the goal, or a gyro's rate), turns the goal quaternion by ``clip(lead_s * rate, +-max_lead)`` and
    passes the goal on with its rate (a policy without the rate input reads the first 7 entries), the quaternion in
    the goal's own hemisphere. This is the teleoperation layer's command prediction (``SafetyConfig.lead_s``) with a
    one-step slope, a hand-tuned lead per policy; stateless without a leash, so trials cannot leak into each other.

    ``err_gain > 0`` then turns the led goal further by ``err_gain`` times the block's wrapped error to the real goal
    (``achieved_goal`` against ``desired_goal``): near the goal the policy is shown ``1 + err_gain`` times the real
    error, so a policy that stops correcting inside its reward threshold stops ``1 + err_gain`` times closer. The
    gain adds nothing past :data:`ERR_GAIN_REACH` rad between block and shown goal (and never pulls a led goal that
    is farther back). Stateless: a proportional outer loop with no memory. ``err_moving > 0`` scales the gain by
    ``min(1, |rate| / err_moving)`` with the goal's rate entry (rad/s): a held goal is shown as it is (no gain), a goal
    moving at ``err_moving`` rad/s or faster gets all of it; ``err_moving_max > 0`` gives no gain above that rate
    (rad/s), so a jump (a step's one-step rate spike) is shown as it is too.

    ``leash > 0`` adds the safety layer's goal leash (``SafetyConfig.leash``) after the lead: the led goal is held to
    at most ``leash`` rad from the block's angle (``achieved_goal``), on the side the goal went. Both angles are
    unwrapped over the episode (:meth:`start_episode`, which the rollouts call after each reset), and while it acts
    the rate passed on is the shown goal's own motion, as the safety layer sends. One observation at a time then.
    """

    def __init__(
        self,
        policy: Any,
        lead_s: float,
        max_lead: float = MAX_LEAD,
        name: str | None = None,
        leash: float = 0.0,
        err_gain: float = 0.0,
        err_moving: float = 0.0,
        err_moving_max: float = 0.0,
    ) -> None:
        values = (lead_s, max_lead, leash, err_gain, err_moving, err_moving_max)
        if not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError(
                "lead_s, max_lead, leash, err_gain, err_moving and err_moving_max must be finite and >= 0, "
                f"got {values!r}"
            )
        self.policy = resolve_policy(policy)
        self._lead_s, self.max_lead, self.leash = float(lead_s), float(max_lead), float(leash)
        self.err_gain, self.err_moving, self.err_moving_max = float(err_gain), float(err_moving), float(err_moving_max)
        self.name = name or f"{getattr(self.policy, 'name', 'policy')}+lead{lead_s:g}{self._spec_tail()}"
        self._goal_u, self._block_u = Unwrapper(), Unwrapper()  # the leash's goal and block angles, unwrapped
        self._sent_u: float | None = None  # the last goal shown (unwrapped rad), for its rate while leashed
        self.leashed_steps = 0  # steps of this episode in which the leash held the goal back

    def _spec_tail(self) -> str:
        """The spec's part after the lead: ``+errK[movingR[toM]]`` and ``+leashR``, each where it is on."""
        tail = ""
        if self.err_gain > 0:
            tail = f"+err{self.err_gain:g}"
            if self.err_moving > 0:
                tail += f"moving{self.err_moving:g}" + (f"to{self.err_moving_max:g}" if self.err_moving_max > 0 else "")
        return tail + (f"+leash{self.leash:g}" if self.leash > 0 else "")

    def start_episode(self) -> None:
        """A new episode: the leash's unwrapped angles start again."""
        self._goal_u.reset()
        self._block_u.reset()
        self._sent_u = None
        self.leashed_steps = 0

    @property
    def lead_s(self) -> float:
        """The lead (s) along the goal's rate."""
        return self._lead_s

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.policy.act({**obs, "desired_goal": self._shown(obs)[1]})

    def _shown(self, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The led goal (the real one turned by the lead along its rate) and the goal the policy is shown (the led one
        after the error gain and the leash), both with the real goal's rate kept."""
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        if goal.shape[-1] != 8:
            raise ValueError(f"{type(self).__name__} reads the goal's rate: make the env with goal_rate=True")
        lead = np.clip(self.lead_s * goal[..., 7], -self.max_lead, self.max_lead)
        led = goal.copy()  # the rate entry stays: a policy with the rate input reads it, one without reads 7 entries
        # turned, not rebuilt from its yaw: the env writes a goal past +-pi with w < 0, a network reads q and -q as
        # different inputs, and turning the quaternion itself keeps its hemisphere
        led[..., 3:7] = turn_about_z(goal[..., 3:7], lead)
        shown, turn = led.copy(), 0.0
        if self.err_gain > 0:
            block = quat_yaw(np.asarray(obs["achieved_goal"], dtype=np.float64)[..., 3:7])
            turn = self.gain_turn(quat_yaw(goal[..., 3:7]), lead, block, goal[..., 7])
            shown[..., 3:7] = turn_about_z(led[..., 3:7], turn)
        if self.leash > 0:
            self._leash(obs, goal, shown, lead + turn)
        return led, shown

    def gain_turn(self, goal_yaw: Any, lead: Any, block_yaw: Any, rate: Any = 0.0) -> Any:
        """How far (rad) the error gain turns the led goal: ``err_gain`` times the block's wrapped error to the real
        goal (with ``err_moving``, times ``min(1, |rate| / err_moving)``, the goal's rate in rad/s), held so the shown
        goal stays within :data:`ERR_GAIN_REACH` of the block (a led goal already farther is left where it is).
        Vectorised over the angles (rad)."""
        err = wrap_angle(np.asarray(goal_yaw, dtype=np.float64) - block_yaw)
        led = err + lead  # the led goal's offset from the block (the lead is at most MAX_LEAD, so no second wrap)
        gain, speed = self.err_gain, np.abs(np.asarray(rate, dtype=np.float64))
        if self.err_moving > 0:
            gain = gain * np.minimum(1.0, speed / self.err_moving)
        if self.err_moving_max > 0:
            gain = np.where(speed > self.err_moving_max, 0.0, gain)
        want = led + gain * err
        held = np.clip(want, -ERR_GAIN_REACH, ERR_GAIN_REACH)
        return np.where(np.abs(led) >= ERR_GAIN_REACH, 0.0, held - led)

    def _leash(self, obs: dict[str, Any], goal: np.ndarray, shown: np.ndarray, lead: Any) -> None:
        """Hold the led goal ``shown`` (in place) within the leash of the block, both unwrapped over the episode."""
        achieved = np.asarray(obs["achieved_goal"], dtype=np.float64)
        if goal.ndim != 1 or achieved.ndim != 1:
            raise ValueError(f"{type(self).__name__} with a leash acts on one observation at a time")
        target = self._goal_u(float(quat_yaw(goal[3:7]))) + float(lead)
        sent, leashed = leash_target(target, self._block_u(float(quat_yaw(achieved[3:7]))), self.leash)
        if leashed:
            shown[3:7] = turn_about_z(shown[3:7], sent - target)
            shown[7] = 0.0 if self._sent_u is None else (sent - self._sent_u) / DT
            self.leashed_steps += 1
        self._sent_u = sent


class AutoLeadPolicy(LeadPolicy):
    """:class:`LeadPolicy` whose lead tunes itself, as the teleoperation layer's ``SafetyConfig.auto_lead`` does.

    Every step it records the goal it shows and the block's angle (``achieved_goal``) in a
    :class:`~efold_lib.teleop.lag.LagEstimator` with the safety layer's settings (4 s window, an update every second,
    half way to each measurement, 0 to 0.4 s), and leads the goal by the current estimate: the hand's lag behind its
    own input. The estimate starts at ``initial_s`` in every episode (:meth:`start_episode`, which the rollouts call
    after each ``env.reset``), so trials stay independent. One observation at a time (the estimate is per episode).
    """

    def __init__(
        self,
        policy: Any,
        initial_s: float = 0.0,
        max_lead: float = MAX_LEAD,
        name: str | None = None,
        leash: float = 0.0,
        **err: float,
    ) -> None:
        self.lag = LagEstimator(initial_s=initial_s)
        super().__init__(policy, initial_s, max_lead, name=name, leash=leash, **err)  # err: the error gain's settings
        self.name = name or f"{getattr(self.policy, 'name', 'policy')}+autolead{self._spec_tail()}"

    @property
    def lead_s(self) -> float:
        """The lead (s): the estimator's current lag."""
        return self.lag.lag_s

    def start_episode(self) -> None:
        """A new episode: forget the history and start again from ``initial_s``."""
        super().start_episode()
        self.lag.reset()

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        achieved = np.asarray(obs["achieved_goal"], dtype=np.float64)
        if achieved.ndim != 1:
            raise ValueError("AutoLeadPolicy acts on one observation at a time (its lag estimate is per episode)")
        led, shown = self._shown(obs)
        # the lag behind the led goal, before the error gain: the gain's own offset is not the hand's lag
        self.lag.update(float(quat_yaw(led[3:7])), float(quat_yaw(achieved[3:7])))
        return self.policy.act({**obs, "desired_goal": shown})


def policy_from_spec(spec: Any) -> Any:
    """A policy object from a name, a path, an object, or a spec
    ``NAME[+leadS|+autolead][+errK[movingR[toM]]][+leashR]``: ``+leadS`` and ``+autolead`` the lead predictor
    (:class:`LeadPolicy`, :class:`AutoLeadPolicy`), ``+errK`` the error gain after the lead (``movingR``: only while
    the goal moves, full from ``R`` rad/s; ``toM``: none above ``M`` rad/s), ``+leashR`` the goal leash after both."""
    if not isinstance(spec, str):
        return resolve_policy(spec)
    base, shown = spec, {"leash": 0.0, "err_gain": 0.0, "err_moving": 0.0, "err_moving_max": 0.0}
    num = r"([0-9]+(?:\.[0-9]*)?)"
    m = re.fullmatch(rf"(.+)\+leash{num}", base)
    if m:
        base, shown["leash"] = m.group(1), float(m.group(2))
        if shown["leash"] <= 0:
            raise ValueError(f"a leash must be > 0 rad, got {spec!r}")
    m = re.fullmatch(rf"(.+)\+err{num}(?:moving{num}(?:to{num})?)?", base)
    if m:
        base = m.group(1)
        gain, moving, top = (float(g or 0.0) for g in m.group(2, 3, 4))
        if gain <= 0 or (m.group(3) is not None and moving <= 0) or (m.group(4) is not None and top <= moving):
            raise ValueError(f"an error gain and its moving rate must be > 0 (and its top above it), got {spec!r}")
        shown.update(err_gain=gain, err_moving=moving, err_moving_max=top)
    m = re.fullmatch(r"(.+)\+lead([0-9.]+)", base)
    if m:
        return LeadPolicy(m.group(1), float(m.group(2)), name=spec, **shown)
    m = re.fullmatch(r"(.+)\+autolead", base)
    if m:
        return AutoLeadPolicy(m.group(1), name=spec, **shown)
    if shown["leash"] > 0 or shown["err_gain"] > 0:
        return LeadPolicy(base, 0.0, name=spec, **shown)
    return resolve_policy(spec)


def delay_steps(angle: Any, goal: Any, max_lag: int = 25) -> float:
    """The delay (steps, positive = the block behind the goal) that best aligns the block's angle with the goal:
    ``argmin_k mean(wrap(angle[t] - goal[t - k])^2)`` over ``k`` in ``[-max_lag, max_lag]``, refined to a fraction
    of a step by a parabola through the minimum and its neighbours. Both records are rad, one value per step."""
    a, g = np.asarray(angle, dtype=float), np.asarray(goal, dtype=float)
    if a.shape != g.shape or a.ndim != 1 or a.size < 4 * max_lag:
        raise ValueError(f"angle and goal must be 1-d records of one length >= {4 * max_lag}")
    lags = np.arange(-max_lag, max_lag + 1)
    n = a.size
    cost = np.array(
        [np.mean(wrap_angle(a[max(0, k) : n + min(0, k)] - g[max(0, -k) : n - max(0, k)]) ** 2) for k in lags]
    )
    i = int(np.argmin(cost))
    if 0 < i < lags.size - 1:
        c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
        den = c0 - 2 * c1 + c2
        return float(lags[i] + (0.5 * (c0 - c2) / den if den > 0 else 0.0))
    return float(lags[i])


def delay_aligned_mse(angle: Any, goal: Any, max_lag: int = 25) -> tuple[float, float]:
    """What a perfect compensation of the block's delay would leave: the wrapped MSE (rad^2) of ``angle`` against
    ``goal`` shifted by their best-fit delay (:func:`delay_steps`, interpolated between steps over the unwrapped
    goal, on the steps the shift covers), and that delay (steps). Both records are rad, one value per step."""
    d = delay_steps(angle, goal, max_lag)
    a, g = np.asarray(angle, dtype=float), np.unwrap(np.asarray(goal, dtype=float))
    t = np.arange(a.size, dtype=float)
    src = t - d
    ok = (src >= 0) & (src <= a.size - 1)
    return float(np.mean(wrap_angle(a[ok] - np.interp(src[ok], t, g)) ** 2)), d


def lag_shape(policy: Any, trials: int = 20, seed: int = TEST_SEED) -> list[dict[str, Any]]:
    """Table II's MSE split into lag and shape: per cell of :data:`SINUSOID_CONDITIONS`, over the completed trials
    (the sinusoid protocol's trials, seeds ``seed + i``, so ``mse`` repeats its cells), the mean wrapped MSE, the
    mean :func:`delay_aligned_mse` and the mean best-fit delay (steps, positive = the block behind)."""
    check_positive_int(trials, "trials")
    pol = policy_from_spec(policy)
    out = []
    for alpha, omega in SINUSOID_CONDITIONS:
        done = []
        for i in range(trials):
            r = rollout(pol, Sinusoid(alpha, omega), SINUSOID_STEPS, seed=seed + i, initial_angle=0.0)
            if r.dropped or r.diverged or r.steps != SINUSOID_STEPS:
                continue
            aligned, d = delay_aligned_mse(r.angle, r.goal)
            done.append((float(wrapped_mse(r.angle, r.goal)), aligned, d))
        m = np.asarray(done, dtype=float).reshape(-1, 3)
        out.append(
            {
                "alpha": float(alpha),
                "omega": float(omega),
                "trials": int(trials),
                "completed": len(done),
                "mse": finite_or_none(float(m[:, 0].mean())) if done else None,
                "aligned_mse": finite_or_none(float(m[:, 1].mean())) if done else None,
                "delay_steps": finite_or_none(float(m[:, 2].mean())) if done else None,
            }
        )
    return out


def lag_shape_markdown(result: dict[str, Any], reference: str = "efold-authors") -> str:
    """:func:`lag_shape` rows of several policies (``{"policies": {spec: rows}}``) as one Markdown table: per cell the
    MSE, the delay-aligned MSE and the delay; with ``reference`` among them, the aligned MSE over its MSE too."""
    pols = result["policies"]
    ref = pols.get(reference)
    first = next(iter(pols.values()))
    head = " | ".join(f"({c['alpha']:g}, {c['omega']:g}): MSE / aligned / delay" for c in first)
    lines = [f"| policy | {head} | aligned / {reference}'s MSE per cell |", "|---|" + "---|" * (len(first) + 1)]
    for spec, rows in pols.items():
        cells = [
            "-" if c["mse"] is None else f"{c['mse']:.4f} / {c['aligned_mse']:.4f} / {c['delay_steps']:+.1f}"
            for c in rows
        ]
        ratio = "-"
        if ref is not None:
            ratio = " / ".join(
                "-" if c["aligned_mse"] is None or r["mse"] is None else f"{c['aligned_mse'] / r['mse']:.2f}"
                for c, r in zip(rows, ref)
            )
        lines.append(f"| {spec} | " + " | ".join(cells) + f" | {ratio} |")
    return "\n".join(lines) + "\n"


def motion_trial(policy: Any, name: str, seed: int, steps: int = 300) -> dict[str, Any]:
    """One trial of motion ``name``: the block starts at the goal's first angle; wrapped MSE (rad^2), delay
    (steps), saturation (%) and whether the block dropped."""
    goal = motion(name, seed)
    r = rollout(policy, goal, steps, reward="sparse", seed=seed, initial_angle=float(goal(0)))
    row: dict[str, Any] = {"seed": int(seed), "steps": r.steps, "dropped": bool(r.dropped or r.diverged)}
    if r.steps == steps and not row["dropped"]:
        row["mse"] = float(np.mean(wrap_angle(r.angle - r.goal) ** 2))
        row["delay_steps"] = delay_steps(r.angle, r.goal) if name != "seam" else None
        row["saturation_pct"] = float(saturation_pct(r.actions))
    return row


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return finite_or_none(float(np.mean(vals))) if vals else None


def motion_suite(policy: Any, trials: int = 5, seed: int = ANTICIPATE_SEED, steps: int = 300) -> dict[str, Any]:
    """:func:`motion_trial` for every motion of :data:`MOTIONS`, ``trials`` seeds each; means over the trials."""
    pol = policy_from_spec(policy)
    out: dict[str, Any] = {}
    for name in MOTIONS:
        rows = [motion_trial(pol, name, seed + i, steps) for i in range(trials)]
        ok = [r for r in rows if not r["dropped"]]
        out[name] = {
            "mse": _mean(ok, "mse"),
            "delay_steps": _mean(ok, "delay_steps"),
            "saturation_pct": _mean(ok, "saturation_pct"),
            "drops": len(rows) - len(ok),
            "rows": rows,
        }
    return out


def compare(
    policies: list[str],
    table_trials: int = 20,
    step_trials: int = 50,
    speed_trials: int = 10,
    motion_trials: int = 5,
    progress: bool = False,
) -> dict[str, Any]:
    """Every measurement of the module docstring for each policy spec; a JSON-ready dict (units in the keys)."""
    out: dict[str, Any] = {
        "policies": list(policies),
        "table_trials": table_trials,
        "step_trials": step_trials,
        "speed_trials": speed_trials,
        "motion_trials": motion_trials,
        "motions": dict(MOTIONS),
        "dt_s": DT,
        "results": {},
    }
    for spec in policies:
        t0 = time.perf_counter()
        pol = policy_from_spec(spec)
        sin = sinusoid_protocol(pol, trials=table_trials, progress=progress).to_json()
        stp = step_protocol(pol, trials=step_trials, progress=progress).to_json()
        stp.pop("per_trial", None)
        for c in sin["conditions"]:
            c.pop("per_trial", None)
        speed = block_speed(pol, trials=speed_trials)
        out["results"][spec] = {
            "table2": sin["conditions"],
            "table3": stp,
            "large_steps": speed["amplitudes"],
            "motions": motion_suite(pol, motion_trials),
            "wall_s": round(time.perf_counter() - t0, 1),
        }
    return out


def targets(result: dict[str, Any], candidate: str, authors: str, best: str) -> dict[str, Any]:
    """The anticipation targets for ``candidate``, each ``{"value", "target", "met"}``: Table II latency within one
    step, MSE at most half of ``authors``' and saturation at most 5 % in every cell; Table III settling and
    overshoot no worse than ``best``'s; every large step settled, 2 rad within 18 steps and 3 rad within 25."""
    res = result["results"]
    c, a, b = res[candidate], res[authors], res[best]
    cells = list(zip(c["table2"], a["table2"]))
    lat = [abs(x["latency_steps"]["mean"]) for x, _ in cells]
    ratio = [x["mse"]["mean"] / y["mse"]["mean"] for x, y in cells]
    sat = [x["saturation_pct"]["mean"] for x, _ in cells]
    out = {
        "table2_abs_latency_steps_max": {"value": max(lat), "target": "<= 1", "met": max(lat) <= 1.0},
        "table2_mse_over_authors_max": {"value": max(ratio), "target": "<= 0.5", "met": max(ratio) <= 0.5},
        "table2_saturation_pct_max": {"value": max(sat), "target": "<= 5", "met": max(sat) <= 5.0},
    }
    for key in ("tst_steps", "overshoot_pct"):
        v, ref = c["table3"][key]["mean"], b["table3"][key]["mean"]
        out[f"table3_{key}"] = {"value": v, "target": f"<= best's {ref:.3g}", "met": abs(v) <= abs(ref)}
    for amp, limit in (("2", 18), ("3", 25)):
        s = c["large_steps"][amp]
        worst = s["settling_steps_max"]
        out[f"step_{amp}rad_settling_max_steps"] = {
            "value": worst,
            "target": f"all settle, <= {limit}",
            "met": bool(s["all_settled"] and worst is not None and worst <= limit),
        }
    return out


def targets_met(checked: dict[str, Any]) -> int:
    """How many of :func:`targets`' targets are met."""
    return sum(bool(t["met"]) for t in checked.values())


SPREAD_KEYS = (
    "table2_abs_latency_steps_max",
    "table2_mse_over_authors_max",
    "step_2rad_settling_max_steps",
    "step_3rad_settling_max_steps",
)


def targets_spread(
    entries: Sequence[tuple[dict[str, Any], str]], authors: str = "efold-authors", best: str = "best"
) -> dict[str, Any]:
    """One recipe over its seeds: for each ``(comparison result, policy)`` pair (one per seed, each from its own
    ``anticipation`` run), the targets met and the values behind four of them; then the mean, min and max of each
    over the seeds. A large step that left a trial unsettled has no worst settling: it is counted in ``unsettled``
    and left out of that column's mean, min and max."""
    if not entries:
        raise ValueError("targets_spread needs at least one (result, policy) pair")
    rows = []
    for result, policy in entries:
        missing = [p for p in (policy, authors, best) if p not in result.get("results", {})]
        if missing:
            raise ValueError(
                f"{', '.join(missing)} not in that comparison (it has {', '.join(result.get('results', {}))})"
            )
        t = targets(result, policy, authors, best)
        rows.append({"policy": policy, "met": targets_met(t)} | {k: t[k]["value"] for k in SPREAD_KEYS})
    summary: dict[str, Any] = {}
    for key in ("met", *SPREAD_KEYS):
        values = [r[key] for r in rows if r[key] is not None]
        summary[key] = {
            "mean": float(np.mean(values)) if values else None,
            "min": min(values, default=None),
            "max": max(values, default=None),
            "unsettled": len(rows) - len(values),
        }
    return {"rows": rows, "summary": summary, "seeds": len(rows)}


SEED_ARMS: dict[str, list[tuple[str, str]]] = {
    "efold-best, +autolead": [("anticipation-seeds", "best+autolead")]
    + [("anticipation-seeds", f"best-seed{s}+autolead") for s in (2, 3, 4, 5)],
    "anticipate's recipe, +autolead": [("anticipation-seeds", "anticipate+autolead")]
    + [("anticipation-anticipate-seeds23", f"anticipate-seed{s}+autolead") for s in (2, 3)]
    + [("anticipation-anticipate-seeds", f"anticipate-seed{s}+autolead") for s in (4, 5)],
}
"""The committed five-seed arms: for each seed (1-5), the comparison folder in ``data/results/`` that measured it and
the policy spec there. Seed 1 is ``best`` and ``anticipate``; seeds 2-5 are their ``-seedS`` policies."""


def committed_targets_spreads(
    arms: dict[str, list[tuple[str, str]]] | None = None, results_dir: str | os.PathLike[str] | None = None
) -> dict[str, dict[str, Any]]:
    """:func:`targets_spread` of each arm of ``arms`` (default :data:`SEED_ARMS`), read from the comparisons'
    ``anticipation.json`` in ``results_dir`` (default ``data/results/``)."""
    root = Path(results_dir) if results_dir is not None else RESULTS_DIR
    arms = SEED_ARMS if arms is None else arms
    loaded: dict[str, dict[str, Any]] = {}
    for folder in sorted({f for entries in arms.values() for f, _ in entries}):
        path = root / folder / "anticipation.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: run its `python -m efold_lib anticipation` (data/README.md)")
        loaded[folder] = json.loads(path.read_text(encoding="utf-8"))
    return {label: targets_spread([(loaded[f], p) for f, p in entries]) for label, entries in arms.items()}


def targets_spread_markdown(spreads: dict[str, dict[str, Any]]) -> str:
    """:func:`targets_spread` results, one row per arm (its label as key): mean (min-max) over the seeds of the targets
    met and the values behind four of them; a large step's seeds with an unsettled trial are counted after the range."""

    def cell(v: dict[str, Any], digits: int) -> str:
        if v["mean"] is None:
            return f"none settled ({v['unsettled']})"
        lo, hi = (f"{x:.{digits}f}" if isinstance(x, float) else str(x) for x in (v["min"], v["max"]))
        text = f"{v['mean']:.{digits}f} ({lo}-{hi})"
        return text + (f", {v['unsettled']} unsettled" if v["unsettled"] else "")

    lines = [
        "| arm | seeds | targets met (of 7) | Table II max abs L (steps) | Table II max MSE / authors' | "
        "2 rad worst settling (steps) | 3 rad worst settling (steps) |",
        "|---|---:|---|---|---|---|---|",
    ]
    for label, sp in spreads.items():
        m = sp["summary"]
        lines.append(
            f"| {label} | {sp['seeds']} | {cell(m['met'], 1)} | {cell(m['table2_abs_latency_steps_max'], 2)} | "
            f"{cell(m['table2_mse_over_authors_max'], 2)} | {cell(m['step_2rad_settling_max_steps'], 1)} | "
            f"{cell(m['step_3rad_settling_max_steps'], 1)} |"
        )
    return "\n".join(lines)


def markdown(result: dict[str, Any]) -> str:
    """The comparison as Markdown tables (one row per policy)."""
    specs = result["policies"]
    lines = [
        "| policy | "
        + " | ".join(
            f"II a={c['alpha']:g} w={c['omega']:g}: MSE / L / sat" for c in result["results"][specs[0]]["table2"]
        )
        + " |",
        "|---|" + "---|" * len(result["results"][specs[0]]["table2"]),
    ]
    for s in specs:
        cells = [
            f"{c['mse']['mean']:.4f} / {c['latency_steps']['mean']:+.2f} / {c['saturation_pct']['mean']:.1f}"
            for c in result["results"][s]["table2"]
        ]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| policy | III tst (steps) | III overshoot % | 2 rad settle mean / max | 3 rad settle mean / max | "
        + " | ".join(f"{m}: MSE / delay" for m in MOTIONS)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(MOTIONS),
    ]
    for s in specs:
        r = result["results"][s]
        big = []
        for amp in ("2", "3"):
            x = r["large_steps"][amp]
            mean = "-" if x["settling_steps_mean"] is None else f"{x['settling_steps_mean']:.1f}"
            big.append(f"{mean} / {'-' if x['settling_steps_max'] is None else x['settling_steps_max']}")
        mot = []
        for m in MOTIONS:
            x = r["motions"][m]
            d = "-" if x["delay_steps"] is None else f"{x['delay_steps']:+.1f}"
            mse = "-" if x["mse"] is None else f"{x['mse']:.4f}"
            mot.append(f"{mse} / {d}" + (f" ({x['drops']} drops)" if x["drops"] else ""))
        lines.append(
            f"| {s} | {r['table3']['tst_steps']['mean']:.1f} | {r['table3']['overshoot_pct']['mean']:.1f} | "
            + " | ".join(big)
            + " | "
            + " | ".join(mot)
            + " |"
        )
    return "\n".join(lines) + "\n"


def report_markdown(result: dict[str, Any]) -> str:
    """``anticipation.md``: the command and machine, :func:`markdown`'s tables, the targets of the candidate and
    every policy against every target."""
    machine = result.get("machine") or {}
    where = f"{machine_label(machine)}, {machine.get('utc', '?')}" if machine else ""
    head = (
        f"# Anticipation comparison\n\n`{result.get('command', '')}`"
        + (f" on {where}" if where else "")
        + "\n\nTable II cells: wrapped MSE (rad^2) / latency L (steps, negative = lag) / saturation (%). Motions: "
        "MSE / best-fit delay of the block behind the goal (steps). Settling: 5 % band, steps from the onset; '-' = "
        "some trial did not settle.\n\n"
    )
    rows = []
    for key, t in result.get("targets", {}).items():
        if isinstance(t, dict):
            rows.append(f"| {key} | {_shown(t['value'])} | {t['target']} | {'met' if t['met'] else 'not met'} |")
    cand = result.get("targets", {}).get("candidate", "?")
    return (
        head
        + markdown(result)
        + f"\nTargets for `{cand}`:\n\n| target | value | wanted | |\n|---|---|---|---|\n"
        + "\n".join(rows)
        + "\n"
        + _targets_matrix(result)
    )


def _shown(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else ("not all settled" if v is None else str(v))


def _targets_matrix(result: dict[str, Any]) -> str:
    """Every policy but the two references against every target: met or not (empty without both references)."""
    refs = ("efold-authors", "best")
    if not all(r in result.get("results", {}) for r in refs):
        return ""
    names = [p for p in result["policies"] if p not in refs]
    checked = {p: targets(result, p, *refs) for p in names}
    if not checked:
        return ""
    keys = list(next(iter(checked.values())))
    lines = [
        "",
        "Every policy against the targets (met / not met, value in brackets):",
        "",
        "| target | " + " | ".join(f"`{p}`" for p in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for k in keys:
        cells = []
        for p in names:
            t = checked[p][k]
            cells.append(f"{'met' if t['met'] else 'not met'} ({_shown(t['value'])})")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines.append("| targets met | " + " | ".join(str(targets_met(checked[p])) for p in names) + " |")
    return "\n".join(lines) + "\n"
