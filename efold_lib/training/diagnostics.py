"""How much of a policy's discounted return the critic's target clip cuts (``TrainConfig.target_clip``).

The public HER recipe clips the critic's TD target to ``[-1/(1-gamma), 0]``: every return of a sparse reward in
``[-1, 0]`` fits, but the paper's dense reward ``-d + r_b`` (``d`` up to pi rad, ``r_b = 1`` under 0.05 rad) has
returns outside it. Returns above 0 (a goal tracked within 0.05 rad for a while) are cut to 0, and returns below
``-1/(1-gamma)`` (about 1 rad of error sustained) are cut to the same floor, so the critic cannot tell those states
apart. :func:`return_clip_shares` measures both shares on the policy's own episodes of the training goals.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from efold_lib.env import make_env
from efold_lib.goals import HumanLike


def return_clip_shares(
    policy: Any,
    reward: str = "dense",
    episodes: int = 40,
    steps: int = 100,
    gamma: float = 0.98,
    max_speed: float = 2.0,
    seed: int = 0,
) -> dict[str, float]:
    """Roll ``policy`` on ``episodes`` human-like goal episodes of ``steps`` steps (the paper's training goals, at
    ``max_speed`` rad/s; the block is not stopped by a drop, as in training) and return, over all steps, the share
    of discounted returns ``G_t = sum_k gamma^k r_{t+k}`` (to the episode's end, no bootstrap) above the recipe
    clip's 0 and below its ``-1/(1-gamma)``, with the mean reward, the mean return and the share of steps paid a
    bonus (reward above 0). A truncated return is the least negative the true one can be, so the share below the
    floor is a lower bound."""
    if episodes < 1 or steps < 1 or not 0.0 < gamma < 1.0:
        raise ValueError(f"need episodes >= 1, steps >= 1 and 0 < gamma < 1, got {episodes}, {steps}, {gamma}")
    env = make_env(reward, max_steps=steps, terminate_on_drop=False, goal_rate=True)
    rng = np.random.default_rng(seed)
    rewards, returns = [], []
    try:
        for ep in range(int(episodes)):
            goal = HumanLike(int(rng.integers(2**31 - 1)), horizon=steps + 1, max_speed=max_speed)
            obs, _ = env.reset(seed=int(seed) + ep, options={"goal_source": goal})
            r = np.empty(steps)
            for t in range(steps):
                obs, r[t], _, _, _ = env.step(policy.act(obs))
            g = np.empty(steps)
            acc = 0.0
            for t in range(steps - 1, -1, -1):
                acc = r[t] + gamma * acc
                g[t] = acc
            rewards.append(r)
            returns.append(g)
    finally:
        env.close()
    r_all, g_all = np.concatenate(rewards), np.concatenate(returns)
    floor = -1.0 / (1.0 - gamma)
    return {
        "share_above_0": float(np.mean(g_all > 0.0)),
        "share_below_floor": float(np.mean(g_all < floor)),
        "floor": floor,
        "mean_reward": float(r_all.mean()),
        "mean_return": float(g_all.mean()),
        "share_paid_bonus": float(np.mean(r_all > 0.0)),
        "episodes": int(episodes),
        "steps": int(steps),
    }
