"""Episodes of a policy on the environment: one recorded rollout, and training's two validation protocols.

* :func:`rollout` -- run a policy while a goal source drives the goal; a :class:`Rollout` records every
  step (goal, block angle, rotation error, actions, rewards) and whether the block dropped.
* :func:`sequential_validation` -- the paper's validation: ``n_trials`` seeded trials, each with a random
  initial block pose and ``n_goals`` sequential goals drawn uniformly in (-pi, pi), each held
  ``hold_steps`` steps; a goal counts as achieved when the rotation error at the end of its segment is
  under the threshold (recorded at :data:`~efold_lib.common.SUCCESS_THRESHOLDS`, 0.1 and 0.05 rad).
* :func:`standard_episodes` -- upstream's standard RotateZ task: one random goal held for 100 steps,
  success when the final rotation error is under 0.1 rad (the authors' released actor scores 0.81 on
  100 seeded episodes here).

Trial ``i`` uses the environment seed ``seed + i``. Training (:mod:`efold_lib.train`) calls the two
validations; the test protocols (:mod:`efold_lib.evaluation.protocols`) run them as trials.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from efold_lib.common import DT, SUCCESS_THRESHOLDS, VALIDATION_SEED
from efold_lib.env import EfoldBlockEnv, make_env
from efold_lib.goals import validation_goals

LOOSE_RAD, TIGHT_RAD = SUCCESS_THRESHOLDS
"""The two success thresholds (rad): upstream's 0.1 and the dense reward's 0.05."""

__all__ = ["Rollout", "StandardResult", "ValidationResult", "rollout", "sequential_validation", "standard_episodes"]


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


def _start_episode(policy: Any) -> None:
    """Tell a policy with a per-episode state (``start_episode()``, e.g. a self-tuning lead) that an episode began."""
    start = getattr(policy, "start_episode", None)
    if callable(start):
        start()


def sequential_validation(
    policy: Any,
    n_trials: int = 50,
    seed: int = VALIDATION_SEED,
    n_goals: int = 3,
    hold_steps: int = 100,
    reward: str = "sparse",
    env: EfoldBlockEnv | None = None,
) -> ValidationResult:
    """The paper's validation protocol (see module docstring); trial ``i`` uses seed ``seed + i``."""
    own = env is None
    env = env or make_env(reward=reward, max_steps=n_goals * hold_steps, goal_rate=True)
    errors = np.full((n_trials, n_goals), np.nan)
    drops = diverged = steps = 0
    try:
        for i in range(n_trials):
            goals = validation_goals(np.random.default_rng(seed + i), n_goals=n_goals, hold_steps=hold_steps)
            obs, _ = env.reset(seed=seed + i, options={"goal_source": goals})
            _start_episode(policy)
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
    achieved = {th: float(np.mean(np.nan_to_num(errors, nan=np.inf) < th)) for th in SUCCESS_THRESHOLDS}
    return ValidationResult(
        success_01=achieved[LOOSE_RAD],
        success_005=achieved[TIGHT_RAD],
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
    env = env or make_env(reward="sparse", max_steps=max_steps, goal_rate=True)
    successes = drops = steps = 0
    finals: list[float] = []
    dropped: list[bool] = []
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            _start_episode(policy)
            info: dict[str, Any] = {}
            for _ in range(max_steps):
                obs, _, terminated, truncated, info = env.step(_act(policy, obs))
                steps += 1
                if terminated or truncated:
                    break
            drops += bool(info.get("dropped", False))
            successes += (not info.get("dropped", False)) and info["rotation_error"] < LOOSE_RAD
            finals.append(float(info.get("rotation_error", np.nan)))
            dropped.append(bool(info.get("dropped", False)))
    finally:
        if own:
            env.close()
    ok = ~np.asarray(dropped, dtype=bool)
    err = np.nan_to_num(np.asarray(finals, dtype=np.float64), nan=np.inf)
    return StandardResult(
        success=successes / n_episodes,
        drops=drops,
        n_episodes=n_episodes,
        env_steps=steps,
        success_005=float(np.mean(ok & (err < TIGHT_RAD))) if n_episodes else float("nan"),
        final_errors=finals,
        dropped=dropped,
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
    env = env or make_env(reward=reward, max_steps=None, goal_rate=True)
    rec: dict[str, list[Any]] = {k: [] for k in ("goal", "angle", "rotation_error", "actions", "rewards")}
    frames: list[np.ndarray] = []
    info: dict[str, Any] = {}
    try:
        obs, info = env.reset(seed=seed, options={"goal_source": goal_source, "initial_angle": initial_angle})
        reset_angle = float(info["angle"])
        _start_episode(policy)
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
        goal=np.asarray(rec["goal"]),
        angle=np.asarray(rec["angle"]),
        rotation_error=np.asarray(rec["rotation_error"]),
        actions=np.asarray(rec["actions"]).reshape(-1, 20),
        rewards=np.asarray(rec["rewards"]),
        dropped=bool(info.get("dropped", False)),
        diverged=bool(info.get("diverged", False)),
        frames=frames,
        reset_angle=reset_angle,
    )
