"""Gymnasium-Robotics' environment contract, checked on our EfoldBlockRotateZ-v0.

What a Gymnasium-Robotics goal environment promises: it passes gymnasium's ``check_env`` with warnings as errors,
a seeded rollout is deterministic, ``reset(seed=...)`` seeds the state, every render mode in ``metadata`` renders,
a pickled copy runs the same seeded rollout, and ``compute_reward`` / ``compute_terminated`` /
``compute_truncated`` take batched goals (HER's ``(N, 7)`` arrays with an array of infos) and agree with one call
per sample. Upstream's HandManipulateBlockRotateZ-v1, the task ours is built on, runs the same checks as the
control where they apply (it cannot render here without a display, and its terminated/truncated are constants).
"""

from __future__ import annotations

import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from efold_lib.common import DT
from efold_lib.env import ENV_ID, EfoldBlockEnv, make_env, quat_yaw, z_quat

UPSTREAM_ID = "HandManipulateBlockRotateZ-v1"
STEPS = 15


def _upstream() -> gym.Env:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(UPSTREAM_ID).unwrapped


def _ours(**kwargs) -> EfoldBlockEnv:
    return gym.make(ENV_ID, **kwargs).unwrapped


def _make(which: str) -> gym.Env:
    return _ours() if which == "ours" else _upstream()


def _check_env_warnings(env: gym.Env) -> list[str]:
    """The messages of every warning ``check_env`` gives on ``env`` (an error fails the test)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    return sorted({str(w.message) for w in caught})


def _rollout(env: gym.Env, seed: int, steps: int = STEPS) -> list[tuple]:
    """Observations, rewards and flags of a seeded rollout with seeded random actions."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [tuple(obs[k].copy() for k in ("observation", "achieved_goal", "desired_goal"))]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append((obs["observation"].copy(), obs["desired_goal"].copy(), float(reward), terminated, truncated))
    return out


def _assert_same(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)


# --------------------------------------------------------------------------- check_env
def test_check_env_with_warnings_as_errors_gives_no_warning_beyond_upstreams() -> None:
    upstream = _check_env_warnings(_upstream())
    # upstream's own observation space is unbounded (a Box from -inf to inf), and ours keeps its layout so that
    # policies trained on upstream run unchanged: those two warnings are the control's, anything else is ours
    assert upstream and all("infinity" in m for m in upstream), upstream
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for message in upstream:
            warnings.filterwarnings("ignore", message=re.escape(message))
        check_env(_ours(), skip_render_check=True)  # any other warning raises here
    assert set(_check_env_warnings(_ours())) <= set(upstream)


# --------------------------------------------------------------------------- seeding
@pytest.mark.parametrize("which", ["ours", "upstream"])
def test_a_seeded_rollout_is_deterministic(which: str) -> None:
    _assert_same(_rollout(_make(which), seed=7), _rollout(_make(which), seed=7))
    env = _make(which)
    _assert_same(_rollout(env, seed=7), _rollout(env, seed=7))  # the same env again: nothing carries over


@pytest.mark.parametrize("which", ["ours", "upstream"])
def test_reset_seeds_the_state(which: str) -> None:
    a, b = _make(which), _make(which)
    first, _ = a.reset(seed=3)
    again, _ = b.reset(seed=3)
    other, _ = b.reset(seed=4)
    for key in ("observation", "desired_goal"):
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["desired_goal"], other["desired_goal"])  # another seed, another goal
    assert not np.array_equal(first["observation"], other["observation"])  # and another initial pose
    # an unseeded reset goes on from the seeded generator: the same sequence in two envs seeded alike
    a.reset(seed=5)
    b.reset(seed=5)
    next_a, _ = a.reset()
    next_b, _ = b.reset()
    np.testing.assert_array_equal(next_a["observation"], next_b["observation"])
    np.testing.assert_array_equal(next_a["desired_goal"], next_b["desired_goal"])


