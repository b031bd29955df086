"""The paper's test protocols (section IV.B) over many seeded trials, and their JSON.

* :func:`sinusoid_protocol` -- goal ``alpha * sin(omega * t)`` (t the step index), alpha in
  {0.5, 1.0} rad, omega in {0.1, 0.05} rad/step, initial block angle 0, 400 steps,
  50 seeded trials per condition: wrapped MSE (rad^2), latency (steps and s; negative =
  lag), saturation (%), energy per 100 steps. Table II.
* :func:`step_protocol` -- goal 0 until step 50, then 1 rad; 300 steps; 200 seeded trials:
  peak time and settling time (5 % band) in steps *from the step onset*, overshoot (%),
  steady-state error (%, last 20 steps). Table III.
* :func:`validation_protocol` / :func:`standard_protocol` -- training's two validations
  (:mod:`efold_lib.evaluation.rollouts`) as test runs, success at 0.1 and 0.05 rad.
* :func:`run_protocol` (one by name), :func:`evaluate_policy` (several, with the machine),
  :func:`track_goals` (a recorded goal trajectory).

Trial ``i`` uses the environment seed ``seed + i`` (the same seeds in every sinusoid
condition), so a protocol run is deterministic per seed whatever ``workers`` is
(:func:`efold_lib.evaluation.parallel.run_trials`).

Every protocol counts drops (the block leaves the palm) and reports them: a dropped
trial stays in ``per_trial`` with ``dropped: true``, counts in ``drops``, counts as a
failure in the success rates and as "not settled" in ``settled_fraction``; the metric
means and standard deviations are taken over the *completed* (not dropped) trials and
say how many (``n``).

JSON (what :meth:`SinusoidResult.to_json` etc. and ``python -m efold_lib evaluate`` write):

* ``sinusoid``: ``conditions``, a list of ``{alpha, omega, trials, completed, drops,
  diverged, mse, latency_steps, latency_s, saturation_pct, energy_per_100_steps,
  best_seed, per_trial}``; each metric is ``{"mean", "std", "n"}``;
* ``step``: ``{trials, completed, drops, diverged, tp_steps, tst_steps, overshoot_pct,
  ess_pct, settled_fraction, best_seed, per_trial}`` (``tst_steps`` over settled trials);
* ``validation`` / ``standard``: ``{trials, success_rate_0.1, success_rate_0.05, drops,
  diverged, final_errors}``;

each with ``protocol``, ``seed``, ``workers`` and ``wall_s``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from efold_lib import metrics
from efold_lib.common import SUCCESS_THRESHOLDS, finite_or_none, json_safe, machine_info
from efold_lib.evaluation.parallel import check_positive_int, run_trials
from efold_lib.evaluation.rollouts import Rollout, rollout
from efold_lib.evaluation.trials import (
    DEFAULT_SEED,
    DEFAULT_TRIALS,
    PROTOCOLS,
    SINUSOID_CONDITIONS,
    SINUSOID_STEPS,
    SINUSOID_TRIALS,
    STANDARD_TRIALS,
    STEP_ONSET,
    STEP_STEPS,
    STEP_TARGET,
    STEP_TRIALS,
    TRACKING_KEYS,
    VALIDATION_TRIALS,
    PolicySpec,
    policy_label,
    resolve_policy,
)

__all__ = [
    "SinusoidCondition",
    "SinusoidResult",
    "StepResult",
    "evaluate_policy",
    "run_protocol",
    "sinusoid_protocol",
    "standard_protocol",
    "step_protocol",
    "track_goals",
    "validation_protocol",
]


def _stat(values: Iterable[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


# --------------------------------------------------------------------------- sinusoid protocol (Table II)


@dataclass
class SinusoidCondition:
    """One (alpha, omega) condition of :func:`sinusoid_protocol`; metric dicts are ``{"mean", "std", "n"}``."""

    alpha: float
    omega: float
    trials: int
    completed: int
    """Trials that ran all steps without a drop (the metric statistics are over these)."""
    drops: int
    diverged: int
    mse: dict[str, Any]
    """Wrapped MSE (rad^2)."""
    latency_steps: dict[str, Any]
    """Latency at the goal's dominant frequency (steps; negative = lag)."""
    latency_s: dict[str, Any]
    saturation_pct: dict[str, Any]
    energy_per_100_steps: dict[str, Any]
    best_seed: int | None
    """Seed of the completed trial with the lowest MSE (for the best-trial plot)."""
    per_trial: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class SinusoidResult:
    """Outcome of :func:`sinusoid_protocol` (the paper's Table II)."""

    conditions: list[SinusoidCondition]
    trials: int
    steps: int
    seed: int
    workers: int
    wall_s: float
    policy: str = ""

    def condition(self, alpha: float, omega: float) -> SinusoidCondition:
        """The condition with these alpha (rad) and omega (rad/step)."""
        for c in self.conditions:
            if math.isclose(c.alpha, alpha) and math.isclose(c.omega, omega):
                return c
        raise KeyError(f"no condition alpha={alpha}, omega={omega}")

    def to_json(self) -> dict[str, Any]:
        return json_safe(
            {
                "protocol": "sinusoid",
                "policy": self.policy,
                "trials": self.trials,
                "steps": self.steps,
                "seed": self.seed,
                "workers": self.workers,
                "wall_s": round(self.wall_s, 2),
                "conditions": [asdict(c) for c in self.conditions],
            }
        )


