"""Tests of efold_lib.env: rewards, live goals, drops, faults, determinism, upstream equivalence."""

from __future__ import annotations

import logging
import math
import pickle

import gymnasium as gym
import numpy as np
import pytest

from efold_lib import goals
from efold_lib.env import (
    ENV_ID,
    EfoldBlockEnv,
    make_env,
    quat_yaw,
    rotation_distance,
    wrap_angle,
    z_quat,
)


@pytest.fixture(scope="module")
def dense() -> EfoldBlockEnv:
    env = make_env("dense")
    yield env
    env.close()


@pytest.fixture(scope="module")
def sparse() -> EfoldBlockEnv:
    env = make_env("sparse")
    yield env
    env.close()


def _pose(angle: float) -> np.ndarray:
    return np.concatenate([[1.0, 0.87, 0.17], z_quat(angle)])


def test_gymnasium_and_sb3_env_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = make_env("sparse")
    check_env(env, skip_render_check=True)
    sb3_check_env(make_env("dense"), warn=True)


def test_registered_id_makes_the_env():
    env = gym.make(ENV_ID, reward="sparse", max_steps=7)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (61,)
    assert obs["desired_goal"].shape == (7,)
    assert isinstance(env.unwrapped, EfoldBlockEnv)
    for _ in range(7):
        *_, truncated, _ = env.step(np.zeros(20))
    assert truncated


def test_quaternion_helpers_known_values():
    assert quat_yaw(z_quat(0.7)) == pytest.approx(0.7)
    assert quat_yaw(z_quat(3 * math.pi / 2)) == pytest.approx(-math.pi / 2)
    assert rotation_distance(z_quat(0.3), z_quat(-0.2)) == pytest.approx(0.5)
    assert float(wrap_angle(3 * math.pi / 2)) == pytest.approx(-math.pi / 2)
    assert float(wrap_angle(math.pi)) == pytest.approx(math.pi)


def test_sparse_reward_values(sparse):
    g = _pose(0.0)
    assert sparse.compute_reward(_pose(0.09), g) == 0.0
    assert sparse.compute_reward(_pose(0.11), g) == -1.0
    assert sparse.compute_reward(_pose(2.0), g) == -1.0


def test_dense_reward_values(dense):
    g = _pose(1.0)
    assert dense.compute_reward(_pose(1.5), g) == pytest.approx(-0.5)
    assert dense.compute_reward(_pose(1.03), g) == pytest.approx(-0.03 + 1.0)  # bonus under 0.05 rad
    assert dense.compute_reward(_pose(-1.0), g) == pytest.approx(-2.0)


def test_dense_reward_scale_and_bonus():
    env = make_env("dense", max_steps=5, dense_scale=1 / math.pi, dense_bonus=0.0)
    g = _pose(1.0)
    assert env.compute_reward(_pose(1.5), g) == pytest.approx(-0.5 / math.pi)
    assert env.compute_reward(_pose(1.03), g) == pytest.approx(-0.03 / math.pi)  # no bonus
    assert env.compute_reward(_pose(1.0 + math.pi), g) == pytest.approx(-1.0)
    assert env.reward_range == pytest.approx((-1.0, 0.0))
    batch = env.compute_reward(np.stack([_pose(1.5), _pose(1.03)]), np.stack([g, g]))
    np.testing.assert_allclose(batch, [-0.5 / math.pi, -0.03 / math.pi])
    for bad in ({"dense_scale": 0.0}, {"dense_scale": -1.0}, {"dense_scale": math.nan}, {"dense_bonus": math.inf}):
        with pytest.raises(ValueError, match="dense_"):
            make_env("dense", **bad)
    env.close()


@pytest.mark.parametrize("reward", ["dense", "sparse"])
def test_q_and_minus_q_score_the_same(reward, dense, sparse):
    env = dense if reward == "dense" else sparse
    a = _pose(0.4)
    neg = a.copy()
    neg[3:] *= -1.0  # the same rotation
    g = _pose(0.42)
    assert env.compute_reward(a, g) == env.compute_reward(neg, g)
    expected = (1.0 - 0.02) if reward == "dense" else 0.0  # upstream's 2*arccos(w) would put them 2*pi - 0.02 apart
    assert env.compute_reward(neg, g) == pytest.approx(expected)


def test_vectorised_reward_equals_scalar(dense, sparse):
    rng = np.random.default_rng(0)
    achieved = np.stack([_pose(a) for a in rng.uniform(-4, 4, 64)])
    achieved[::3, 3:] *= -1
    desired = np.stack([_pose(a) for a in rng.uniform(-4, 4, 64)])
    for env in (dense, sparse):
        batch = env.compute_reward(achieved, desired, None)
        assert batch.shape == (64,)
        scalar = [env.compute_reward(a, d, None) for a, d in zip(achieved, desired)]
        np.testing.assert_array_equal(batch, scalar)  # bit for bit (SB3's check_env asks for ==)