def test_our_reset_draws_as_upstreams_for_the_same_seed() -> None:
    ours, upstream = _ours(), _upstream()
    for seed in (0, 11):
        a, _ = ours.reset(seed=seed)
        b, _ = upstream.reset(seed=seed)
        np.testing.assert_allclose(a["observation"], b["observation"], atol=1e-12)
        np.testing.assert_allclose(a["desired_goal"], b["desired_goal"], atol=1e-12)


# --------------------------------------------------------------------------- rendering
@pytest.mark.parametrize("mode", EfoldBlockEnv.metadata["render_modes"])
def test_every_render_mode_in_metadata_renders(mode: str) -> None:
    env = _ours(render_mode=mode, width=48, height=32)
    env.reset(seed=0)
    try:
        frame = env.render()
    except Exception as exc:  # noqa: BLE001 - no OpenGL context: the test command sets MUJOCO_GL=egl
        pytest.skip(f"off-screen rendering unavailable: {exc}")
    assert env.render_mode == mode
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.shape == (32, 48, 3)
    assert frame.std() > 0  # a picture, not a blank buffer
    env.step(np.zeros(20))
    assert env.render().shape == (32, 48, 3)  # and again after a step
    env.close()


def test_metadata_states_the_render_fps_of_the_control_rate() -> None:
    assert EfoldBlockEnv.metadata["render_fps"] == round(1 / DT)
    assert EfoldBlockEnv.metadata["render_modes"]  # at least one mode, each tested above
    with pytest.raises(ValueError):
        make_env(render_mode="human-but-not-listed")


# --------------------------------------------------------------------------- pickling
@pytest.mark.parametrize("which", ["ours", "upstream"])
def test_a_pickled_env_runs_the_same_seeded_rollout(which: str) -> None:
    env = _make(which)
    env.reset(seed=1)
    env.step(np.zeros(20))  # pickled mid-episode: the copy is rebuilt from its arguments
    clone = pickle.loads(pickle.dumps(env))
    assert type(clone) is type(env)
    _assert_same(_rollout(env, seed=9), _rollout(clone, seed=9))


def test_a_pickled_env_keeps_its_arguments() -> None:
    env = make_env("sparse", max_steps=12, drop_fails=True, sparse_threshold=0.07, dense_scale=0.5)
    clone = pickle.loads(pickle.dumps(env))
    assert (clone.reward, clone.max_steps, clone.drop_fails, clone.sparse_threshold, clone.dense_scale) == (
        "sparse",
        12,
        True,
        0.07,
        0.5,
    )


