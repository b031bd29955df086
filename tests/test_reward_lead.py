"""The reward lead (``reward_lead_s``): the reward scores the block against the goal led along its rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import relabelled_samples

from efold_lib.common import MAX_LEAD
from efold_lib.env import make_env
from efold_lib.rotations import rotation_distance, turn_about_z, z_quat


def _goal(angle: float, rate: float) -> np.ndarray:
    return np.concatenate([[1.0, 0.87, 0.17], z_quat(angle), [rate]])


def _achieved(angle: float) -> np.ndarray:
    return np.concatenate([[1.0, 0.87, 0.17], z_quat(angle), [0.0]])


def test_turn_about_z_adds_to_the_yaw_and_keeps_a_tilt():
    np.testing.assert_allclose(turn_about_z(z_quat(0.3), 0.2), z_quat(0.5), atol=1e-15)
    tilted = np.array([math.cos(0.2), math.sin(0.2), 0.0, 0.0])  # 0.4 rad about x
    turned = turn_about_z(tilted, 1.0)
    assert np.linalg.norm(turned) == pytest.approx(1.0)
    assert rotation_distance(turned, tilted) == pytest.approx(1.0)  # a turn of 1 rad, whatever the tilt
    batch = turn_about_z(np.stack([z_quat(0.1), z_quat(-0.4)]), np.array([0.3, 0.1]))
    np.testing.assert_allclose(batch, np.stack([z_quat(0.4), z_quat(-0.3)]), atol=1e-15)


def test_the_led_reward_pays_where_the_goal_is_going():
    led = make_env("sparse", goal_rate=True, sparse_threshold=0.05, reward_lead_s=0.12)
    plain = make_env("sparse", goal_rate=True, sparse_threshold=0.05)
    goal = _goal(0.2, 2.0)  # 2 rad/s: 0.24 rad on in 0.12 s
    there, here = _achieved(0.44), _achieved(0.2)
    assert (led.compute_reward(there, goal), led.compute_reward(here, goal)) == (0.0, -1.0)
    assert (plain.compute_reward(there, goal), plain.compute_reward(here, goal)) == (-1.0, 0.0)
    # a step goal's one-step rate spike leads the goal MAX_LEAD at most
    spike = _goal(0.2, 60.0)
    assert led.compute_reward(_achieved(0.2 + MAX_LEAD), spike) == 0.0
    assert led.compute_reward(_achieved(0.2 + 7.2), spike) == -1.0
    # batches score as one goal at a time does
    ag = np.stack([there, here, _achieved(0.2 + MAX_LEAD), _achieved(-1.0)])
    dg = np.stack([goal, goal, spike, _goal(-0.9, -1.0)])
    want = [led.compute_reward(a, g) for a, g in zip(ag, dg, strict=True)]
    np.testing.assert_array_equal(led.compute_reward(ag, dg), want)
    assert want[-1] == 0.0  # -0.9 led by -0.12 s x 1 rad/s is -1.02, within 0.05 of -1.0
    dense = make_env("dense", goal_rate=True, reward_lead_s=0.12)
    assert dense.compute_reward(there, goal) == pytest.approx(1.0, abs=1e-6)  # d = 0: the bonus
    assert dense.compute_reward(here, goal) == pytest.approx(-0.24)
    with pytest.raises(ValueError, match="8 entries"):
        led.compute_reward(there[:7], goal[:7])
    for env in (led, plain, dense):
        env.close()


def test_a_led_steps_reward_is_compute_reward_of_its_transition():
    env = make_env("dense", goal_rate=True, reward_lead_s=0.12)
    plain = make_env("dense", goal_rate=True)
    obs, _ = env.reset(seed=3, options={"goal_source": lambda t: 0.8 * math.sin(0.1 * t)})
    rng = np.random.default_rng(0)
    led_differs = 0
    for _ in range(40):
        nxt, reward, term, trunc, info = env.step(rng.uniform(-0.3, 0.3, 20))
        assert reward == env.compute_reward(nxt["achieved_goal"], obs["desired_goal"], info)  # bit for bit
        unled = plain.compute_reward(nxt["achieved_goal"], obs["desired_goal"], info)
        led_differs += abs(reward - unled) > 1e-3
        # the recorded error is still the block's against the goal itself
        assert info["rotation_error"] == pytest.approx(
            float(rotation_distance(nxt["achieved_goal"][3:7], obs["desired_goal"][3:7])), abs=1e-9
        )
        obs = nxt
    assert led_differs >= 30  # a moving goal: the lead changes the reward on (nearly) every step
    env.close()
    plain.close()


def test_the_reward_lead_is_checked():
    from efold_lib.train import TrainConfig

    for bad in (-0.1, 1.5, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="reward_lead_s"):
            make_env("sparse", goal_rate=True, reward_lead_s=bad)
        with pytest.raises(ValueError, match="reward_lead_s"):
            TrainConfig(goal_rate=True, reward_lead_s=bad).validate()
    with pytest.raises(ValueError, match="goal_rate"):
        make_env("sparse", reward_lead_s=0.1)
    with pytest.raises(ValueError, match="goal_rate"):
        TrainConfig(reward_lead_s=0.1).validate()
    TrainConfig(goal_rate=True, reward_lead_s=0.12).validate()


def test_her_leads_a_relabelled_goal_by_the_blocks_own_rate():
    """The recipe's training env scores HER's relabelled goals against the goal quaternion turned by
    ``tau * rate``, the rate being the block's own at the relabelled step, computed here independently."""
    cfg, goal, ag, rewards, venv = relabelled_samples("efold-anticipate-lead")
    assert cfg.reward_lead_s == 0.12 and cfg.goal_rate
    target = turn_about_z(goal[:, 3:7], np.clip(0.12 * goal[:, 7], -MAX_LEAD, MAX_LEAD))
    d = rotation_distance(ag[:, 3:7], target)
    want = np.where(ag[:, 2] < 0.075, -1.0, -(d >= cfg.sparse_threshold).astype(float))
    np.testing.assert_array_equal(rewards, want)
    unled = -(rotation_distance(ag[:, 3:7], goal[:, 3:7]) >= cfg.sparse_threshold).astype(float)
    assert np.abs(goal[:, 7]).max() > 0.5 and not np.array_equal(want, unled)
    venv.close()
