"""The test protocols' constants and single trials (the paper's section IV.B), and the policies they run.

A *trial* is one seeded episode of one protocol, scored with :mod:`efold_lib.metrics` into a flat dict:

* :func:`sinusoid_trial` -- goal ``alpha * sin(omega * t)`` (t the step index), block from 0 rad;
* :func:`step_trial` -- goal 0 until :data:`STEP_ONSET`, then :data:`STEP_TARGET` rad;
* :func:`validation_trial` / :func:`standard_trial` -- one trial of training's two validations.

:func:`run_trial` runs one by protocol name in a reused environment (:class:`EnvCache`); the engines of
:mod:`efold_lib.evaluation.parallel` call it, here or in worker processes.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from efold_lib import metrics
from efold_lib.common import TEST_SEED, finite_or_none
from efold_lib.env import EfoldBlockEnv, make_env
from efold_lib.evaluation.rollouts import Rollout, rollout, sequential_validation, standard_episodes
from efold_lib.goals import Sinusoid, Step

__all__ = [
    "DEFAULT_SEED",
    "DEFAULT_TRIALS",
    "PROTOCOLS",
    "SINUSOID_CONDITIONS",
    "SINUSOID_STEPS",
    "SINUSOID_TRIALS",
    "STANDARD_TRIALS",
    "STEP_KEYS",
    "STEP_ONSET",
    "STEP_STEPS",
    "STEP_TARGET",
    "STEP_TRIALS",
    "TRACKING_KEYS",
    "VALIDATION_TRIALS",
    "EnvCache",
    "PolicySpec",
    "policy_label",
    "resolve_policy",
    "run_trial",
    "sinusoid_trial",
    "standard_trial",
    "step_response",
    "step_trial",
    "validation_trial",
]

DEFAULT_SEED = TEST_SEED
"""First environment seed of the test protocols (:data:`efold_lib.common.TEST_SEED`; training validates on
:data:`~efold_lib.common.VALIDATION_SEED` and on)."""
SINUSOID_CONDITIONS: tuple[tuple[float, float], ...] = ((0.5, 0.1), (0.5, 0.05), (1.0, 0.1), (1.0, 0.05))
"""The paper's (alpha rad, omega rad/step) pairs, in Table II's order."""
SINUSOID_STEPS = 400
"""Steps (of :data:`~efold_lib.common.DT` s) of a sinusoid trial."""
SINUSOID_TRIALS = 50
"""Seeded trials per sinusoid condition (4 x 50 = 200 tests)."""
STEP_ONSET = 50
"""The step goal is 0 before this step and :data:`STEP_TARGET` from it on."""
STEP_TARGET = 1.0
"""The step goal's final angle (rad)."""
STEP_STEPS = 300
STEP_TRIALS = 200
VALIDATION_TRIALS = 50
"""Trials of the validation protocol (3 goals each)."""
STANDARD_TRIALS = 100
"""Episodes of the standard protocol."""
PROTOCOLS: tuple[str, ...] = ("sinusoid", "step", "validation", "standard")
DEFAULT_TRIALS: dict[str, int] = {
    "sinusoid": SINUSOID_TRIALS,
    "step": STEP_TRIALS,
    "validation": VALIDATION_TRIALS,
    "standard": STANDARD_TRIALS,
}

TRACKING_KEYS: tuple[str, ...] = ("mse", "latency_steps", "latency_s", "saturation_pct", "energy_per_100_steps")
"""The sinusoid metrics of a trial: wrapped MSE (rad^2), latency (steps, s), saturation (%), energy per 100 steps."""
STEP_KEYS: tuple[str, ...] = ("tp_steps", "tst_steps", "overshoot_pct", "ess_pct")
"""The step metrics of a trial: peak and settling time (steps from the onset), overshoot and steady-state error (%)."""

PolicySpec = Any  # a name, a path, or a policy object with act(obs)


def policy_label(policy: PolicySpec) -> str:
    """A short name for a policy spec (the name or path given, or the object's ``name``)."""
    if isinstance(policy, (str, os.PathLike)):
        return os.fspath(policy)
    return str(getattr(policy, "name", None) or type(policy).__name__)


def resolve_policy(policy: PolicySpec) -> Any:
    """The policy object of a spec: a name or path is loaded (:func:`efold_lib.policies.load_policy`), an object
    with ``act(obs)`` is returned as it is; anything else raises ``TypeError``."""
    if isinstance(policy, (str, os.PathLike)):
        from efold_lib.policies import load_policy

        return load_policy(policy)
    if not hasattr(policy, "act"):
        raise TypeError(f"policy must be a name, a path or an object with act(obs), got {type(policy).__name__}")
    return policy


