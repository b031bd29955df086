"""The goal's rate as a policy input: the env option, HER consistency, policies of both goal widths, the warm start."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from efold_lib import recipes
from efold_lib.common import DT
from efold_lib.env import make_env, quat_yaw
from efold_lib.policies import MLPActor, NormalizedMLPPolicy, load_policy, load_policy_dir, save_policy


def _sine(t: int) -> float:
    return 0.8 * math.sin(0.08 * t)


def test_goal_rate_adds_the_goals_and_the_blocks_speed_as_an_eighth_entry():
    env = make_env("sparse", goal_rate=True)
    assert env.observation_space["desired_goal"].shape == (8,)
    assert env.observation_space["achieved_goal"].shape == (8,)
    obs, _ = env.reset(seed=3, options={"goal_source": _sine, "initial_angle": 0.0})
    assert obs["desired_goal"][7] == 0.0  # no goal history at the reset
    rng = np.random.default_rng(0)
    for t in range(30):
        obs, _, _, _, info = env.step(rng.uniform(-0.3, 0.3, 20))
        # the causal backward difference of the goal stream, in rad/s
        assert obs["desired_goal"][7] == pytest.approx((_sine(t + 1) - _sine(t)) / DT, abs=1e-9)
        assert obs["achieved_goal"][7] == pytest.approx(env.block_rate)
        assert float(quat_yaw(obs["desired_goal"][3:7])) == pytest.approx(_sine(t + 1))
    # the body-frame angular velocity rotated to the world: equal to observation[53] up to the block's small tilt
    assert obs["achieved_goal"][7] == pytest.approx(
        obs["observation"][53], abs=0.1 * abs(obs["observation"][53]) + 0.05
    )
    # a sensor that measures the rate (an IMU's gyro) gives it directly, until the next goal
    assert env.set_goal(0.3, rate=2.5)["desired_goal"][7] == 2.5
    assert env.set_goal(0.4)["desired_goal"][7] == pytest.approx((0.4 - env._prev_goal_angle) / DT)
    for bad in (float("nan"), float("inf"), "fast", True):
        with pytest.raises(ValueError, match="goal rate must be a finite number"):
            env.set_goal(0.3, rate=bad)
    env.close()


def test_the_rate_changes_neither_the_dynamics_nor_the_rewards():
    """Same seed, same actions: the same block, rewards and infos with and without the rate; HER's relabelled goals
    are scored on the pose alone, so an 8-entry relabelled goal scores as its 7-entry pose."""
    a, b = make_env("sparse", goal_rate=False), make_env("sparse", goal_rate=True)
    oa, _ = a.reset(seed=5, options={"goal_source": _sine})
    ob, _ = b.reset(seed=5, options={"goal_source": _sine})
    rng = np.random.default_rng(1)
    for _ in range(25):
        act = rng.uniform(-1, 1, 20)
        oa, ra, *_, ia = a.step(act)
        ob, rb, *_, ib = b.step(act)
        assert ra == rb and ia == ib
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
        np.testing.assert_array_equal(oa["desired_goal"], ob["desired_goal"][:7])
    ag = np.stack([ob["achieved_goal"]] * 4)
    dg = np.stack([ob["desired_goal"]] * 4)
    dg[:, 7] = [-9.0, 0.0, 3.0, 40.0]  # the rate entry never enters the reward
    np.testing.assert_array_equal(b.compute_reward(ag, dg, None), a.compute_reward(ag[:, :7], dg[:, :7], None))
    a.close()
    b.close()


def _rate_policy(seed: int = 0) -> NormalizedMLPPolicy:
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    return NormalizedMLPPolicy(
        MLPActor(61 + 8, hidden=(16,)),
        rng.normal(size=61),
        rng.uniform(0.5, 2, 61),
        rng.normal(size=8),
        rng.uniform(0.5, 2, 8),
        name="rate",
    )


def test_policies_of_both_goal_widths(tmp_path):
    best = load_policy("best")
    assert best.goal_dim == 7
    env7, env8 = make_env("sparse"), make_env("sparse", goal_rate=True)
    o7, _ = env7.reset(seed=2, options={"goal_source": _sine})
    o8, _ = env8.reset(seed=2, options={"goal_source": _sine})
    for _ in range(5):  # a 7-entry policy reads the pose prefix of 8-entry goals and acts as before
        a7, a8 = best.act(o7), best.act(o8)
        np.testing.assert_array_equal(a7, a8)
        o7, *_ = env7.step(a7)
        o8, *_ = env8.step(a8)
    pol = _rate_policy()
    assert pol.goal_dim == 8 and pol.architecture()["input_dim"] == 69
    with pytest.raises(ValueError, match="goal_rate=True"):
        pol.act(o7)
    moved = dict(o8, desired_goal=o8["desired_goal"].copy())
    moved["desired_goal"][7] += 3.0
    assert not np.allclose(pol.act(o8), pol.act(moved))  # the rate is an input
    save_policy(pol, tmp_path / "rate")
    back = load_policy_dir(tmp_path / "rate")
    assert back.goal_dim == 8
    np.testing.assert_allclose(back.act(o8), pol.act(o8), atol=1e-6)
    assert json.loads((tmp_path / "rate" / "policy.json").read_text())["architecture"]["goal_dim"] == 8
    with pytest.raises(ValueError, match="shape"):
        NormalizedMLPPolicy(MLPActor(69, hidden=(4,)), np.zeros(61), np.ones(61), np.zeros(9), np.ones(9))
    env7.close()
    env8.close()


def _anticipate_cfg(**over):
    ov = dict(epochs=1, cycles_per_epoch=1, episodes_per_cycle=2, episode_steps=20, learning_starts=10_000, **over)
    return recipes.config(recipes.load_recipe("efold-anticipate"), 1, 1, ov)


def test_the_warm_start_acts_as_its_parent_until_the_rate_weights_learn():
    """The widened networks' first actions are the parent's: a zero column for the rate, online and target
    networks and Adam's moments widened alike, and the normaliser's rate entry set from the training goals."""
    from efold_lib.paths import DATA_DIR
    from efold_lib.training.build import build_model, export_policy, make_vec_env
    from efold_lib.training.checkpoints import read_checkpoint
    from efold_lib.training.warmstart import RATE_INPUT, rate_statistics, warm_start

    cfg8 = _anticipate_cfg(compile=False)
    cfg7 = _anticipate_cfg(compile=False, goal_rate=False)
    payload = read_checkpoint(DATA_DIR / "checkpoints" / cfg8.init_from / "checkpoint.pt")
    policies, done = [], {}
    for cfg in (cfg7, cfg8):
        venv = make_vec_env(cfg)
        model = build_model(cfg, venv)
        done[cfg.goal_rate] = warm_start(model, venv, payload, cfg)
        policies.append(export_policy(model, venv, cfg))
        if cfg.goal_rate:
            w = model.actor.mu[0].weight.detach()
            assert w.shape[1] == 69 and float(w[:, RATE_INPUT].abs().max()) == 0.0
            assert model.critic.qf0[0].weight.shape[1] == 89
            opt = model.actor.optimizer.state_dict()["state"]
            assert any(tuple(s["exp_avg"].shape) == (256, 69) for s in opt.values())
        venv.close()
    assert done[False]["widened"] == [] and done[False]["rate_std"] is None
    assert "actor.mu.0.weight" in done[True]["widened"] and "critic_target.qf0.0.weight" in done[True]["widened"]
    assert 0.3 < done[True]["rate_std"] < 5.0  # goals up to 5 rad/s, held in half the episodes
    mean, var = rate_statistics(cfg8)
    assert abs(mean) < 0.3 and math.sqrt(var) == pytest.approx(done[True]["rate_std"])
    p7, p8 = policies
    assert (p7.goal_dim, p8.goal_dim) == (7, 8)
    env = make_env("sparse", goal_rate=True)
    obs, _ = env.reset(seed=4, options={"goal_source": _sine})
    for _ in range(10):
        np.testing.assert_allclose(p8.act(obs), p7.act(obs), atol=1e-6)
        obs, *_ = env.step(p8.act(obs))
    env.close()


def test_an_anticipate_run_starts_from_its_parent_and_validates(tmp_path, capsys):
    from efold_lib.staged import train_recipe

    ov = dict(
        epochs=1,
        cycles_per_epoch=1,
        episodes_per_cycle=2,
        episode_steps=20,
        learning_starts=20,
        buffer_size=2000,
        gradient_steps_per_cycle=2,
        val_trials=1,
        val_standard_episodes=1,
        eval_every=1,
        keep_top=1,
        compile=False,
    )
    res = train_recipe("efold-anticipate", 1, ov, runs_root=tmp_path / "runs", progress=False, checkpoints=tmp_path)
    assert res.epochs == 1
    assert "widened: actor.mu.0.weight" in capsys.readouterr().out
    pol = load_policy_dir(res.run_dir / "policy")
    assert pol.goal_dim == 8
    meta = json.loads((res.run_dir / "policy" / "policy.json").read_text())["metadata"]
    parent = recipes.load_recipe("efold-anticipate").settings["init_from"]
    assert meta["config"]["goal_rate"] is True and meta["config"]["init_from"] == parent
    bad = dict(ov, init_from="no-such-run")
    with pytest.raises(FileNotFoundError, match="no-such-run"):
        train_recipe("efold-anticipate", 2, bad, runs_root=tmp_path / "runs2", progress=False, checkpoints=tmp_path)