def test_batch_and_single_rotation_distance_agree_bit_for_bit():
    from efold_lib.env import _distance_scalar

    rng = np.random.default_rng(3)
    a = rng.normal(size=(3000, 4))
    b = rng.normal(size=(3000, 4))
    b[:1000] = a[:1000] + 1e-5 * rng.normal(size=(1000, 4))  # near the goal, where arccos is steepest
    batch = rotation_distance(a, b)
    assert np.array_equal(batch, [_distance_scalar(x, y) for x, y in zip(a, b)])
    assert np.array_equal(batch[:50], [rotation_distance(x[None], y[None])[0] for x, y in zip(a[:50], b[:50])])


@pytest.mark.parametrize("reward", ["dense", "sparse"])
def test_step_reward_equals_compute_reward_with_moving_goal(reward):
    env = make_env(reward, max_steps=60)
    obs, _ = env.reset(seed=1, options={"goal_source": goals.Sinusoid(1.0, 0.1)})
    rng = np.random.default_rng(1)
    for _ in range(60):
        nxt, r, term, trunc, info = env.step(rng.uniform(-1, 1, 20))
        assert r == pytest.approx(env.compute_reward(nxt["achieved_goal"], obs["desired_goal"], info))
        assert info["step_goal_angle"] == pytest.approx(quat_yaw(obs["desired_goal"][3:]), abs=1e-12)
        obs = nxt
        if term or trunc:
            break


def test_goal_source_drives_the_goal_every_step():
    source = goals.Sinusoid(0.5, 0.1)
    env = make_env("sparse", max_steps=30)
    obs, info = env.reset(seed=2, options={"goal_source": source})
    assert info["goal_angle"] == pytest.approx(source(0))
    for t in range(1, 31):
        obs, _, term, _, info = env.step(np.zeros(20))
        assert info["goal_angle"] == pytest.approx(source(t))
        assert quat_yaw(obs["desired_goal"][3:]) == pytest.approx(source(t))
        assert not term


def test_mid_episode_goal_change_reflected_in_observation_and_reward():
    env = make_env("dense", max_steps=100)
    obs, info = env.reset(seed=3, options={"initial_angle": 0.0, "goal_angle": 0.0})
    for _ in range(5):
        obs, r, *_ = env.step(np.zeros(20))
    angle = env.block_angle
    before = info["rotation_error"]
    obs = env.set_goal(angle + 2.0)
    assert quat_yaw(obs["desired_goal"][3:]) == pytest.approx(float(wrap_angle(angle + 2.0)))
    np.testing.assert_allclose(obs["desired_goal"][:3], env.goal[:3])
    _, r, _, _, info = env.step(np.zeros(20))
    assert info["step_goal_angle"] == pytest.approx(angle + 2.0)
    assert info["z_error"] == pytest.approx(-2.0, abs=0.05)
    assert info["rotation_error"] > before + 1.5
    assert r == pytest.approx(-info["rotation_error"])  # dense, no bonus this far off


def test_initial_angle_option_and_continuous_angle():
    env = make_env("sparse", max_steps=None)
    _, info = env.reset(seed=4, options={"initial_angle": 3.0})
    assert info["angle"] == pytest.approx(3.0, abs=0.1)
    # carry the block across the +-pi seam by teleporting it: the angle stays continuous
    for target in (3.1, -3.1, 3.3 - 2 * math.pi):  # 3.1, 3.18, 3.3 rad unwrapped
        qadr = env._obj_qpos
        env.data.qpos[qadr.start + 3 : qadr.stop] = z_quat(target)
        env.data.qvel[:] = 0.0
        _, _, _, _, info = env.step(np.zeros(20))
    assert info["angle"] == pytest.approx(3.3, abs=0.1)


def test_drop_is_detected_and_ends_the_episode():
    env = make_env("dense", max_steps=100)
    env.reset(seed=5)
    env.data.qpos[env._obj_qpos.start + 2] = 0.03  # the block below the palm
    _, _, terminated, truncated, info = env.step(np.zeros(20))
    assert info["dropped"] and terminated and not truncated


def test_no_drop_in_a_calm_episode():
    env = make_env("dense", max_steps=100)
    env.reset(seed=6, options={"initial_angle": 0.0, "goal_angle": 0.0})
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.zeros(20))
        assert not terminated
    assert not info["dropped"]