def _summarise_sinusoid(alpha: float, omega: float, rows: list[dict[str, Any]], steps: int) -> SinusoidCondition:
    done = [r for r in rows if not r["dropped"] and not r["diverged"] and r["steps"] == steps]
    best = min(done, key=lambda r: r["mse"] if r["mse"] is not None else math.inf, default=None)
    return SinusoidCondition(
        alpha=float(alpha),
        omega=float(omega),
        trials=len(rows),
        completed=len(done),
        drops=metrics.count_drops([r["dropped"] for r in rows]),
        diverged=sum(bool(r["diverged"]) for r in rows),
        **{k: _stat(r[k] for r in done) for k in TRACKING_KEYS},
        best_seed=None if best is None else int(best["seed"]),
        per_trial=rows,
    )


def sinusoid_protocol(
    policy: PolicySpec,
    trials: int = SINUSOID_TRIALS,
    seed: int = DEFAULT_SEED,
    conditions: Sequence[tuple[float, float]] = SINUSOID_CONDITIONS,
    steps: int = SINUSOID_STEPS,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> SinusoidResult:
    """The paper's sinusoid test: per (alpha, omega), ``trials`` seeded trials (seeds ``seed + i``) of ``steps`` steps.

    Goal ``alpha * sin(omega * t)`` rad, the block starts at 0 rad. See :func:`sinusoid_trial`
    and :mod:`efold_lib.metrics` for the metrics.
    """
    n = check_positive_int(trials, "trials")
    t0 = time.perf_counter()
    specs = [
        {"alpha": float(a), "omega": float(w), "seed": int(seed) + i, "steps": int(steps)}
        for a, w in conditions
        for i in range(n)
    ]
    rows = run_trials(
        policy,
        "sinusoid",
        specs,
        workers=workers,
        engine=engine,
        ray_address=ray_address,
        progress=progress,
        desc=f"sinusoid {policy_label(policy)}",
    )
    conds = [_summarise_sinusoid(a, w, rows[j * n : (j + 1) * n], int(steps)) for j, (a, w) in enumerate(conditions)]
    return SinusoidResult(
        conditions=conds,
        trials=n,
        steps=int(steps),
        seed=int(seed),
        workers=int(workers),
        wall_s=time.perf_counter() - t0,
        policy=policy_label(policy),
    )


# --------------------------------------------------------------------------- step protocol (Table III)


@dataclass
class StepResult:
    """Outcome of :func:`step_protocol` (the paper's Table III); times in steps from the step onset."""

    trials: int
    completed: int
    drops: int
    diverged: int
    tp_steps: dict[str, Any]
    """Peak time (steps from the onset; the paper seems to count it from step 0: add 50)."""
    tst_steps: dict[str, Any]
    """Settling time into the 5 % band (steps from the onset), over the settled trials."""
    overshoot_pct: dict[str, Any]
    ess_pct: dict[str, Any]
    settled_fraction: float
    """Settled trials / all trials (dropped ones count as not settled)."""
    best_seed: int | None
    """Seed of the settled trial with the shortest settling time (ties: smallest |overshoot|)."""
    steps: int = STEP_STEPS
    onset: int = STEP_ONSET
    target: float = STEP_TARGET
    seed: int = DEFAULT_SEED
    workers: int = 1
    wall_s: float = 0.0
    policy: str = ""
    per_trial: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        per_trial = d.pop("per_trial")
        return json_safe({"protocol": "step", **d, "wall_s": round(self.wall_s, 2), "per_trial": per_trial})


def step_protocol(
    policy: PolicySpec,
    trials: int = STEP_TRIALS,
    seed: int = DEFAULT_SEED,
    steps: int = STEP_STEPS,
    onset: int = STEP_ONSET,
    target: float = STEP_TARGET,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> StepResult:
    """The paper's step test: goal 0 until ``onset``, then ``target`` rad; ``trials`` seeded trials of ``steps``
    steps."""
    n = check_positive_int(trials, "trials")
    t0 = time.perf_counter()
    specs = [
        {"seed": int(seed) + i, "steps": int(steps), "onset": int(onset), "target": float(target)} for i in range(n)
    ]
    rows = run_trials(
        policy,
        "step",
        specs,
        workers=workers,
        engine=engine,
        ray_address=ray_address,
        progress=progress,
        desc=f"step {policy_label(policy)}",
    )
    done = [r for r in rows if not r["dropped"] and not r["diverged"] and r["steps"] == steps]
    settled = [r for r in rows if r["settled"]]
    best = min(settled, key=lambda r: (r["tst_steps"], abs(r["overshoot_pct"])), default=None)
    return StepResult(
        trials=n,
        completed=len(done),
        drops=metrics.count_drops([r["dropped"] for r in rows]),
        diverged=sum(bool(r["diverged"]) for r in rows),
        tp_steps=_stat(r["tp_steps"] for r in done),
        tst_steps=_stat(r["tst_steps"] for r in settled),
        overshoot_pct=_stat(r["overshoot_pct"] for r in done),
        ess_pct=_stat(r["ess_pct"] for r in done),
        settled_fraction=len(settled) / n,
        best_seed=None if best is None else int(best["seed"]),
        steps=int(steps),
        onset=int(onset),
        target=float(target),
        seed=int(seed),
        workers=int(workers),
        wall_s=time.perf_counter() - t0,
        policy=policy_label(policy),
        per_trial=rows,
    )


# --------------------------------------------------------------------------- validation / standard as test runs
def _success_json(
    protocol: str,
    n: int,
    errors: np.ndarray,
    dropped: list[bool],
    diverged: int,
    seed: int,
    workers: int,
    wall_s: float,
    policy: str,
    extra: dict[str, Any],
) -> dict[str, Any]:
    err = np.nan_to_num(errors.astype(np.float64), nan=np.inf)
    return json_safe(
        {
            "protocol": protocol,
            "policy": policy,
            "trials": n,
            **extra,
            **{f"success_rate_{th:g}": float(np.mean(err < th)) for th in SUCCESS_THRESHOLDS},
            "drops": metrics.count_drops(dropped),
            "diverged": diverged,
            "seed": seed,
            "workers": workers,
            "wall_s": round(wall_s, 2),
            "final_errors": errors.tolist(),
        }
    )


def validation_protocol(
    policy: PolicySpec,
    trials: int = VALIDATION_TRIALS,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """:func:`sequential_validation` as a test run (JSON dict): success over all 3 x ``trials`` goals at 0.1/0.05 rad.

    A goal whose segment was not reached because of a drop counts as a failure.
    """
    n = check_positive_int(trials, "trials")
    t0 = time.perf_counter()
    rows = run_trials(
        policy,
        "validation",
        [{"seed": int(seed) + i} for i in range(n)],
        workers=workers,
        engine=engine,
        ray_address=ray_address,
        progress=progress,
        desc=f"validation {policy_label(policy)}",
    )
    errors = np.array([[np.nan if e is None else e for e in r["final_errors"]] for r in rows], dtype=np.float64)
    return _success_json(
        "validation",
        n,
        errors.ravel(),
        [r["dropped"] for r in rows],
        sum(r["diverged"] for r in rows),
        int(seed),
        int(workers),
        time.perf_counter() - t0,
        policy_label(policy),
        {"n_goals": int(errors.shape[1]), "hold_steps": 100},
    )


def standard_protocol(
    policy: PolicySpec,
    trials: int = STANDARD_TRIALS,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """:func:`standard_episodes` as a test run (JSON dict): final error under 0.1 / 0.05 rad; a drop is a failure."""
    n = check_positive_int(trials, "trials")
    t0 = time.perf_counter()
    rows = run_trials(
        policy,
        "standard",
        [{"seed": int(seed) + i} for i in range(n)],
        workers=workers,
        engine=engine,
        ray_address=ray_address,
        progress=progress,
        desc=f"standard {policy_label(policy)}",
    )
    errors = np.array([np.inf if r["dropped"] or r["final_error"] is None else r["final_error"] for r in rows])
    res = _success_json(
        "standard",
        n,
        errors,
        [r["dropped"] for r in rows],
        0,
        int(seed),
        int(workers),
        time.perf_counter() - t0,
        policy_label(policy),
        {"steps": 100},
    )
    res["final_errors"] = [r["final_error"] for r in rows]
    return res


def run_protocol(
    policy: PolicySpec,
    protocol: str,
    trials: int | None = None,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run one protocol (``"sinusoid"``, ``"step"``, ``"validation"``, ``"standard"``) and return its JSON dict.

    ``trials`` defaults to the paper's count (:data:`DEFAULT_TRIALS`).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    n = DEFAULT_TRIALS[protocol] if trials is None else trials
    kw = {
        "trials": n,
        "seed": seed,
        "workers": workers,
        "engine": engine,
        "ray_address": ray_address,
        "progress": progress,
    }
    if protocol == "sinusoid":
        return sinusoid_protocol(policy, **kw).to_json()
    if protocol == "step":
        return step_protocol(policy, **kw).to_json()
    if protocol == "validation":
        return validation_protocol(policy, **kw)
    return standard_protocol(policy, **kw)


def evaluate_policy(
    policy: PolicySpec,
    protocols: Sequence[str] = PROTOCOLS,
    trials: int | Mapping[str, int] | None = None,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run several protocols on one policy: ``{"policy", "protocols": {name: json}, "trials", "machine", "wall_s"}``.

    ``trials``: one count for every protocol, a dict per protocol, or ``None`` for the paper's counts.
    """
    t0 = time.perf_counter()
    out: dict[str, Any] = {}
    counts: dict[str, int] = {}
    for p in protocols:
        n = trials.get(p) if isinstance(trials, Mapping) else trials
        n = DEFAULT_TRIALS[p] if n is None else n
        counts[p] = int(n)
        out[p] = run_protocol(
            policy, p, trials=n, seed=seed, workers=workers, engine=engine, ray_address=ray_address, progress=progress
        )
    paper = {p: DEFAULT_TRIALS[p] for p in protocols}
    return json_safe(
        {
            "policy": policy_label(policy),
            "protocols": out,
            "trials": counts,
            "paper_trials": paper,
            "reduced_trials": any(counts[p] < paper[p] for p in protocols),
            "seed": seed,
            "workers": workers,
            "machine": machine_info(),
            "wall_s": round(time.perf_counter() - t0, 2),
        }
    )


def track_goals(
    policy: PolicySpec,
    goal_values: ArrayLike,
    initial_angle: float | None = None,
    seed: int = 0,
    trace: bool = False,
) -> tuple[dict[str, Any], Rollout]:
    """Track a goal trajectory (rad, one per 0.04 s step): its metrics (JSON dict) and the rollout.

    ``initial_angle`` defaults to the first goal. With ``trace`` the dict also holds the
    per-step ``goal``, ``angle`` and ``actions``.
    """
    from efold_lib.goals import Recorded

    rec = Recorded(goal_values)
    vals = rec.samples
    start = float(vals[0]) if initial_angle is None else float(initial_angle)
    pol = resolve_policy(policy)
    r = rollout(pol, rec, int(vals.size), seed=seed, initial_angle=start)
    out: dict[str, Any] = {
        "policy": policy_label(policy),
        "steps": r.steps,
        "requested_steps": int(vals.size),
        "initial_angle": start,
        "seed": seed,
    }
    if r.steps >= 4:
        m = metrics.tracking_metrics(r.angle, r.goal, r.actions)
        out.update({k: finite_or_none(m[k]) for k in TRACKING_KEYS})
        out["omega"] = finite_or_none(m["omega"])
    else:
        out.update(dict.fromkeys((*TRACKING_KEYS, "omega")))
        if r.steps:
            out["mse"] = finite_or_none(metrics.wrapped_mse(r.angle, r.goal))
            out["saturation_pct"] = finite_or_none(metrics.saturation_pct(r.actions))
            out["energy_per_100_steps"] = finite_or_none(metrics.energy_per_100_steps(r.actions))
    out["dropped"], out["diverged"] = r.dropped, r.diverged
    if trace:
        out.update({"goal": r.goal.tolist(), "angle": r.angle.tolist(), "actions": r.actions.tolist()})
    return json_safe(out), r