# --------------------------------------------------------------------------- batched goal-env functions
def _batch(env: gym.Env, n: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` achieved goals from a short rollout and ``n`` desired goals around them (some within 0.05 rad)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    ag = []
    for _ in range(n):
        obs, *_ = env.step(rng.uniform(-1, 1, 20))
        ag.append(obs["achieved_goal"].copy())
    ag = np.array(ag)
    yaw = quat_yaw(ag[:, 3:]) + rng.choice([0.0, 0.02, 0.08, 0.5, 2.0], size=n)
    dg = ag.copy()
    dg[:, 3:] = z_quat(yaw)
    return ag, dg


@pytest.mark.parametrize(
    "which, kwargs",
    [
        ("ours", {"reward": "sparse"}),
        ("ours", {"reward": "dense"}),
        ("ours", {"reward": "sparse", "drop_fails": True}),
        ("upstream", {}),
    ],
)
def test_batched_compute_reward_equals_one_call_per_sample(which: str, kwargs: dict) -> None:
    env = _ours(**kwargs) if which == "ours" else _upstream()
    ag, dg = _batch(env)
    infos = np.array([{} for _ in ag])
    batched = np.asarray(env.compute_reward(ag, dg, infos))
    single = np.array([env.compute_reward(a, d, i) for a, d, i in zip(ag, dg, infos)])
    assert batched.shape == (len(ag),)
    np.testing.assert_array_equal(batched, single)
    assert len(set(batched.tolist())) > 1  # the batch has both outcomes, so the comparison means something


def test_our_sparse_rewards_agree_with_upstreams_on_the_same_goals() -> None:
    """Control: with the sparse reward, our batched rewards agree with upstream's on the same goals (no q/-q)."""
    ours, upstream = _ours(reward="sparse"), _upstream()
    ag, dg = _batch(upstream)
    infos = np.array([{} for _ in ag])
    np.testing.assert_array_equal(ours.compute_reward(ag, dg, infos), upstream.compute_reward(ag, dg, infos))


def test_batched_compute_terminated_gives_one_value_per_sample() -> None:
    env = _ours()
    ag, dg = _batch(env, n=6)
    infos = np.array(
        [
            {"dropped": False, "diverged": False},
            {"dropped": True, "diverged": False},
            {"dropped": False, "diverged": True},
            {},
            {"dropped": True},
            {"diverged": False},
        ]
    )
    batched = env.compute_terminated(ag, dg, infos)
    single = [env.compute_terminated(a, d, i) for a, d, i in zip(ag, dg, infos)]
    assert single == [False, True, True, False, True, False]
    assert isinstance(batched, np.ndarray) and batched.dtype == bool and batched.shape == (6,)
    assert batched.tolist() == single
    assert env.compute_terminated(ag, dg, list(infos)).tolist() == single  # a list of infos too
    assert env.compute_terminated(ag, dg, None).tolist() == [False] * 6  # no infos: nothing ends
    keep = _ours(terminate_on_drop=False)  # training's env: a drop goes on, a divergence still ends
    assert keep.compute_terminated(ag, dg, infos).tolist() == [False, False, True, False, False, False]
    # upstream's control never terminates: ours agrees on samples that neither dropped nor diverged
    upstream = _upstream()
    calm = [i for i, s in enumerate(single) if not s]
    assert all(upstream.compute_terminated(ag[i], dg[i], infos[i]) is False for i in calm)


def test_batched_compute_truncated_gives_one_value_per_sample() -> None:
    env = _ours(max_steps=3)
    ag, dg = _batch(env, n=4)  # 4 steps taken: past the limit
    out = env.compute_truncated(ag, dg, np.array([{}] * 4))
    assert isinstance(out, np.ndarray) and out.shape == (4,) and out.all()
    assert env.compute_truncated(ag[0], dg[0], {}) is True
    env.reset(seed=0)
    assert not env.compute_truncated(ag, dg, None).any() and env.compute_truncated(ag[0], dg[0], {}) is False
    assert _upstream().compute_truncated(ag, dg, None) is False  # upstream's control: no time limit of its own


def test_float32_block_heights_score_the_same_batched_and_per_sample() -> None:
    """A replay buffer stores goals in float32; the drop test must not depend on the batch path's precision."""
    z32 = np.float32(0.08)
    env = make_env("sparse", drop_fails=True, drop_height=float(z32) + 1e-12)  # float32(drop_height) == z32
    assert np.float32(env.drop_height) == z32 and float(z32) < env.drop_height  # a block at z32 is below it
    obs, _ = env.reset(seed=0)
    ag = np.repeat(obs["achieved_goal"][None], 3, axis=0).astype(np.float32)
    ag[:, 2] = [z32, np.float32(0.2), z32]
    dg = ag.copy()  # every goal achieved by orientation: only the drop rule can fail them
    single = [env.compute_reward(a, d, {}) for a, d in zip(ag, dg)]
    assert single == [-1.0, 0.0, -1.0]
    np.testing.assert_array_equal(env.compute_reward(ag, dg, np.array([{}] * 3)), single)
    dense = make_env("dense", drop_fails=True, drop_height=env.drop_height)
    np.testing.assert_array_equal(
        dense.compute_reward(ag, dg, None), [dense.compute_reward(a, d, {}) for a, d in zip(ag, dg)]
    )