@pytest.mark.parametrize(
    "bad",
    [np.full(20, np.nan), np.r_[np.zeros(19), np.inf], np.zeros(19), np.zeros((2, 20)), "left", None, [None] * 20],
)
def test_bad_actions_are_refused_before_mujoco(bad):
    env = make_env("sparse")
    env.reset(seed=7)
    qpos, ctrl, t = env.data.qpos.copy(), env.data.ctrl.copy(), env.data.time
    with pytest.raises(ValueError):
        env.step(bad)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    np.testing.assert_array_equal(env.data.ctrl, ctrl)
    assert env.data.time == t and env.step_index == 0


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "north", None])
def test_bad_goals_are_refused(bad):
    env = make_env("sparse")
    env.reset(seed=8, options={"goal_angle": 0.5})
    with pytest.raises(ValueError):
        env.set_goal(bad)
    assert env.goal_angle == 0.5


def test_divergence_is_detected_not_silently_reset(caplog):
    env = make_env("sparse")
    env.reset(seed=9)
    env.data.qvel[:] = 1e30  # an absurd state
    with caplog.at_level(logging.WARNING, logger="efold_lib.env"):
        obs, _, terminated, _, info = env.step(np.zeros(20))
    assert info["diverged"] and terminated
    assert not info["dropped"]
    assert any("diverged" in rec.message for rec in caplog.records)
    assert env.observation_space.contains(obs)


def test_same_seed_same_actions_same_trajectory():
    def rollout() -> np.ndarray:
        env = make_env("dense", max_steps=40)
        env.reset(seed=11, options={"goal_source": goals.HumanLike(3, horizon=50)})
        rng = np.random.default_rng(0)
        out = []
        for _ in range(40):
            obs, *_ = env.step(rng.uniform(-1, 1, 20))
            out.append(obs["observation"])
        env.reset(seed=11, options={"goal_source": goals.HumanLike(3, horizon=50)})
        first_again = env.step(np.random.default_rng(0).uniform(-1, 1, 20))[0]["observation"]
        np.testing.assert_array_equal(first_again, out[0])  # a reset does not carry state over
        return np.array(out)

    np.testing.assert_array_equal(rollout(), rollout())


def test_standard_episodes_match_upstream_rotatez_v1():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    upstream = gym.make("HandManipulateBlockRotateZ-v1").unwrapped
    env = make_env("sparse")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (20, 20))
    for seed in (0, 1):
        a, _ = env.reset(seed=seed)
        b, _ = upstream.reset(seed=seed)
        for key in ("observation", "desired_goal"):
            np.testing.assert_allclose(a[key], b[key], atol=1e-12)
    env.reset(seed=5)
    upstream_fresh = gym.make("HandManipulateBlockRotateZ-v1").unwrapped
    upstream_fresh.reset(seed=5)
    for act in actions:
        a, ra, *_ = env.step(act)
        b, rb, *_ = upstream_fresh.step(act)
        np.testing.assert_allclose(a["observation"], b["observation"], atol=1e-8)
        assert ra == rb  # sparse rewards agree while no q/-q flip occurs


def test_pickle_round_trip():
    env = make_env("dense", max_steps=50, initial_angle=0.0)
    clone = pickle.loads(pickle.dumps(env))
    a, _ = env.reset(seed=12)
    b, _ = clone.reset(seed=12)
    np.testing.assert_array_equal(a["observation"], b["observation"])
    assert clone.max_steps == 50 and clone.reward == "dense"


def test_render_side_and_top_views():
    env = make_env("sparse", render_mode="rgb_array", width=96, height=64)
    env.reset(seed=0)
    try:
        side = env.render()
    except Exception as exc:  # noqa: BLE001 - no OpenGL here: the test command sets MUJOCO_GL=egl
        pytest.skip(f"off-screen rendering unavailable: {exc}")
    top = env.render(camera="top")
    assert side.shape == (64, 96, 3) and top.shape == (64, 96, 3)
    assert side.dtype == np.uint8
    assert side.std() > 5 and top.std() > 5  # not a blank frame
    assert not np.array_equal(side, top)
    env.close()


def test_authors_actor_solves_standard_episodes_on_this_env():
    from efold_lib import load_policy
    from efold_lib.evaluate import standard_episodes

    authors = standard_episodes(load_policy("efold-authors"), n_episodes=20, seed=0)
    zero = standard_episodes(load_policy("zero"), n_episodes=20, seed=0)
    print(f"authors' actor: {authors.success:.2f} on 20 seeded episodes; zero actions: {zero.success:.2f}")
    assert authors.success >= 0.7
    assert zero.success <= 0.2
    assert authors.drops == 0