def sinusoid_trial(
    policy: Any, alpha: float, omega: float, seed: int, steps: int = SINUSOID_STEPS, env: EfoldBlockEnv | None = None
) -> dict[str, Any]:
    """One sinusoid trial: goal ``alpha * sin(omega * t)``, block starting at 0 rad; its metrics as a dict."""
    r = rollout(policy, Sinusoid(alpha, omega), steps, seed=seed, initial_angle=0.0, env=env)
    out: dict[str, Any] = {"alpha": float(alpha), "omega": float(omega), "seed": int(seed), "steps": r.steps}
    if r.steps >= 4:
        m = metrics.tracking_metrics(r.angle, r.goal, r.actions)
        out.update({k: finite_or_none(m[k]) for k in TRACKING_KEYS})
    else:
        out.update(dict.fromkeys(TRACKING_KEYS))
    out["dropped"], out["diverged"] = r.dropped, r.diverged
    return out


def step_response(r: Rollout) -> np.ndarray:
    """The block angle indexed by time: ``[reset angle, angle after step 0, after step 1, ...]`` (rad)."""
    return np.concatenate([[r.reset_angle], r.angle])


def step_trial(
    policy: Any,
    seed: int,
    steps: int = STEP_STEPS,
    onset: int = STEP_ONSET,
    target: float = STEP_TARGET,
    env: EfoldBlockEnv | None = None,
) -> dict[str, Any]:
    """One step trial (goal 0 until ``onset``, then ``target`` rad; block at 0 rad); its metrics as a dict.

    Times are in steps from the onset (see :mod:`efold_lib.metrics`). A dropped trial is
    scored on the steps it has and never counts as settled.
    """
    r = rollout(policy, Step(onset, target, 0.0), steps, seed=seed, initial_angle=0.0, env=env)
    out: dict[str, Any] = {"seed": int(seed), "steps": r.steps}
    y = step_response(r)
    keys = STEP_KEYS
    if y.size >= onset + 2:
        window = min(metrics.STEADY_STATE_WINDOW, y.size - onset)
        m = metrics.step_metrics(y, onset, target, 0.0, window=window)
        out.update({k: finite_or_none(m[k]) for k in keys})
        out["settled"] = bool(m["settled"]) and not r.dropped
        if r.dropped:
            out["tst_steps"] = None
    else:
        out.update(dict.fromkeys(keys))
        out["settled"] = False
    out["dropped"], out["diverged"] = r.dropped, r.diverged
    return out


def validation_trial(policy: Any, seed: int, env: EfoldBlockEnv | None = None) -> dict[str, Any]:
    """One trial of :func:`sequential_validation` (3 goals held 100 steps), seeded ``seed``."""
    res = sequential_validation(policy, n_trials=1, seed=seed, env=env)
    return {
        "seed": int(seed),
        "final_errors": [finite_or_none(e) for e in res.final_errors],
        "dropped": bool(res.drops),
        "diverged": bool(res.diverged),
        "env_steps": res.env_steps,
    }


def standard_trial(policy: Any, seed: int, env: EfoldBlockEnv | None = None) -> dict[str, Any]:
    """One of :func:`standard_episodes` (a random goal held for 100 steps), seeded ``seed``."""
    res = standard_episodes(policy, n_episodes=1, seed=seed, env=env)
    return {
        "seed": int(seed),
        "final_error": finite_or_none(res.final_errors[0]),
        "dropped": bool(res.drops),
        "env_steps": res.env_steps,
    }


_ENV_SETTINGS: dict[str, tuple[str, int | None]] = {
    "sinusoid": ("dense", None),
    "step": ("dense", None),
    "validation": ("sparse", 300),
    "standard": ("sparse", 100),
}


def run_trial(kind: str, policy: Any, env: EfoldBlockEnv, spec: dict[str, Any]) -> dict[str, Any]:
    """One trial of protocol ``kind`` (one of :data:`PROTOCOLS`) as ``spec`` describes it, in ``env``."""
    if kind == "sinusoid":
        return sinusoid_trial(policy, spec["alpha"], spec["omega"], spec["seed"], spec["steps"], env=env)
    if kind == "step":
        return step_trial(policy, spec["seed"], spec["steps"], spec["onset"], spec["target"], env=env)
    if kind == "validation":
        return validation_trial(policy, spec["seed"], env=env)
    if kind == "standard":
        return standard_trial(policy, spec["seed"], env=env)
    raise ValueError(f"unknown protocol {kind!r}; expected one of {', '.join(PROTOCOLS)}")


class EnvCache:
    """One environment per protocol kind, reused across trials (``reset(seed)`` makes each trial independent)."""

    def __init__(self) -> None:
        self.envs: dict[str, EfoldBlockEnv] = {}

    def get(self, kind: str) -> EfoldBlockEnv:
        if kind not in self.envs:
            reward, max_steps = _ENV_SETTINGS[kind]
            self.envs[kind] = make_env(reward=reward, max_steps=max_steps, goal_rate=True)
        return self.envs[kind]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
