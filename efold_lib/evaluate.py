"""Evaluation protocols: run a policy on the environment, score its tracking and count drops.

Training-time protocols (used by :mod:`efold_lib.train`):

* :func:`sequential_validation` -- the paper's validation: ``n_trials`` seeded
  trials, each with a random initial block pose and ``n_goals`` sequential goals
  drawn uniformly in (-pi, pi), each held ``hold_steps`` steps; a goal counts as
  achieved when the rotation error at the end of its segment is under the
  threshold (recorded at 0.1 and 0.05 rad).
* :func:`standard_episodes` -- upstream's standard RotateZ task: one random goal
  held for 100 steps, success when the final rotation error is under 0.1 rad
  (the authors' released actor scores 0.81 on 100 seeded episodes here).

Test protocols of the paper (section IV.B), scored with :mod:`efold_lib.metrics`:

* :func:`sinusoid_protocol` -- goal ``alpha * sin(omega * t)`` (t the step index), alpha in
  {0.5, 1.0} rad, omega in {0.1, 0.05} rad/step, initial block angle 0, 400 steps,
  50 seeded trials per condition: wrapped MSE (rad^2), latency (steps and s; negative =
  lag), saturation (%), energy per 100 steps. Table II.
* :func:`step_protocol` -- goal 0 until step 50, then 1 rad; 300 steps; 200 seeded trials:
  peak time and settling time (5 % band) in steps *from the step onset*, overshoot (%),
  steady-state error (%, last 20 steps). Table III.
* :func:`validation_protocol` / :func:`standard_protocol` -- the two protocols above as
  test runs, success at 0.1 and 0.05 rad.

Trial ``i`` uses the environment seed ``seed + i`` (the same seeds in every sinusoid
condition), so a protocol run is deterministic per seed whatever ``workers`` is.
``workers > 1`` runs trials in that many spawned processes; each loads the policy
once (by name or path, or unpickles the policy object given) and reuses one environment.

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

each with ``protocol``, ``seed``, ``workers`` and ``wall_s``. :func:`write_results`
writes one JSON per policy with all four protocols plus machine information to
``data/results/`` and :func:`write_tables` renders Tables II and III as markdown.

CLI (``python -m efold_lib ...``, see :func:`add_cli_commands`)::

    evaluate --policy NAME_OR_PATH --protocol sinusoid|step|validation|standard|all
             [--trials N] [--seed S] [--workers W] [--json OUT|-]
    track [GOALS.csv | --goals GOALS.csv] --policy NAME_OR_PATH [--initial-angle A]
          [--seed S] [--json OUT|-] [--plot OUT.png] [--trace]
    tables [--policies NAME ...] [--out DIR] [--trials N] [--workers W] [--from-json]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import pickle
import platform
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from efold_lib import metrics
from efold_lib.env import EfoldBlockEnv, make_env
from efold_lib.goals import Sinusoid, Step, validation_goals
from efold_lib.paths import REPO_DIR, RESULTS_DIR

THRESHOLDS = (0.1, 0.05)


@dataclass
class ValidationResult:
    """Outcome of :func:`sequential_validation`."""

    success_01: float
    """Fraction of all goals achieved within 0.1 rad at the end of their segment."""
    success_005: float
    """Fraction of all goals achieved within 0.05 rad."""
    drops: int
    """Trials in which the block left the palm (their remaining goals count as failures)."""
    diverged: int
    """Trials ended by a MuJoCo divergence."""
    n_trials: int
    n_goals: int
    env_steps: int
    final_errors: list[float] = field(default_factory=list)
    """Rotation error (rad) at the end of every segment, ``nan`` where the trial had ended."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class StandardResult:
    """Outcome of :func:`standard_episodes`."""

    success: float
    """Fraction of episodes whose final rotation error is under 0.1 rad."""
    drops: int
    n_episodes: int
    env_steps: int
    success_005: float = float("nan")
    """Fraction of episodes whose final rotation error is under 0.05 rad."""
    final_errors: list[float] = field(default_factory=list)
    """Final rotation error (rad) of every episode (a dropped one keeps its last error)."""
    dropped: list[bool] = field(default_factory=list)
    """Whether each episode ended with a drop."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _act(policy: Any, obs: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(policy.act(obs), dtype=np.float64)


def sequential_validation(
    policy: Any,
    n_trials: int = 50,
    seed: int = 10_000,
    n_goals: int = 3,
    hold_steps: int = 100,
    reward: str = "sparse",
    env: EfoldBlockEnv | None = None,
) -> ValidationResult:
    """The paper's validation protocol (see module docstring); trial ``i`` uses seed ``seed + i``."""
    own = env is None
    env = env or make_env(reward=reward, max_steps=n_goals * hold_steps)
    errors = np.full((n_trials, n_goals), np.nan)
    drops = diverged = steps = 0
    try:
        for i in range(n_trials):
            goals = validation_goals(np.random.default_rng(seed + i), n_goals=n_goals, hold_steps=hold_steps)
            obs, _ = env.reset(seed=seed + i, options={"goal_source": goals})
            for t in range(1, n_goals * hold_steps + 1):
                obs, _, terminated, _, info = env.step(_act(policy, obs))
                steps += 1
                if t % hold_steps == 0:
                    errors[i, t // hold_steps - 1] = info["rotation_error"]
                if terminated:
                    drops += bool(info["dropped"])
                    diverged += bool(info["diverged"])
                    break
    finally:
        if own:
            env.close()
    achieved = {th: float(np.mean(np.nan_to_num(errors, nan=np.inf) < th)) for th in THRESHOLDS}
    return ValidationResult(
        success_01=achieved[0.1],
        success_005=achieved[0.05],
        drops=drops,
        diverged=diverged,
        n_trials=n_trials,
        n_goals=n_goals,
        env_steps=steps,
        final_errors=errors.ravel().tolist(),
    )


def standard_episodes(
    policy: Any,
    n_episodes: int = 100,
    seed: int = 0,
    max_steps: int = 100,
    env: EfoldBlockEnv | None = None,
) -> StandardResult:
    """Upstream's standard single-goal episodes, episode ``i`` seeded ``seed + i`` (same draws as RotateZ-v1)."""
    own = env is None
    env = env or make_env(reward="sparse", max_steps=max_steps)
    successes = drops = steps = 0
    finals: list[float] = []
    dropped: list[bool] = []
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            info: dict[str, Any] = {}
            for _ in range(max_steps):
                obs, _, terminated, truncated, info = env.step(_act(policy, obs))
                steps += 1
                if terminated or truncated:
                    break
            drops += bool(info.get("dropped", False))
            successes += (not info.get("dropped", False)) and info["rotation_error"] < 0.1
            finals.append(float(info.get("rotation_error", np.nan)))
            dropped.append(bool(info.get("dropped", False)))
    finally:
        if own:
            env.close()
    ok = ~np.asarray(dropped, dtype=bool)
    err = np.nan_to_num(np.asarray(finals, dtype=np.float64), nan=np.inf)
    return StandardResult(
        success=successes / n_episodes, drops=drops, n_episodes=n_episodes, env_steps=steps,
        success_005=float(np.mean(ok & (err < 0.05))) if n_episodes else float("nan"),
        final_errors=finals, dropped=dropped,
    )


@dataclass
class Rollout:
    """One episode's record, one entry per control step (0.04 s)."""

    goal: np.ndarray
    """Goal z angle the policy was tracking at each step (rad, as set: unwrapped)."""
    angle: np.ndarray
    """Block z angle after each step (rad, continuous)."""
    rotation_error: np.ndarray
    """Rotation between block and goal after each step (rad)."""
    actions: np.ndarray
    """Actions, shape (steps, 20), in [-1, 1]."""
    rewards: np.ndarray
    dropped: bool
    diverged: bool
    frames: list[np.ndarray] = field(default_factory=list)
    """Rendered frames (every ``render_every`` steps) when asked for."""
    reset_angle: float = float("nan")
    """Block z angle (rad) right after the reset, before the first step."""

    @property
    def steps(self) -> int:
        return len(self.goal)

    @property
    def time(self) -> np.ndarray:
        """Time of each step in seconds."""
        from efold_lib.env import DT

        return (np.arange(self.steps) + 1) * DT


def rollout(
    policy: Any,
    goal_source: Any,
    steps: int,
    reward: str = "dense",
    seed: int = 0,
    initial_angle: float | None = 0.0,
    env: EfoldBlockEnv | None = None,
    render_every: int = 0,
    camera: str = "side",
    width: int = 320,
    height: int = 240,
) -> Rollout:
    """Run ``policy`` for ``steps`` steps while ``goal_source(t)`` drives the goal; stop early on a drop.

    ``render_every > 0`` keeps a frame every that many steps (needs an OpenGL context, e.g. ``MUJOCO_GL=egl``).
    """
    own = env is None
    env = env or make_env(reward=reward, max_steps=None)
    rec: dict[str, list[Any]] = {k: [] for k in ("goal", "angle", "rotation_error", "actions", "rewards")}
    frames: list[np.ndarray] = []
    info: dict[str, Any] = {}
    try:
        obs, info = env.reset(seed=seed, options={"goal_source": goal_source, "initial_angle": initial_angle})
        reset_angle = float(info["angle"])
        for t in range(steps):
            action = _act(policy, obs)
            obs, r, terminated, _, info = env.step(action)
            rec["goal"].append(info["step_goal_angle"])
            rec["angle"].append(info["angle"])
            rec["rotation_error"].append(info["rotation_error"])
            rec["actions"].append(np.clip(action, -1, 1))
            rec["rewards"].append(r)
            if render_every and t % render_every == 0:
                frames.append(env.render(camera=camera, width=width, height=height))
            if terminated:
                break
    finally:
        if own:
            env.close()
    return Rollout(
        goal=np.asarray(rec["goal"]), angle=np.asarray(rec["angle"]),
        rotation_error=np.asarray(rec["rotation_error"]), actions=np.asarray(rec["actions"]).reshape(-1, 20),
        rewards=np.asarray(rec["rewards"]), dropped=bool(info.get("dropped", False)),
        diverged=bool(info.get("diverged", False)), frames=frames, reset_angle=reset_angle,
    )


# =========================================================================== test protocols

DEFAULT_SEED = 20_000
"""First environment seed of the test protocols (training validates on 10_000 ... 10_049)."""
SINUSOID_CONDITIONS: tuple[tuple[float, float], ...] = ((0.5, 0.1), (0.5, 0.05), (1.0, 0.1), (1.0, 0.05))
"""The paper's (alpha rad, omega rad/step) pairs, in Table II's order."""
SINUSOID_STEPS = 400
SINUSOID_TRIALS = 50
"""Seeded trials per sinusoid condition (4 x 50 = 200 tests)."""
STEP_ONSET = 50
"""The step goal is 0 before this step and :data:`STEP_TARGET` from it on."""
STEP_TARGET = 1.0
STEP_STEPS = 300
STEP_TRIALS = 200
VALIDATION_TRIALS = 50
STANDARD_TRIALS = 100
PROTOCOLS: tuple[str, ...] = ("sinusoid", "step", "validation", "standard")
DEFAULT_TRIALS: dict[str, int] = {
    "sinusoid": SINUSOID_TRIALS, "step": STEP_TRIALS, "validation": VALIDATION_TRIALS, "standard": STANDARD_TRIALS,
}
TABLE_POLICIES: tuple[str, ...] = ("efold-authors", "dense", "sparse", "best", "mixed")
"""Policies of the shipped tables (``best`` and ``mixed`` when they exist)."""

PAPER_TABLE_II: dict[str, dict[tuple[float, float], dict[str, float]]] = {
    "dense": {
        (0.5, 0.1): {"mse": 0.01, "latency_steps": -1.93},
        (0.5, 0.05): {"mse": 0.01, "latency_steps": -1.84},
        (1.0, 0.1): {"mse": 0.32, "latency_steps": -2.89},
        (1.0, 0.05): {"mse": 0.03, "latency_steps": -2.43},
    },
    "sparse": {},
}
"""The paper's Table II, per policy and (alpha, omega): ``{"mse", "latency_steps"}``, typed by hand.

Only the dense policy's MSE and latency are entered, as issue 4 quotes them from the paper; the paper's sparse
row and its saturation and energy columns were not available here, so those cells print "see paper".
"""
PAPER_TABLE_III: dict[str, dict[str, float]] = {"dense": {}, "sparse": {}}
"""The paper's Table III per policy: ``{"tp_steps", "tst_steps", "overshoot_pct", "ess_pct"}`` (not available here:
the tables print "see paper")."""

PAPER_SOURCE_NOTE = (
    "Paper rows are typed by hand: the dense policy's MSE and L for (alpha, omega) = (0.5, 0.1), (0.5, 0.05), "
    "(1, 0.1), (1, 0.05) as issue 4 quotes them from the paper (MSE 0.01, 0.01, 0.32, 0.03; L -1.93, -1.84, "
    "-2.89, -2.43 steps); they were not re-checked against the PDF here. \"see paper\" marks numbers that were "
    "not available."
)

PolicySpec = Any  # a name, a path, or a policy object with act(obs)


# --------------------------------------------------------------------------- helpers
def _stat(values: Iterable[float]) -> dict[str, Any]:
    """``{"mean", "std", "n"}`` of the finite values (population std); ``None`` entries when there are none."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def _num(x: Any) -> float | None:
    """A finite float, or ``None`` (JSON has no nan)."""
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def json_safe(value: Any) -> Any:
    """``value`` as strict-JSON data: numpy scalars and arrays to Python, NaN/inf to ``None``, paths to str."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _num(value)
    if isinstance(value, Path):
        return str(value)
    return value


def policy_label(policy: PolicySpec) -> str:
    """A short name for a policy spec (the name or path given, or the object's ``name``)."""
    if isinstance(policy, (str, os.PathLike)):
        return os.fspath(policy)
    return str(getattr(policy, "name", None) or type(policy).__name__)


def _resolve(policy: PolicySpec) -> Any:
    if isinstance(policy, (str, os.PathLike)):
        from efold_lib.policies import load_policy

        return load_policy(policy)
    if not hasattr(policy, "act"):
        raise TypeError(f"policy must be a name, a path or an object with act(obs), got {type(policy).__name__}")
    return policy


def machine_info() -> dict[str, Any]:
    """Where and with what a result was measured: platform, CPU count, library versions, UTC time, git commit."""
    import mujoco

    info: dict[str, Any] = {
        "utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    head = REPO_DIR / ".git" / "HEAD"
    try:
        ref = head.read_text().strip()
        if ref.startswith("ref: "):
            ref = (REPO_DIR / ".git" / ref[5:]).read_text().strip()
        info["git_commit"] = ref
    except OSError:
        info["git_commit"] = None
    return info


# --------------------------------------------------------------------------- single trials
def sinusoid_trial(
    policy: Any, alpha: float, omega: float, seed: int, steps: int = SINUSOID_STEPS, env: EfoldBlockEnv | None = None
) -> dict[str, Any]:
    """One sinusoid trial: goal ``alpha * sin(omega * t)``, block starting at 0 rad; its metrics as a dict."""
    r = rollout(policy, Sinusoid(alpha, omega), steps, seed=seed, initial_angle=0.0, env=env)
    out: dict[str, Any] = {"alpha": float(alpha), "omega": float(omega), "seed": int(seed), "steps": r.steps}
    if r.steps >= 4:
        m = metrics.tracking_metrics(r.angle, r.goal, r.actions)
        out.update({k: _num(m[k]) for k in ("mse", "latency_steps", "latency_s", "saturation_pct", "energy_per_100_steps")})
    else:
        out.update(dict.fromkeys(("mse", "latency_steps", "latency_s", "saturation_pct", "energy_per_100_steps")))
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
    keys = ("tp_steps", "tst_steps", "overshoot_pct", "ess_pct")
    if y.size >= onset + 2:
        window = min(metrics.STEADY_STATE_WINDOW, y.size - onset)
        m = metrics.step_metrics(y, onset, target, 0.0, window=window)
        out.update({k: _num(m[k]) for k in keys})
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
    return {"seed": int(seed), "final_errors": [_num(e) for e in res.final_errors],
            "dropped": bool(res.drops), "diverged": bool(res.diverged), "env_steps": res.env_steps}


def standard_trial(policy: Any, seed: int, env: EfoldBlockEnv | None = None) -> dict[str, Any]:
    """One of :func:`standard_episodes` (a random goal held for 100 steps), seeded ``seed``."""
    res = standard_episodes(policy, n_episodes=1, seed=seed, env=env)
    return {"seed": int(seed), "final_error": _num(res.final_errors[0]), "dropped": bool(res.drops),
            "env_steps": res.env_steps}


_ENV_SETTINGS: dict[str, tuple[str, int | None]] = {
    "sinusoid": ("dense", None), "step": ("dense", None), "validation": ("sparse", 300), "standard": ("sparse", 100),
}


def _trial(kind: str, policy: Any, env: EfoldBlockEnv, spec: dict[str, Any]) -> dict[str, Any]:
    if kind == "sinusoid":
        return sinusoid_trial(policy, spec["alpha"], spec["omega"], spec["seed"], spec["steps"], env=env)
    if kind == "step":
        return step_trial(policy, spec["seed"], spec["steps"], spec["onset"], spec["target"], env=env)
    if kind == "validation":
        return validation_trial(policy, spec["seed"], env=env)
    if kind == "standard":
        return standard_trial(policy, spec["seed"], env=env)
    raise ValueError(f"unknown protocol {kind!r}; expected one of {', '.join(PROTOCOLS)}")


class _EnvCache:
    """One environment per protocol kind, reused across trials (``reset(seed)`` makes each trial independent)."""

    def __init__(self) -> None:
        self.envs: dict[str, EfoldBlockEnv] = {}

    def get(self, kind: str) -> EfoldBlockEnv:
        if kind not in self.envs:
            reward, max_steps = _ENV_SETTINGS[kind]
            self.envs[kind] = make_env(reward=reward, max_steps=max_steps)
        return self.envs[kind]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


# worker state (one per spawned process)
_W_POLICY: Any = None
_W_ENVS: _EnvCache | None = None


def _init_worker(payload: tuple[str, Any]) -> None:
    global _W_POLICY, _W_ENVS
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    how, value = payload
    _W_POLICY = _resolve(value) if how == "spec" else pickle.loads(value)
    _W_ENVS = _EnvCache()


def _worker_trial(task: tuple[int, str, dict[str, Any]]) -> tuple[int, dict[str, Any]]:
    index, kind, spec = task
    assert _W_ENVS is not None
    return index, _trial(kind, _W_POLICY, _W_ENVS.get(kind), spec)


@contextmanager
def _single_threaded_children():
    """Children spawned inside inherit one BLAS/OpenMP thread each (the parent's setting is restored)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update(dict.fromkeys(keys, "1"))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _check_workers(workers: int) -> int:
    try:
        w = int(workers)
    except (TypeError, ValueError):
        raise ValueError(f"workers must be a positive integer, got {workers!r}") from None
    if w < 1 or w != workers:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return w


def _check_trials(trials: int, name: str = "trials") -> int:
    try:
        n = int(trials)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive integer, got {trials!r}") from None
    if n < 1 or n != trials:
        raise ValueError(f"{name} must be a positive integer, got {trials!r}")
    return n


ENGINES: tuple[str, ...] = ("local", "ray")
"""How trials run in parallel: ``local`` spawned processes on this machine, or ``ray`` tasks (a local one-node Ray
or a cluster)."""


def run_trials(
    policy: PolicySpec,
    kind: str,
    specs: Sequence[dict[str, Any]],
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    desc: str | None = None,
) -> list[dict[str, Any]]:
    """Run the trials ``specs`` of protocol ``kind``; results in the order of ``specs``.

    ``workers == 1`` runs here; more spawn that many processes (each loads the policy once:
    by name/path, or by unpickling the object; an unpicklable object raises ``ValueError``).
    Results do not depend on ``workers``. ``progress`` shows a tqdm bar on stderr.
    ``engine="ray"`` runs them as Ray tasks instead (see :func:`_run_ray`; ``ray_address`` joins a cluster),
    with the same results.

    Workers are *spawned* (not forked: torch and MuJoCo state stay out of the children), so a
    plain script that calls this with ``workers > 1`` must do so under
    ``if __name__ == "__main__":``; the CLI and notebooks need nothing.
    """
    from tqdm.auto import tqdm

    if kind not in PROTOCOLS:
        raise ValueError(f"unknown protocol {kind!r}; expected one of {', '.join(PROTOCOLS)}")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")
    workers = min(_check_workers(workers), max(1, len(specs)))
    results: list[dict[str, Any] | None] = [None] * len(specs)
    bar = tqdm(total=len(specs), desc=desc or kind, unit="trial", disable=not progress, leave=False)
    try:
        if engine == "local" and workers == 1:
            pol = _resolve(policy)
            envs = _EnvCache()
            try:
                for i, spec in enumerate(specs):
                    results[i] = _trial(kind, pol, envs.get(kind), spec)
                    bar.update(1)
            finally:
                envs.close()
        else:
            if isinstance(policy, (str, os.PathLike)):
                payload: tuple[str, Any] = ("spec", os.fspath(policy))
            else:
                try:
                    payload = ("pickle", pickle.dumps(_resolve(policy)))
                except Exception as exc:
                    raise ValueError(
                        f"the policy object cannot be sent to worker processes ({exc}); pass its name or path"
                    ) from None
            tasks = [(i, kind, spec) for i, spec in enumerate(specs)]
            done = _run_pool(payload, tasks, workers) if engine == "local" else _run_ray(payload, tasks, workers,
                                                                                         ray_address)
            for i, res in done:
                results[i] = res
                bar.update(1)
    finally:
        bar.close()
    return [r for r in results if r is not None]


Task = tuple[int, str, dict[str, Any]]


def _ray_chunk(payload: tuple[str, Any], tasks: Sequence[Task]) -> list[tuple[int, dict[str, Any]]]:
    """One Ray task: load the policy once, run a chunk of trials (the same code as a pool worker)."""
    _init_worker(payload)
    try:
        return [_worker_trial(t) for t in tasks]
    finally:
        if _W_ENVS is not None:
            _W_ENVS.close()


def _run_ray(payload: tuple[str, Any], tasks: Sequence[Task], workers: int, address: str | None):
    """Yield ``(index, result)`` of ``tasks`` run as Ray tasks of one CPU each, in chunks (4 per worker).

    ``address=None`` starts a local one-node Ray with ``workers`` CPUs (and shuts it down after);
    ``"auto"`` or ``"ray://HEAD:10001"`` joins a running cluster, whose nodes must have this package installed.
    Results are the same as with the process pool: each trial is seeded by its spec.
    """
    from efold_lib.engines import ray_session

    with _single_threaded_children(), ray_session(workers, address) as ray:  # local workers: one BLAS thread
        n_chunks = max(1, min(len(tasks), 4 * int(workers)))
        chunks = [list(tasks[j::n_chunks]) for j in range(n_chunks)]
        remote = ray.remote(num_cpus=1)(_ray_chunk)
        pending = [remote.remote(payload, c) for c in chunks if c]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(ready[0])


def _run_pool(payload: tuple[str, Any], tasks: Sequence[tuple[int, str, dict[str, Any]]], processes: int):
    """Yield ``(index, result)`` of ``tasks`` as ``processes`` spawned workers finish them."""
    ctx = multiprocessing.get_context("spawn")
    with _single_threaded_children(), ctx.Pool(processes, initializer=_init_worker, initargs=(payload,)) as pool:
        yield from pool.imap_unordered(_worker_trial, tasks, chunksize=1)


# --------------------------------------------------------------------------- sinusoid protocol (Table II)
TRACKING_KEYS: tuple[str, ...] = ("mse", "latency_steps", "latency_s", "saturation_pct", "energy_per_100_steps")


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
        return json_safe({"protocol": "sinusoid", "policy": self.policy, "trials": self.trials, "steps": self.steps,
                          "seed": self.seed, "workers": self.workers, "wall_s": round(self.wall_s, 2),
                          "conditions": [asdict(c) for c in self.conditions]})


def _summarise_sinusoid(alpha: float, omega: float, rows: list[dict[str, Any]], steps: int) -> SinusoidCondition:
    done = [r for r in rows if not r["dropped"] and not r["diverged"] and r["steps"] == steps]
    best = min(done, key=lambda r: (r["mse"] if r["mse"] is not None else math.inf), default=None)
    return SinusoidCondition(
        alpha=float(alpha), omega=float(omega), trials=len(rows), completed=len(done),
        drops=metrics.count_drops([r["dropped"] for r in rows]), diverged=sum(bool(r["diverged"]) for r in rows),
        **{k: _stat(r[k] for r in done) for k in TRACKING_KEYS},
        best_seed=None if best is None else int(best["seed"]), per_trial=rows,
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
    n = _check_trials(trials)
    t0 = time.perf_counter()
    specs = [{"alpha": float(a), "omega": float(w), "seed": int(seed) + i, "steps": int(steps)}
             for a, w in conditions for i in range(n)]
    rows = run_trials(policy, "sinusoid", specs, workers=workers, engine=engine, ray_address=ray_address,
                      progress=progress,
                      desc=f"sinusoid {policy_label(policy)}")
    conds = [_summarise_sinusoid(a, w, rows[j * n:(j + 1) * n], int(steps)) for j, (a, w) in enumerate(conditions)]
    return SinusoidResult(conditions=conds, trials=n, steps=int(steps), seed=int(seed), workers=int(workers),
                          wall_s=time.perf_counter() - t0, policy=policy_label(policy))


# --------------------------------------------------------------------------- step protocol (Table III)
STEP_KEYS: tuple[str, ...] = ("tp_steps", "tst_steps", "overshoot_pct", "ess_pct")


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
    """The paper's step test: goal 0 until ``onset``, then ``target`` rad; ``trials`` seeded trials of ``steps`` steps."""
    n = _check_trials(trials)
    t0 = time.perf_counter()
    specs = [{"seed": int(seed) + i, "steps": int(steps), "onset": int(onset), "target": float(target)} for i in range(n)]
    rows = run_trials(policy, "step", specs, workers=workers, engine=engine, ray_address=ray_address,
                      progress=progress, desc=f"step {policy_label(policy)}")
    done = [r for r in rows if not r["dropped"] and not r["diverged"] and r["steps"] == steps]
    settled = [r for r in rows if r["settled"]]
    best = min(settled, key=lambda r: (r["tst_steps"], abs(r["overshoot_pct"])), default=None)
    return StepResult(
        trials=n, completed=len(done), drops=metrics.count_drops([r["dropped"] for r in rows]),
        diverged=sum(bool(r["diverged"]) for r in rows),
        tp_steps=_stat(r["tp_steps"] for r in done), tst_steps=_stat(r["tst_steps"] for r in settled),
        overshoot_pct=_stat(r["overshoot_pct"] for r in done), ess_pct=_stat(r["ess_pct"] for r in done),
        settled_fraction=len(settled) / n, best_seed=None if best is None else int(best["seed"]),
        steps=int(steps), onset=int(onset), target=float(target), seed=int(seed), workers=int(workers),
        wall_s=time.perf_counter() - t0, policy=policy_label(policy), per_trial=rows,
    )


# --------------------------------------------------------------------------- validation / standard as test runs
def _success_json(protocol: str, n: int, errors: np.ndarray, dropped: list[bool], diverged: int, seed: int,
                  workers: int, wall_s: float, policy: str, extra: dict[str, Any]) -> dict[str, Any]:
    err = np.nan_to_num(errors.astype(np.float64), nan=np.inf)
    return json_safe({
        "protocol": protocol, "policy": policy, "trials": n, **extra,
        "success_rate_0.1": float(np.mean(err < 0.1)), "success_rate_0.05": float(np.mean(err < 0.05)),
        "drops": metrics.count_drops(dropped), "diverged": diverged, "seed": seed, "workers": workers,
        "wall_s": round(wall_s, 2), "final_errors": errors.tolist(),
    })


def validation_protocol(
    policy: PolicySpec, trials: int = VALIDATION_TRIALS, seed: int = DEFAULT_SEED, workers: int = 1,
    engine: str = "local", ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """:func:`sequential_validation` as a test run (JSON dict): success over all 3 x ``trials`` goals at 0.1/0.05 rad.

    A goal whose segment was not reached because of a drop counts as a failure.
    """
    n = _check_trials(trials)
    t0 = time.perf_counter()
    rows = run_trials(policy, "validation", [{"seed": int(seed) + i} for i in range(n)], workers=workers,
                      engine=engine, ray_address=ray_address,
                      progress=progress, desc=f"validation {policy_label(policy)}")
    errors = np.array([[np.nan if e is None else e for e in r["final_errors"]] for r in rows], dtype=np.float64)
    return _success_json("validation", n, errors.ravel(), [r["dropped"] for r in rows],
                         sum(r["diverged"] for r in rows), int(seed), int(workers), time.perf_counter() - t0,
                         policy_label(policy), {"n_goals": int(errors.shape[1]), "hold_steps": 100})


def standard_protocol(
    policy: PolicySpec, trials: int = STANDARD_TRIALS, seed: int = DEFAULT_SEED, workers: int = 1,
    engine: str = "local", ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """:func:`standard_episodes` as a test run (JSON dict): final error under 0.1 / 0.05 rad; a drop is a failure."""
    n = _check_trials(trials)
    t0 = time.perf_counter()
    rows = run_trials(policy, "standard", [{"seed": int(seed) + i} for i in range(n)], workers=workers,
                      engine=engine, ray_address=ray_address,
                      progress=progress, desc=f"standard {policy_label(policy)}")
    errors = np.array([np.inf if r["dropped"] or r["final_error"] is None else r["final_error"] for r in rows])
    res = _success_json("standard", n, errors, [r["dropped"] for r in rows], 0, int(seed), int(workers),
                        time.perf_counter() - t0, policy_label(policy), {"steps": 100})
    res["final_errors"] = [r["final_error"] for r in rows]
    return res


def run_protocol(
    policy: PolicySpec, protocol: str, trials: int | None = None, seed: int = DEFAULT_SEED, workers: int = 1,
    engine: str = "local", ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run one protocol (``"sinusoid"``, ``"step"``, ``"validation"``, ``"standard"``) and return its JSON dict.

    ``trials`` defaults to the paper's count (:data:`DEFAULT_TRIALS`).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    n = DEFAULT_TRIALS[protocol] if trials is None else trials
    kw = {"trials": n, "seed": seed, "workers": workers, "engine": engine, "ray_address": ray_address,
          "progress": progress}
    if protocol == "sinusoid":
        return sinusoid_protocol(policy, **kw).to_json()
    if protocol == "step":
        return step_protocol(policy, **kw).to_json()
    if protocol == "validation":
        return validation_protocol(policy, **kw)
    return standard_protocol(policy, **kw)


SELECTION_SEED = 30_000
"""First seed of the selection set of :func:`rank_policies`: apart from training's validation (10_000 ...) and the
test protocols (20_000 ...), so a checkpoint picked on it is still scored on unseen trials by the tables."""


def _trainer_metadata(policy: PolicySpec) -> dict[str, Any]:
    """What the trainer wrote about a policy (epoch, validation, ...): the sidecar's ``metadata``; ``{}`` if none."""
    from efold_lib.policies import load_policy

    pol = load_policy(policy) if isinstance(policy, (str, os.PathLike)) else policy
    meta = getattr(pol, "metadata", {}) or {}
    return meta.get("metadata", meta)  # a shipped policy: the sidecar, whose "metadata" the trainer wrote


def rank_policies(
    candidates: Sequence[PolicySpec], protocol: str = "validation", trials: int = 150, seed: int = SELECTION_SEED,
    workers: int = 1, engine: str = "local", ray_address: str | None = None, progress: bool = True,
) -> list[dict[str, Any]]:
    """Score every candidate on the same ``trials`` of ``protocol`` (``"validation"`` or ``"standard"``) and rank them.

    The use: pick a run's final policy among its kept epochs (``top/epoch_NNNN``, :attr:`TrainConfig.keep_top`) on a
    selection set larger than training's 50 trials and disjoint from the test seeds, instead of trusting the single
    highest training validation, which overstates the policy (the winner's curse). Ranked by success@0.1, then
    success@0.05, then fewer drops. Each row: ``{rank, policy, epoch, training_success_01, success_rate_0.1,
    success_rate_0.05, drops, trials}``; ``epoch`` and ``training_success_01`` come from the sidecar when present.
    """
    if protocol not in ("validation", "standard"):
        raise ValueError(f"rank_policies ranks on validation or standard, got {protocol!r}")
    if not candidates:
        raise ValueError("no candidates to rank")
    rows = []
    for cand in candidates:
        meta = _trainer_metadata(cand)
        res = run_protocol(cand, protocol, trials=trials, seed=seed, workers=workers, engine=engine,
                           ray_address=ray_address, progress=progress)
        rows.append({"policy": policy_label(cand), "epoch": meta.get("epoch"),
                     "training_success_01": (meta.get("validation") or {}).get("success_01"),
                     "success_rate_0.1": res["success_rate_0.1"], "success_rate_0.05": res["success_rate_0.05"],
                     "drops": res["drops"], "trials": res["trials"], "protocol": protocol, "seed": int(seed)})
    rows.sort(key=lambda r: (r["success_rate_0.1"], r["success_rate_0.05"], -r["drops"]), reverse=True)
    for i, r in enumerate(rows, 1):
        r["rank"] = i
    return rows


SCREEN_SEED = 50_000
"""First seed of :func:`screen_policies`: apart from training's validation (10_000), the tables (20_000) and the
selection set (30_000), so a policy that passes the screen is still scored on unseen trials by the tables."""


@dataclass
class ScreenGate:
    """What a candidate must show on the screen to qualify (issue 4's targets, on the screen's own seeds)."""

    beat_reference_mse: bool = True
    """Sinusoid MSE below the reference policy's (measured in the same call, same seeds) in every condition."""
    beat_reference_latency: bool = True
    """Sinusoid |latency| below the reference policy's in every condition."""
    saturation_max_pct: float = 5.0
    """Sinusoid saturation (% of actuator-steps with |a| >= 0.99) at most this in every condition."""
    settle_max_steps: float = 15.0
    """Mean step settling time (steps from the onset) at most this."""
    overshoot_max_pct: float = 2.0
    """Mean |step overshoot| (%) at most this."""
    ess_max_pct: float = 1.0
    """Mean |steady-state error| (%) at most this."""
    max_drops: int = 0
    """Dropped blocks allowed over all screen trials (sinusoid and step)."""


def _screen_row(policy: PolicySpec, sinusoid_trials: int, step_trials: int, seed: int, workers: int,
                progress: bool) -> dict[str, Any]:
    sin = sinusoid_protocol(policy, trials=sinusoid_trials, seed=seed, workers=workers, progress=progress)
    stp = step_protocol(policy, trials=step_trials, seed=seed, workers=workers, progress=progress)
    return {
        "policy": policy_label(policy),
        "sinusoid": [{"alpha": c.alpha, "omega": c.omega, "mse": c.mse["mean"], "latency_steps": c.latency_steps["mean"],
                      "saturation_pct": c.saturation_pct["mean"], "drops": c.drops} for c in sin.conditions],
        "step": {"tst_steps": stp.tst_steps["mean"], "overshoot_pct": stp.overshoot_pct["mean"],
                 "ess_pct": stp.ess_pct["mean"], "settled_fraction": stp.settled_fraction, "drops": stp.drops},
    }


def _screen_failures(row: dict[str, Any], ref: dict[str, Any] | None, gate: ScreenGate) -> list[str]:
    """The gate's conditions ``row`` misses, one short reason each (empty: it qualifies)."""
    out = []
    drops = sum(c["drops"] for c in row["sinusoid"]) + row["step"]["drops"]
    if drops > gate.max_drops:
        out.append(f"{drops} drops")
    for i, c in enumerate(row["sinusoid"]):
        cell = f"({c['alpha']:g}, {c['omega']:g})"
        if c["mse"] is None:
            out.append(f"no completed sinusoid trial at {cell}")
            continue
        if ref is not None:
            r = ref["sinusoid"][i]
            if gate.beat_reference_mse and r["mse"] is not None and not c["mse"] < r["mse"]:
                out.append(f"MSE {c['mse']:.4f} >= reference {r['mse']:.4f} at {cell}")
            if (gate.beat_reference_latency and r["latency_steps"] is not None
                    and not abs(c["latency_steps"]) < abs(r["latency_steps"])):
                out.append(f"|L| {abs(c['latency_steps']):.2f} >= reference {abs(r['latency_steps']):.2f} at {cell}")
        if c["saturation_pct"] > gate.saturation_max_pct:
            out.append(f"saturation {c['saturation_pct']:.2f} % > {gate.saturation_max_pct:g} % at {cell}")
    st = row["step"]
    if st["tst_steps"] is None or st["settled_fraction"] < 1.0:
        out.append(f"settled {st['settled_fraction']:.0%} of step trials")
    elif st["tst_steps"] > gate.settle_max_steps:
        out.append(f"t_st {st['tst_steps']:.1f} > {gate.settle_max_steps:g} steps")
    for name, key, limit in (("|OS|", "overshoot_pct", gate.overshoot_max_pct), ("|e_ss|", "ess_pct", gate.ess_max_pct)):
        value = math.nan if st[key] is None else abs(st[key])
        if not value <= limit:  # a missing value (no completed trial) fails too
            out.append(f"{name} {value:.2f} % > {limit:g} %")
    return out


def screen_policies(
    candidates: Sequence[PolicySpec], reference: PolicySpec | None = "efold-authors", sinusoid_trials: int = 10,
    step_trials: int = 50, seed: int = SCREEN_SEED, gate: ScreenGate | None = None, workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """A pre-declared gate for picking a policy: short sinusoid and step runs on seeds no table uses.

    Every candidate and the ``reference`` (``None``: no comparison) run ``sinusoid_trials`` trials per sinusoid
    condition and ``step_trials`` step trials from ``seed``; a candidate *passes* when it meets every limit of
    ``gate`` (:class:`ScreenGate`). The point is to fix the rule before looking: the tables' seeds (20_000) stay
    unseen, so the tables measure the pick rather than confirm it. Returns ``{"gate", "seed", "reference",
    "candidates": [{policy, epoch, sinusoid: [...], step: {...}, passed, failures}], "passed": [labels]}``.
    """
    if not candidates:
        raise ValueError("no candidates to screen")
    gate = ScreenGate() if gate is None else gate
    _check_trials(sinusoid_trials, "sinusoid_trials")
    _check_trials(step_trials, "step_trials")
    ref = None if reference is None else _screen_row(reference, sinusoid_trials, step_trials, seed, workers, progress)
    rows = []
    for cand in candidates:
        row = _screen_row(cand, sinusoid_trials, step_trials, seed, workers, progress)
        row["epoch"] = _trainer_metadata(cand).get("epoch")
        row["failures"] = _screen_failures(row, ref, gate)
        row["passed"] = not row["failures"]
        rows.append(row)
    return json_safe({"what": "screen: sinusoid and step trials on seeds no table uses, against a gate fixed "
                              "before the run", "gate": asdict(gate), "seed": int(seed),
                      "sinusoid_trials": int(sinusoid_trials), "step_trials": int(step_trials), "reference": ref,
                      "candidates": rows, "passed": [r["policy"] for r in rows if r["passed"]]})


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
        out[p] = run_protocol(policy, p, trials=n, seed=seed, workers=workers, engine=engine, ray_address=ray_address,
                              progress=progress)
    paper = {p: DEFAULT_TRIALS[p] for p in protocols}
    return json_safe({"policy": policy_label(policy), "protocols": out, "trials": counts, "paper_trials": paper,
                      "reduced_trials": any(counts[p] < paper[p] for p in protocols), "seed": seed,
                      "workers": workers, "machine": machine_info(),
                      "wall_s": round(time.perf_counter() - t0, 2)})


def track_goals(
    policy: PolicySpec, goal_values: ArrayLike, initial_angle: float | None = None, seed: int = 0,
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
    pol = _resolve(policy)
    r = rollout(pol, rec, int(vals.size), seed=seed, initial_angle=start)
    out: dict[str, Any] = {"policy": policy_label(policy), "steps": r.steps, "requested_steps": int(vals.size),
                           "initial_angle": start, "seed": seed}
    if r.steps >= 4:
        m = metrics.tracking_metrics(r.angle, r.goal, r.actions)
        out.update({k: _num(m[k]) for k in TRACKING_KEYS})
        out["omega"] = _num(m["omega"])
    else:
        out.update(dict.fromkeys((*TRACKING_KEYS, "omega")))
        if r.steps:
            out["mse"] = _num(metrics.wrapped_mse(r.angle, r.goal))
            out["saturation_pct"] = _num(metrics.saturation_pct(r.actions))
            out["energy_per_100_steps"] = _num(metrics.energy_per_100_steps(r.actions))
    out["dropped"], out["diverged"] = r.dropped, r.diverged
    if trace:
        out.update({"goal": r.goal.tolist(), "angle": r.angle.tolist(), "actions": r.actions.tolist()})
    return json_safe(out), r



# --------------------------------------------------------------------------- results and tables
def write_json(data: Any, out: str | os.PathLike[str]) -> None:
    """Write ``data`` as indented JSON to ``out`` (``"-"``: stdout); parent folders are created."""
    text = json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n"
    if os.fspath(out) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def available_table_policies() -> list[str]:
    """The :data:`TABLE_POLICIES` that :func:`efold_lib.policies.available_policies` knows."""
    from efold_lib.policies import available_policies

    known = set(available_policies())
    return [p for p in TABLE_POLICIES if p in known]


def write_results(
    policies: Sequence[str] | None = None,
    out_dir: str | os.PathLike[str] = RESULTS_DIR,
    trials: int | Mapping[str, int] | None = None,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    protocols: Sequence[str] = PROTOCOLS,
) -> dict[str, Path]:
    """Evaluate each policy on every protocol, write ``OUT/<policy>.json``, then the tables; returns the paths.

    ``policies`` defaults to :func:`available_table_policies`. The JSONs record the trial
    counts used (``trials``, next to the paper's ``paper_trials``), the seed and the machine.
    """
    names = list(policies) if policies is not None else available_table_policies()
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    for name in names:
        res = evaluate_policy(name, protocols=protocols, trials=trials, seed=seed, workers=workers, engine=engine,
                              ray_address=ray_address, progress=progress)
        path = out / f"{_safe_name(name)}.json"
        write_json(res, path)
        paths[name] = path
    paths["tables"] = write_tables(out, policies=names)
    return paths


def _safe_name(name: str) -> str:
    stem = Path(name).name if ("/" in name or os.sep in name) else name
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem) or "policy"


def load_results(results_dir: str | os.PathLike[str] = RESULTS_DIR,
                 policies: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """The per-policy result JSONs in ``results_dir`` (written by :func:`write_results`), keyed by policy name.

    ``policies`` picks and orders them (missing ones are skipped); by default every
    ``*.json`` except ``tables.json``, in :data:`TABLE_POLICIES` order first.
    """
    d = Path(results_dir)
    found: dict[str, dict[str, Any]] = {}
    for path in sorted(d.glob("*.json")) if d.is_dir() else []:
        if path.name == "tables.json":
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable result JSON ({exc})") from None
        if isinstance(data, dict) and "protocols" in data:
            found[str(data.get("policy", path.stem))] = data
    if policies is not None:
        return {p: found[p] for p in policies if p in found}
    order = [p for p in TABLE_POLICIES if p in found] + sorted(p for p in found if p not in TABLE_POLICIES)
    return {p: found[p] for p in order}


def _fmt(stat: Any, digits: int, paper: bool = False) -> str:
    if paper:
        return "see paper" if stat is None else f"{stat:.{digits}f}"
    if not isinstance(stat, Mapping) or stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def table_rows(results: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Tables II, III and the success table as plain data (``{"table2": ..., "table3": ..., "success": ...}``)."""
    t2: list[dict[str, Any]] = []
    for a, w in SINUSOID_CONDITIONS:
        for src in ("dense", "sparse"):
            paper = PAPER_TABLE_II.get(src, {}).get((a, w), {})
            label = f"paper ({src}, as quoted in issue 4)" if paper else f"paper ({src})"
            t2.append({"alpha": a, "omega": w, "source": label, "mse": paper.get("mse"),
                       "latency_steps": paper.get("latency_steps"), "paper": True})
        for name, res in results.items():
            sin = res.get("protocols", {}).get("sinusoid")
            if not sin:
                continue
            c = next((c for c in sin["conditions"] if math.isclose(c["alpha"], a) and math.isclose(c["omega"], w)), None)
            if c is None:
                continue
            t2.append({"alpha": a, "omega": w, "source": name, "paper": False, "trials": c["trials"],
                       "drops": c["drops"], **{k: c[k] for k in TRACKING_KEYS}})
    t3: list[dict[str, Any]] = []
    for src in ("dense", "sparse"):
        paper = PAPER_TABLE_III.get(src, {})
        t3.append({"source": f"paper ({src})", "paper": True, **{k: paper.get(k) for k in STEP_KEYS}})
    for name, res in results.items():
        st = res.get("protocols", {}).get("step")
        if st:
            t3.append({"source": name, "paper": False, "trials": st["trials"], "drops": st["drops"],
                       "settled_fraction": st["settled_fraction"], **{k: st[k] for k in STEP_KEYS}})
    succ: list[dict[str, Any]] = []
    for name, res in results.items():
        row: dict[str, Any] = {"source": name}
        for p in ("validation", "standard"):
            r = res.get("protocols", {}).get(p)
            if r:
                row[p] = {k: r[k] for k in ("trials", "success_rate_0.1", "success_rate_0.05", "drops")}
        succ.append(row)
    return {"table2": t2, "table3": t3, "success": succ}


def format_tables(results: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown Tables II (sinusoid) and III (step) and the success rates; paper cells say "see paper" when unset."""
    rows = table_rows(results)
    lines = ["## Table II: sinusoidal goal G = α·sin(ω·t), 400 steps, block from 0 rad", "",
             "Mean ± std over the completed trials. MSE: wrapped, rad². L: latency at the goal's dominant "
             "frequency, steps (negative = lag; × 0.04 s). Saturation: % of commands with |a| ≥ 0.99. "
             "Energy: Σ|a| per 100 steps.", "",
             "| α (rad) | ω (rad/step) | source | trials | MSE (rad²) | L (steps) | L (s) | saturation (%) "
             "| energy / 100 steps | drops |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows["table2"]:
        if r["paper"]:
            lines.append(f"| {r['alpha']:g} | {r['omega']:g} | {r['source']} | | {_fmt(r['mse'], 3, True)} | "
                         f"{_fmt(r['latency_steps'], 2, True)} | | | | |")
        else:
            lines.append(f"| {r['alpha']:g} | {r['omega']:g} | {r['source']} | {r['trials']} | {_fmt(r['mse'], 4)} | "
                         f"{_fmt(r['latency_steps'], 2)} | {_fmt(r['latency_s'], 3)} | "
                         f"{_fmt(r['saturation_pct'], 2)} | {_fmt(r['energy_per_100_steps'], 0)} | {r['drops']} |")
    lines += ["", "## Table III: step goal 0 → 1 rad at step 50, 300 steps", "",
              "t_p and t_st in steps counted from the step onset (the paper seems to count t_p from step 0). "
              "t_st: stays within 5 % of the goal, over the settled trials. OS = (φ_peak − 1) × 100 %; "
              "e_ss = (mean φ of the last 20 steps − 1) × 100 %.", "",
              "| source | trials | t_p (steps) | t_st (steps) | OS (%) | e_ss (%) | settled | drops |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows["table3"]:
        if r["paper"]:
            lines.append(f"| {r['source']} | | {_fmt(r['tp_steps'], 1, True)} | {_fmt(r['tst_steps'], 1, True)} | "
                         f"{_fmt(r['overshoot_pct'], 2, True)} | {_fmt(r['ess_pct'], 2, True)} | | |")
        else:
            lines.append(f"| {r['source']} | {r['trials']} | {_fmt(r['tp_steps'], 1)} | {_fmt(r['tst_steps'], 1)} | "
                         f"{_fmt(r['overshoot_pct'], 2)} | {_fmt(r['ess_pct'], 2)} | "
                         f"{r['settled_fraction']:.2f} | {r['drops']} |")
    lines += ["", "## Success rates (validation: 3 sequential goals held 100 steps; standard: one goal, 100 steps)", "",
              "| source | validation trials | @0.1 rad | @0.05 rad | drops | standard episodes | @0.1 rad | "
              "@0.05 rad | drops |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows["success"]:
        cells = [r["source"]]
        for p in ("validation", "standard"):
            v = r.get(p)
            cells += ([str(v["trials"]), f"{v['success_rate_0.1']:.2f}", f"{v['success_rate_0.05']:.2f}",
                       str(v["drops"])] if v else ["n/a"] * 4)
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", PAPER_SOURCE_NOTE, ""]
    info = []
    for name, res in results.items():
        m = res.get("machine", {})
        counts, paper = res.get("trials") or {}, res.get("paper_trials") or {}
        used = ", ".join(f"{p} {n}" + (" per condition" if p == "sinusoid" else "")
                         + (f" (paper {paper[p]})" if paper.get(p) not in (None, n) else "")
                         for p, n in counts.items())
        info.append(f"* {name}: trials {used}{' -- reduced counts' if res.get('reduced_trials') else ''}; "
                    f"seed {res.get('seed')}, workers {res.get('workers')}, {res.get('wall_s')} s on "
                    f"{m.get('cpu_count')} CPUs ({m.get('platform')}), {m.get('utc')}")
    if info:
        lines += ["Measured here:", "", *info, ""]
    return "\n".join(lines)


def write_tables(results_dir: str | os.PathLike[str] = RESULTS_DIR, policies: Sequence[str] | None = None) -> Path:
    """Render the result JSONs in ``results_dir`` into ``tables.md`` (and ``tables.json``); returns the markdown path."""
    d = Path(results_dir)
    results = load_results(d, policies)
    d.mkdir(parents=True, exist_ok=True)
    md = d / "tables.md"
    md.write_text("# Tables II and III, measured here\n\n" + format_tables(results), encoding="utf-8")
    write_json({"policies": list(results), **table_rows(results)}, d / "tables.json")
    return md


# --------------------------------------------------------------------------- CLI
def _int_arg(text: str | None, name: str, minimum: int) -> int | None:
    from efold_lib.cli import CliError

    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise CliError(f"{name} must be an integer >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise CliError(f"{name} must be an integer >= {minimum}, got {text!r}")
    return value


def _float_arg(text: str | None, name: str) -> float | None:
    from efold_lib.cli import CliError

    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise CliError(f"{name} must be a finite number, got {text!r}")
    return value


def _load_policy_cli(spec: str) -> Any:
    from efold_lib.cli import CliError
    from efold_lib.policies import load_policy

    try:
        return load_policy(spec)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc).splitlines()[0] if str(exc) else f"cannot load policy {spec!r}") from None


def _write_json_cli(data: Any, out: str) -> None:
    from efold_lib.cli import CliError

    try:
        write_json(data, out)
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc.strerror or exc}") from None


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError

    if args.rank:
        return _cmd_rank(args)
    if args.screen:
        return _cmd_screen(args)
    if args.reference is not None:
        raise CliError("--reference goes with --screen")
    protocol = args.protocol or "all"
    if protocol not in (*PROTOCOLS, "all"):
        raise CliError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}, all")
    trials = _int_arg(args.trials, "--trials", 1)
    seed = _int_arg(args.seed, "--seed", 0) if args.seed is not None else DEFAULT_SEED
    workers = _int_arg(args.workers, "--workers", 1)
    _load_policy_cli(args.policy)  # a bad name or path fails here, before any worker starts
    progress = not args.no_progress
    if protocol == "all":
        data = evaluate_policy(args.policy, trials=trials, seed=seed, workers=workers, engine=args.engine,
                               ray_address=args.ray_address, progress=progress)
    else:
        data = run_protocol(args.policy, protocol, trials=trials, seed=seed, workers=workers, engine=args.engine,
                            ray_address=args.ray_address, progress=progress)
        data["trials_paper"] = DEFAULT_TRIALS[protocol]
        data["machine"] = machine_info()
    _write_json_cli(data, args.json)
    return 0


def _cmd_rank(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError

    protocol = args.protocol or "validation"
    if protocol not in ("validation", "standard"):
        raise CliError(f"--rank ranks on validation or standard, got {protocol!r}")
    trials = _int_arg(args.trials, "--trials", 1) if args.trials is not None else 150
    seed = _int_arg(args.seed, "--seed", 0) if args.seed is not None else SELECTION_SEED
    workers = _int_arg(args.workers, "--workers", 1)
    for spec in args.rank:
        _load_policy_cli(spec)  # every candidate loads before the first trial runs
    ranking = rank_policies(args.rank, protocol=protocol, trials=trials, seed=seed, workers=workers,
                            engine=args.engine, ray_address=args.ray_address, progress=not args.no_progress)
    _write_json_cli({"ranking": ranking, "machine": machine_info()}, args.json)
    return 0


def _cmd_screen(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError

    if args.protocol is not None or args.trials is not None:
        raise CliError("--screen runs its own sinusoid and step trials; use --sinusoid-trials / --step-trials")
    seed = _int_arg(args.seed, "--seed", 0) if args.seed is not None else SCREEN_SEED
    workers = _int_arg(args.workers, "--workers", 1)
    sin_n = _int_arg(args.sinusoid_trials, "--sinusoid-trials", 1)
    step_n = _int_arg(args.step_trials, "--step-trials", 1)
    reference = None if args.reference in ("none", "") else (args.reference or "efold-authors")
    for spec in [*args.screen, *([reference] if reference else [])]:
        _load_policy_cli(spec)
    data = screen_policies(args.screen, reference=reference, sinusoid_trials=sin_n, step_trials=step_n, seed=seed,
                           workers=workers, progress=not args.no_progress)
    data["machine"] = machine_info()
    _write_json_cli(data, args.json)
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError
    from efold_lib.goals import load_csv

    files = [f for f in (args.goals_file, args.goals) if f is not None]
    if not files:
        raise CliError("track needs a goal CSV (GOALS.csv or --goals FILE)")
    if len(files) == 2 and files[0] != files[1]:
        raise CliError("give the goal CSV once (either GOALS.csv or --goals)")
    path = files[0]
    try:
        rec = load_csv(path)
    except OSError as exc:
        raise CliError(f"cannot read goals {path}: {exc.strerror or exc}".splitlines()[0]) from None
    except ValueError as exc:  # load_csv's messages name the file and the line
        raise CliError((str(exc) or f"cannot read goals {path}").splitlines()[0]) from None
    initial = _float_arg(args.initial_angle, "--initial-angle")
    seed = _int_arg(args.seed, "--seed", 0)
    policy = _load_policy_cli(args.policy)
    data, r = track_goals(policy, rec.samples, initial_angle=initial, seed=seed, trace=args.trace)
    data["policy"] = args.policy
    data["goals_file"] = str(path)
    if args.plot:
        from efold_lib import plots

        ax = plots.plot_tracking(r, title=f"{args.policy} on {Path(path).name}")
        try:
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
            ax.figure.savefig(args.plot, dpi=120, bbox_inches="tight")
        except (OSError, ValueError) as exc:
            raise CliError(f"cannot write plot {args.plot}: {exc}".splitlines()[0]) from None
        finally:
            import matplotlib.pyplot as plt

            plt.close(ax.figure)
        data["plot"] = str(args.plot)
    _write_json_cli(data, args.json)
    return 0


def _cmd_tables(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError

    out = Path(args.out)
    if args.from_json:
        try:
            path = write_tables(out, policies=args.policies)
        except (ValueError, OSError) as exc:
            raise CliError(str(exc).splitlines()[0]) from None
        print(path)
        return 0
    names = args.policies or available_table_policies()
    for name in names:
        _load_policy_cli(name)
    trials = _int_arg(args.trials, "--trials", 1)
    seed = _int_arg(args.seed, "--seed", 0)
    workers = _int_arg(args.workers, "--workers", 1)
    paths = write_results(names, out, trials=trials, seed=seed, workers=workers, engine=args.engine,
                          ray_address=args.ray_address, progress=not args.no_progress)
    for p in paths.values():
        print(p)
    return 0


def _engine_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--engine", choices=list(ENGINES), default="local",
                   help="spawned process pool (default) or Ray tasks (pip install ray; see README 'Scaling out')")
    p.add_argument("--ray-address", default=None,
                   help="with --engine ray: join this cluster ('auto', 'ray://HEAD:10001'); default: local Ray")


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``evaluate``, ``track`` and ``tables`` to ``python -m efold_lib`` (called by :mod:`efold_lib.cli`)."""
    p = sub.add_parser("evaluate", help="run a test protocol (sinusoid, step, validation, standard, all) -> JSON")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="policy name (efold-authors, dense, ...) or path")
    who.add_argument("--rank", nargs="+", metavar="POLICY",
                     help="rank several policies (e.g. a run's top/epoch_* folders) on one selection set of "
                          f"validation (default) or standard trials; default seed {SELECTION_SEED}, 150 trials")
    who.add_argument("--screen", nargs="+", metavar="POLICY",
                     help="screen several policies against the targets' gate (sinusoid and step trials, seed "
                          f"{SCREEN_SEED} by default, MSE and |latency| against --reference); see screen_policies")
    p.add_argument("--reference", default=None,
                   help="with --screen: the policy to beat (default efold-authors; 'none': no comparison)")
    p.add_argument("--sinusoid-trials", default="10", help="with --screen: trials per sinusoid condition (default 10)")
    p.add_argument("--step-trials", default="50", help="with --screen: step trials (default 50)")
    p.add_argument("--protocol", default=None,
                   help="sinusoid | step | validation | standard | all (default all; with --rank: validation)")
    p.add_argument("--trials", default=None,
                   help="trials (per sinusoid condition); default the paper's: sinusoid 50, step 200, "
                        "validation 50, standard 100")
    p.add_argument("--seed", default=None, help=f"first environment seed (default {DEFAULT_SEED})")
    p.add_argument("--workers", default="1", help="worker processes (default 1)")
    _engine_args(p)
    p.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)

    t = sub.add_parser("track", help="track a goal CSV (one goal angle in rad per 0.04 s step) -> metrics JSON")
    t.add_argument("goals_file", nargs="?", default=None, metavar="GOALS.csv", help="goal CSV (see goals.load_csv)")
    t.add_argument("--goals", default=None, metavar="FILE", help="goal CSV (same as the positional argument)")
    t.add_argument("--policy", required=True, help="policy name or path")
    t.add_argument("--initial-angle", default=None, help="initial block angle in rad (default: the first goal)")
    t.add_argument("--seed", default="0", help="environment seed (default 0)")
    t.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    t.add_argument("--plot", default=None, metavar="OUT.png", help="also save a goal/angle plot")
    t.add_argument("--trace", action="store_true", help="include the per-step goal, angle and actions")
    t.set_defaults(func=_cmd_track)

    b = sub.add_parser("tables", help="evaluate the table policies on every protocol; write data/results/*.json and tables.md")
    b.add_argument("--policies", nargs="+", default=None, help="default: efold-authors dense sparse best (those present)")
    b.add_argument("--out", default=str(RESULTS_DIR), help="results folder (default data/results)")
    b.add_argument("--trials", default=None, help="one trial count for every protocol (default: the paper's)")
    b.add_argument("--seed", default=str(DEFAULT_SEED))
    b.add_argument("--workers", default="1")
    _engine_args(b)
    b.add_argument("--from-json", action="store_true", help="only re-render tables.md from the JSONs in --out")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_cmd_tables)
