"""A progress term for the rewards: pay for turning the block towards the goal while it is outside the success edge.

With ``reward_progress = k > 0`` (:class:`efold_lib.env.EfoldBlockEnv`, ``TrainConfig.reward_progress``; it needs
``goal_rate``, whose achieved goal carries the block's angular velocity about world z) every step's reward gains

    k * clip(sign(e) * omega * dt, -PROGRESS_CAP, +PROGRESS_CAP)     while d >= theta (and, with ``drop_fails``, the
                                                                      block is not dropped),

and 0 otherwise, where

* ``e = wrap(yaw(goal) - yaw(block))`` (rad) is the z error to the goal the reward scores (the led goal with
  ``reward_lead_s``), ``d`` the reward's rotation distance and ``theta`` its success edge;
* ``omega = achieved_goal[7]`` (rad/s) is the block's angular velocity about world z after the step and
  ``dt = 0.04 s`` the control step, so ``sign(e) * omega * dt`` is the rad per step the block turns towards the goal.

It is the rate form of the potential ``Phi = -k * |e|`` outside the edge (``Phi(s') - Phi(s) ~ -k d|e|/dt * dt``,
Ng, Harada and Russell's shaping, without the ``(1 - gamma)`` part): its sum over a swing depends mostly on where
the swing starts and stops, so it does not pay for circling, but it pays for every step of a large swing at once
instead of only at its end, and charges for turning away (an overshoot). The sparse reward of a step outside the edge
stays at most ``-1 + k * PROGRESS_CAP``, so with ``k <= 1 / PROGRESS_CAP`` every reward is at most 0 and the public
HER recipe's critic clip ``[-1/(1-gamma), 0]`` still holds. It reads the achieved and desired goals alone, so HER
scores relabelled goals with it as real ones. 0 (every run before this setting): no term.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from efold_lib.common import DT, check_rate_option
from efold_lib.rotations import quat_yaw, wrap_angle

PROGRESS_CAP: float = 0.5
"""Largest turn (rad per control step) the progress term counts, either way: about twice the block's fastest
sustained turn (0.18-0.21 rad/step on 2 and 3 rad steps), so only a glitch or a throw is cut."""

MAX_REWARD_PROGRESS: float = 1.0 / PROGRESS_CAP
"""Largest ``reward_progress`` (per rad): with it a step outside the edge still scores at most 0."""


def check_reward_progress(value: Any, goal_rate: bool) -> float:
    """``value`` as a progress weight (per rad, in ``[0, MAX_REWARD_PROGRESS]``; it reads the block's rate, so it needs
    ``goal_rate``); else ``ValueError``."""
    needs = "reads the block's rate from the achieved goal"
    return check_rate_option(value, "reward_progress", MAX_REWARD_PROGRESS, "per rad", needs, goal_rate)


def progress_term(
    achieved_goal: np.ndarray,
    goal_quat: np.ndarray,
    distance: Any,
    threshold: float,
    drop_height: float | None,
    weight: float,
) -> np.ndarray | float:
    """The progress term of the module docstring for (batches of) achieved goals ``(..., 8)`` and the goal
    orientations the reward scores ``(..., 4)`` at the reward's rotation distance(s) ``distance`` (rad): it counts
    where ``distance >= threshold`` (the success edge) and, with a ``drop_height`` (the reward's ``drop_fails``), where
    the block's z is at least that (m). A float for one goal, else an array of the batch's shape."""
    ag = np.asarray(achieved_goal, dtype=np.float64)
    if ag.shape[-1] != 8:
        raise ValueError("the progress term reads the block's rate: achieved goals need 8 entries (goal_rate)")
    counts = np.asarray(distance) >= threshold
    if drop_height is not None:
        counts &= ag[..., 2] >= drop_height
    e = wrap_angle(quat_yaw(goal_quat) - quat_yaw(ag[..., 3:7]))
    turn = np.clip(np.sign(e) * ag[..., 7] * DT, -PROGRESS_CAP, PROGRESS_CAP)
    out = np.where(counts, weight * turn, 0.0)
    return float(out) if out.ndim == 0 else out