def test_without_terminate_on_drop_the_episode_goes_on_and_keeps_scoring():
    env = make_env("sparse", max_steps=20, terminate_on_drop=False)
    env.reset(seed=5, options={"goal_source": goals.Sinusoid(1.0, 0.1)})
    env.data.qpos[env._obj_qpos.start + 2] = 0.03
    for t in range(1, 21):
        _, r, terminated, truncated, info = env.step(np.zeros(20))
        assert info["dropped"] and not terminated
        assert r == -1.0
        assert info["goal_angle"] == pytest.approx(goals.Sinusoid(1.0, 0.1)(t))
    assert truncated


@pytest.mark.parametrize("reward", ["dense", "sparse"])
def test_drop_fails_scores_a_block_off_the_palm_as_a_failure_for_every_goal(reward):
    env = make_env(reward, max_steps=20, drop_fails=True, dense_scale=0.5)
    g = _pose(1.0)
    on_palm, on_floor = _pose(1.0), _pose(1.0)
    on_floor[2] = 0.03  # below drop_height, the same rotation as the goal
    worst = -1.0 if reward == "sparse" else -0.5 * math.pi
    best = 0.0 if reward == "sparse" else 1.0
    assert env.compute_reward(on_palm, g) == pytest.approx(best)
    assert env.compute_reward(on_floor, g) == pytest.approx(worst)
    batch = env.compute_reward(np.stack([on_palm, on_floor, on_floor]), np.stack([g, g, _pose(-2.0)]))
    np.testing.assert_array_equal(
        batch, [env.compute_reward(a, d) for a, d in zip([on_palm, on_floor, on_floor], [g, g, _pose(-2.0)])]
    )
    np.testing.assert_allclose(batch, [best, worst, worst])
    upstream = make_env(reward, max_steps=20, dense_scale=0.5)  # the default: upstream's rule, rotation only
    assert upstream.compute_reward(on_floor, g) == pytest.approx(best)
    for e in (env, upstream):
        e.close()


def test_with_drop_fails_a_block_on_the_floor_never_achieves_its_own_pose():
    """What HER does after a drop: relabel with the pose the block lies in. With drop_fails that earns -1."""
    rewards = {}
    for fails in (False, True):
        env = make_env("sparse", max_steps=20, terminate_on_drop=False, drop_fails=fails)
        env.reset(seed=5)
        env.data.qpos[env._obj_qpos.start + 2] = 0.03
        for _ in range(10):  # let it settle on the floor
            obs, r, _, _, info = env.step(np.zeros(20))
        assert info["dropped"] and r == -1.0  # the real goal is missed either way
        env.set_goal(quat_yaw(obs["achieved_goal"][3:]))  # a goal at the block's own (settled) angle
        desired = env._get_obs()["desired_goal"].copy()
        obs, r, _, _, info = env.step(np.zeros(20))
        assert r == env.compute_reward(obs["achieved_goal"], desired, info)  # step and HER agree
        rewards[fails] = r
        env.close()
    assert rewards == {False: 0.0, True: -1.0}


def test_sparse_threshold_moves_the_reward_edge_for_step_and_her_alike():
    g = _pose(0.0)
    near = _pose(0.07)  # between the two thresholds
    strict = make_env("sparse", max_steps=20, sparse_threshold=0.05)
    loose = make_env("sparse", max_steps=20)
    assert loose.sparse_threshold == 0.1 and strict.success_threshold == 0.05
    assert loose.compute_reward(near, g) == 0.0 and strict.compute_reward(near, g) == -1.0
    np.testing.assert_array_equal(strict.compute_reward(np.stack([near, _pose(0.03)]), np.stack([g, g])), [-1.0, 0.0])
    strict.reset(seed=3)
    for _ in range(5):
        desired = strict._get_obs()["desired_goal"].copy()
        obs, r, _, _, info = strict.step(np.zeros(20))
        assert r == strict.compute_reward(obs["achieved_goal"], desired, info)
        assert info["is_success"] == float(info["rotation_error"] < 0.05)
    for bad in (0.0, -0.1, math.pi, float("nan"), "x", None):
        with pytest.raises(ValueError, match="sparse_threshold"):
            make_env("sparse", sparse_threshold=bad)
    for e in (strict, loose):
        e.close()


def test_render_without_antialiasing_gives_a_similar_frame():
    env = make_env("sparse", render_mode="rgb_array", width=64, height=64)
    env.reset(seed=0)
    try:
        smooth = env.render(camera="top")
    except Exception as exc:  # noqa: BLE001 - no OpenGL here
        pytest.skip(f"off-screen rendering unavailable: {exc}")
    fast = env.render(camera="top", antialias=False)
    assert fast.shape == smooth.shape
    assert np.abs(fast.astype(float) - smooth.astype(float)).mean() < 10  # the same scene, harder edges
    assert env.model.vis.quality.offsamples > 0  # the model's setting is restored
    env.close()
