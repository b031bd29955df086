"""The progress term (``reward_progress``): each step outside the edge pays for the turn towards the scored goal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import relabelled_samples

from efold_lib.common import MAX_LEAD
from efold_lib.env import make_env
from efold_lib.reward_progress import MAX_REWARD_PROGRESS, PROGRESS_CAP
from efold_lib.rotations import quat_yaw, rotation_distance, turn_about_z, wrap_angle, z_quat


def _goal(angle: float) -> np.ndarray:
    return np.concatenate([[1.0, 0.87, 0.17], z_quat(angle), [0.0]])


def _achieved(angle: float, rate: float, z: float = 0.17) -> np.ndarray:
    return np.concatenate([[1.0, 0.87, z], z_quat(angle), [rate]])


@pytest.mark.parametrize("reward", ["sparse", "dense"])
def test_the_progress_term_pays_for_turning_towards_the_goal_and_charges_for_turning_away(reward):
    k = 1.5
    env = make_env(reward, goal_rate=True, reward_progress=k, drop_fails=True, sparse_threshold=0.05)
    plain = make_env(reward, goal_rate=True, drop_fails=True, sparse_threshold=0.05)
    cases = [  # block angle, block rate (rad/s), goal angle, block z, expected term
        (0.0, 2.0, 1.0, 0.17, k * 2.0 * 0.04),  # towards the goal
        (0.0, -2.0, 1.0, 0.17, -k * 2.0 * 0.04),  # away from it
        (0.0, -2.0, -1.0, 0.17, k * 2.0 * 0.04),  # the goal on the other side
        (3.0, 2.0, -3.0, 0.17, k * 2.0 * 0.04),  # across the +-pi seam the short way is positive
        (0.0, 100.0, 1.0, 0.17, k * PROGRESS_CAP),  # a throw counts at most the cap
        (0.0, 2.0, 0.01, 0.17, 0.0),  # inside the success edge: nothing
        (0.0, 2.0, 1.0, 0.02, 0.0),  # a dropped block earns nothing for spinning on the floor
    ]
    ag = np.array([_achieved(a, w, z) for a, w, _, z, _ in cases])
    dg = np.array([_goal(g) for _, _, g, _, _ in cases])
    want = np.array([c[-1] for c in cases])
    batch = env.compute_reward(ag, dg, None) - plain.compute_reward(ag, dg, None)
    np.testing.assert_allclose(batch, want, atol=1e-12)
    for i in range(len(cases)):  # one goal at a time: the per-step path
        one = env.compute_reward(ag[i], dg[i], None) - plain.compute_reward(ag[i], dg[i], None)
        assert one == pytest.approx(want[i], abs=1e-12)
    if reward == "sparse":
        assert env.reward_range == (-1.0 - k * PROGRESS_CAP, 0.0)
    env.close()
    plain.close()


def test_a_progress_steps_reward_is_compute_reward_of_its_transition_and_the_term_of_its_turn():
    """On a moving goal with random actions: every step's reward is ``compute_reward`` of its transition bit for bit,
    and exceeds the plain reward by the term computed here from the step's info (``z_error``, ``rotation_error``)."""
    k = 1.0
    env = make_env("sparse", goal_rate=True, reward_progress=k, sparse_threshold=0.05, drop_fails=True)
    plain = make_env("sparse", goal_rate=True, sparse_threshold=0.05, drop_fails=True)
    obs, _ = env.reset(seed=5, options={"goal_source": lambda t: 1.2 * math.sin(0.08 * t)})
    rng = np.random.default_rng(1)
    moved = 0
    for _ in range(80):
        nxt, reward, _, _, info = env.step(rng.uniform(-0.6, 0.6, 20))
        assert reward == env.compute_reward(nxt["achieved_goal"], obs["desired_goal"], info)  # bit for bit
        e = -info["z_error"]  # goal minus block, wrapped
        outside = info["rotation_error"] >= 0.05 and not info["dropped"]
        term = k * np.clip(np.sign(e) * nxt["achieved_goal"][7] * 0.04, -0.5, 0.5) if outside else 0.0
        base = plain.compute_reward(nxt["achieved_goal"], obs["desired_goal"], info)
        assert reward - base == pytest.approx(term, abs=1e-9)
        assert reward <= 0.0  # k <= MAX_REWARD_PROGRESS keeps every sparse reward at most 0
        moved += abs(term) > 1e-3
        obs = nxt
    assert moved >= 20
    env.close()
    plain.close()


def test_the_progress_weight_is_checked():
    from efold_lib.train import TrainConfig
    from efold_lib.training.build import reward_kwargs

    for bad in (-0.1, MAX_REWARD_PROGRESS + 0.1, float("nan"), float("inf"), "1", None):
        with pytest.raises(ValueError, match="reward_progress"):
            make_env("sparse", goal_rate=True, reward_progress=bad)
        with pytest.raises(ValueError, match="reward_progress"):
            TrainConfig(goal_rate=True, reward_progress=bad).validate()
    with pytest.raises(ValueError, match="goal_rate"):
        make_env("sparse", reward_progress=1.0)
    with pytest.raises(ValueError, match="goal_rate"):
        TrainConfig(reward_progress=1.0).validate()
    cfg = TrainConfig(goal_rate=True, reward_progress=1.0)
    cfg.validate()
    assert reward_kwargs(cfg)["reward_progress"] == 1.0  # so a resume with another weight re-scores the buffer
    with pytest.raises(ValueError, match="8 entries"):
        from efold_lib.reward_progress import progress_term

        progress_term(np.zeros(7), z_quat(0.0), 1.0, 0.05, None, 1.0)


def test_her_scores_a_relabelled_goal_with_the_progress_term():
    """The recipe's training env scores HER's relabelled goals with the led sparse reward plus the progress term
    towards the led goal, computed here independently from the raw buffer."""
    cfg, goal, ag, rewards, venv = relabelled_samples("efold-anticipate-softlead-progress")
    assert cfg.reward_progress == 1.0 and cfg.reward_lead_s == 0.06 and cfg.goal_rate
    target = turn_about_z(goal[:, 3:7], np.clip(0.06 * goal[:, 7], -MAX_LEAD, MAX_LEAD))
    d = rotation_distance(ag[:, 3:7], target)
    dropped = ag[:, 2] < 0.075
    sparse = np.where(dropped, -1.0, -(d >= cfg.sparse_threshold).astype(float))
    e = wrap_angle(quat_yaw(target) - quat_yaw(ag[:, 3:7]))
    term = np.where((d >= cfg.sparse_threshold) & ~dropped, np.clip(np.sign(e) * ag[:, 7] * 0.04, -0.5, 0.5), 0.0)
    np.testing.assert_allclose(rewards, sparse + term, atol=1e-6)  # float32 in the buffer
    assert np.count_nonzero(np.abs(term) > 1e-3) >= 5  # the term is there on the relabelled goals
    venv.close()
