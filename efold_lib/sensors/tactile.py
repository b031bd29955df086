"""Tactile end effects (the paper's Table I, third category): touch readings of the Shadow hand.

gymnasium-robotics' ``HandManipulateBlockRotateZ_ContinuousTouchSensors-v1`` is the block task with 92
MuJoCo touch sensors on the palm and the finger segments (appended to the observation: 61 + 92 = 153).
A MuJoCo touch sensor reports the sum of the normal contact forces inside its zone, in newtons. Here they
are grouped per finger (palm, fore ``ff``, middle ``mf``, ring ``rf``, little ``lf``, thumb ``th``) into
"which fingers touch the block, and how hard". The EFOLD policies use the rotation only; this is an
end-effect *feature* one could condition on.
"""

from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "TOUCH_ENV_ID",
    "TOUCH_GROUPS",
    "TouchReading",
    "make_touch_env",
    "touch_sensor_names",
    "touch_reading",
    "touch_rollout",
]

TOUCH_ENV_ID = "HandManipulateBlockRotateZ_ContinuousTouchSensors-v1"
TOUCH_GROUPS = ("palm", "ff", "mf", "rf", "lf", "th")
"""Touch groups: palm, fore, middle, ring and little finger, thumb."""

_GROUP_RE = re.compile(r"^robot0:TS_(palm|ff|mf|rf|lf|th)")


def make_touch_env(**kwargs: Any):
    """``gymnasium.make(TOUCH_ENV_ID, **kwargs)`` (touch values as raw sensordata, newtons)."""
    import gymnasium

    with contextlib.redirect_stderr(io.StringIO()):  # gymnasium_robotics prints an unrelated notice on import
        import gymnasium_robotics
    gymnasium.register_envs(gymnasium_robotics)
    kwargs.setdefault("touch_get_obs", "sensordata")
    return gymnasium.make(TOUCH_ENV_ID, **kwargs)


def touch_sensor_names(env: Any) -> list[str]:
    """Names of the touch sensors in observation order (``observation[61:]``)."""
    import mujoco

    u = env.unwrapped
    return [mujoco.mj_id2name(u.model, mujoco.mjtObj.mjOBJ_SENSOR, int(i)) for i in u._touch_sensor_id]


@dataclass(frozen=True)
class TouchReading:
    """Touch per group: ``force`` (N, summed over the group's sensors), ``touching`` (force > threshold),
    and ``raw`` (N, all sensors in observation order)."""

    force: dict[str, float]
    touching: dict[str, bool]
    raw: np.ndarray

    @property
    def fingers_touching(self) -> list[str]:
        return [g for g in TOUCH_GROUPS if self.touching[g]]


def touch_reading(env: Any, threshold_n: float = 0.01) -> TouchReading:
    """The current touch state of a touch-sensor env (see :func:`make_touch_env`)."""
    u = env.unwrapped
    raw = np.asarray(u.data.sensordata[u._touch_sensor_id], dtype=np.float64).copy()
    raw = np.where(np.isfinite(raw), raw, 0.0)
    names = touch_sensor_names(env)
    force = {g: 0.0 for g in TOUCH_GROUPS}
    for name, f in zip(names, raw):
        m = _GROUP_RE.match(name)
        if m:
            force[m.group(1)] += float(f)
    return TouchReading(force, {g: force[g] > threshold_n for g in TOUCH_GROUPS}, raw)


def touch_rollout(policy: Any = None, n_steps: int = 50, seed: int = 0, threshold_n: float = 0.01) -> dict[str, Any]:
    """Run the touch-sensor block task for ``n_steps`` and record the touch per group.

    ``policy``: anything with ``act(obs) -> action`` for the 61-d observation of the plain task (e.g.
    ``load_policy("efold-authors")``; it gets the observation without the touch values), or ``None`` for
    seeded random actions. Returns ``{"force": (n_steps, 6) N, "touching": (n_steps, 6) bool, "groups",
    "yaw": (n_steps,) rad, the block's z angle}``.
    """
    from efold_lib.env import quat_yaw

    env = make_touch_env(max_episode_steps=max(1, int(n_steps)))
    rng = np.random.default_rng(seed)
    try:
        obs, _ = env.reset(seed=seed)
        force = np.zeros((n_steps, len(TOUCH_GROUPS)))
        touching = np.zeros((n_steps, len(TOUCH_GROUPS)), dtype=bool)
        yaw = np.zeros(n_steps)
        for k in range(n_steps):
            if policy is None:
                action = rng.uniform(-1.0, 1.0, size=env.action_space.shape)
            else:
                action = policy.act(
                    {
                        "observation": obs["observation"][:61],
                        "achieved_goal": obs["achieved_goal"],
                        "desired_goal": obs["desired_goal"],
                    }
                )
            obs, _, terminated, truncated, _ = env.step(action)
            r = touch_reading(env, threshold_n)
            force[k] = [r.force[g] for g in TOUCH_GROUPS]
            touching[k] = [r.touching[g] for g in TOUCH_GROUPS]
            yaw[k] = float(quat_yaw(obs["achieved_goal"][3:7]))
            if terminated or truncated:
                force, touching, yaw = force[: k + 1], touching[: k + 1], yaw[: k + 1]
                break
    finally:
        env.close()
    return {"force": force, "touching": touching, "groups": TOUCH_GROUPS, "yaw": yaw}
