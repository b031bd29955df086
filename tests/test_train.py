"""Tests of efold_lib.train: HER rewards, the recipe's SB3 extensions, normalisation, checkpoints, a short real run."""

from __future__ import annotations

import copy
import csv
import json
import math

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG

from efold_lib.train import (
    CHECKPOINT,
    PREVIOUS_CHECKPOINT,
    EfoldDDPG,
    HumanGoalCurriculum,
    ObsGoalExtractor,
    TrainConfig,
    build_model,
    export_policy,
    load_checkpoint,
    make_vec_env,
    restore,
    save_checkpoint,
    train,
)

TINY = dict(
    buffer_size=5_000,
    learning_starts=150,
    batch_size=32,
    hidden=(32, 32),
    cycles_per_epoch=2,
    val_trials=2,
    val_standard_episodes=2,
    episode_steps=50,
)


def _model(**kw):
    cfg = TrainConfig(**{**TINY, **kw})
    venv = make_vec_env(cfg)
    return cfg, venv, build_model(cfg, venv)


@pytest.mark.parametrize("reward", ["sparse", "dense"])
def test_her_relabelled_rewards_equal_the_env_reward(reward):
    cfg, venv, model = _model(reward=reward, learning_starts=10_000)
    model.learn(total_timesteps=300)  # collection only: learning_starts not reached
    base = venv.venv.envs[0].unwrapped
    data = model.replay_buffer.sample(256, env=None)  # raw (unnormalised) observations
    achieved = data.next_observations["achieved_goal"].numpy()
    desired = data.observations["desired_goal"].numpy()
    expected = base.compute_reward(achieved, desired, None)
    np.testing.assert_allclose(data.rewards.numpy().ravel(), expected, atol=1e-5)
    # HER relabels 4 of 5 samples (k = 4) and gives obs and next_obs the same new goal; real samples keep
    # g_t and g_{t+1}, which differ while the human-like goal moves
    same_goal = np.mean(np.abs(desired - data.next_observations["desired_goal"].numpy()).sum(-1) < 1e-9)
    assert 0.7 < same_goal < 1.0
    if reward == "sparse":
        assert 0.0 < np.mean(data.rewards.numpy() == 0.0) < 1.0  # relabelling creates successes


def test_extractor_feeds_observation_and_desired_goal_only():
    cfg, venv, model = _model()
    ext = model.actor.features_extractor
    assert isinstance(ext, ObsGoalExtractor) and ext.features_dim == 68
    obs = {
        "observation": th.arange(61.0)[None],
        "desired_goal": 100 + th.arange(7.0)[None],
        "achieved_goal": th.full((1, 7), -1.0),
    }
    out = ext(obs)
    assert out.shape == (1, 68)
    np.testing.assert_array_equal(out[0, :61].numpy(), np.arange(61.0))
    np.testing.assert_array_equal(out[0, 61:].numpy(), 100 + np.arange(7.0))
    assert model.actor.mu[0].in_features == 68


def test_exported_policy_matches_sb3_actor_with_normalisation():
    cfg, venv, model = _model()
    model.learn(total_timesteps=400)  # moves the running statistics away from 0/1
    assert np.abs(venv.obs_rms["observation"].mean).max() > 0.01
    policy = export_policy(model, venv, cfg)
    raw = venv.get_original_obs()
    normalised = venv.normalize_obs(copy.deepcopy(raw))
    a_sb3, _ = model.predict(normalised, deterministic=True)
    a_ours = policy.act({k: v[0] for k, v in raw.items()})
    np.testing.assert_allclose(a_ours, a_sb3[0], atol=1e-5)


def test_normaliser_clips_raw_and_normalised_inputs():
    cfg, venv, model = _model()
    wrapper = venv.venv.envs[0]
    assert isinstance(wrapper, HumanGoalCurriculum)
    assert wrapper.unwrapped.terminate_on_drop is False  # a drop must not end the stream of negative rewards
    obs = {"observation": np.full(61, 1e6), "desired_goal": np.full(7, -1e6), "achieved_goal": np.zeros(7)}
    clipped = wrapper._clip(obs)
    assert clipped["observation"].max() == 200.0 and clipped["desired_goal"].min() == -200.0
    norm = venv.normalize_obs({k: v[None] for k, v in clipped.items()})
    assert np.abs(norm["observation"]).max() <= 5.0 and np.abs(norm["desired_goal"]).max() <= 5.0
    np.testing.assert_array_equal(norm["achieved_goal"][0], np.zeros(7))  # not normalised


@pytest.mark.parametrize("goal_stats", ["her", "desired"])
def test_goal_normaliser_takes_in_the_goals_the_networks_train_on(goal_stats):
    from efold_lib.train import HerGoalNormalize

    cfg, venv, model = _model(goal_stats=goal_stats)
    assert isinstance(venv, HerGoalNormalize) == (goal_stats == "her")
    rms = venv.obs_rms["desired_goal"]
    desired, achieved = [], []
    venv.reset()
    desired.append(venv.get_original_obs()["desired_goal"][0])
    achieved.append(venv.get_original_obs()["achieved_goal"][0])
    rng = np.random.default_rng(0)
    for _ in range(120):  # past an episode end (TINY: 50 steps), where the VecEnv resets by itself
        venv.step(rng.uniform(-1, 1, (1, 20)))
        raw = venv.get_original_obs()
        desired.append(raw["desired_goal"][0])
        achieved.append(raw["achieved_goal"][0])
    d, a = np.array(desired), np.array(achieved)
    k = cfg.her_k if goal_stats == "her" else 0
    mix = np.concatenate([d] + [a] * k)  # k relabelled achieved goals per desired goal, as HER samples them
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    expected = RunningMeanStd(shape=(7,))  # SB3's prior (mean 0, var 1, count 1e-4), then the mix in one batch
    expected.update(mix)
    assert rms.count == pytest.approx(expected.count)
    np.testing.assert_allclose(rms.mean, expected.mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rms.var, expected.var, rtol=1e-6, atol=1e-15)
    xy_std = np.sqrt(rms.var[4:6])  # the goal quaternion's x and y: 0 in every desired z-rotation goal
    if goal_stats == "her":  # the tilt of the achieved goals: a few hundredths
        assert (xy_std > 0.01).all()
    else:  # only SB3's prior (var 1 at count 1e-4) keeps it off 0, and it shrinks as 1/sqrt(count)
        np.testing.assert_allclose(xy_std, np.sqrt(1e-4 / rms.count), rtol=1e-3)
    venv.close()


def test_runs_from_before_goal_stats_resume_with_desired_goal_statistics():
    assert TrainConfig.from_json({"reward": "sparse"}).goal_stats == "desired"
    assert TrainConfig().goal_stats == "her"
    with pytest.raises(ValueError, match="goal_stats"):
        TrainConfig(goal_stats="both").validate()


def test_runs_from_before_drop_fails_resume_with_upstreams_reward():
    assert TrainConfig.from_json({"reward": "sparse"}).drop_fails is False
    assert TrainConfig().drop_fails is True
    with pytest.raises(ValueError, match="drop_fails"):
        TrainConfig(drop_fails="yes").validate()
    for fails in (False, True):
        _, venv, _ = _model(reward="sparse", drop_fails=fails)
        assert venv.venv.envs[0].unwrapped.drop_fails is fails  # the training env gets it (and HER's rewards with it)


def test_random_eps_replaces_actions_and_zero_eps_keeps_the_policy():
    _, venv, model = _model(random_eps=1.0, action_noise=0.0, learning_starts=0)
    model.action_noise = None
    model._last_obs = venv.reset()
    model.num_timesteps = 10
    deterministic, _ = model.predict(model._last_obs, deterministic=True)
    rand = np.array([model._sample_action(0, None, 1)[1][0] for _ in range(50)])
    assert np.abs(rand - deterministic).mean() > 0.2
    assert rand.min() >= -1 and rand.max() <= 1 and rand.std() > 0.4  # uniform on [-1, 1]: std 0.577
    model.random_eps = 0.0
    kept = model._sample_action(0, None, 1)[1][0]
    np.testing.assert_allclose(kept, deterministic[0], atol=1e-6)


def test_targets_update_once_per_cycle_with_polyak():
    _, venv, model = _model(polyak=0.95, learning_starts=0)
    model.learn(total_timesteps=150)  # fills the buffer (a few gradient steps ran)
    before_t = [p.detach().clone() for p in model.actor_target.parameters()]
    model.train(gradient_steps=5, batch_size=32)
    after_online = [p.detach() for p in model.actor.parameters()]
    for t0, online, t1 in zip(before_t, after_online, model.actor_target.parameters()):
        np.testing.assert_allclose(t1.detach().numpy(), (0.95 * t0 + 0.05 * online).numpy(), atol=1e-6)
    assert model.tau == pytest.approx(0.05)


def test_action_l2_penalty_shrinks_actions():
    def mean_abs_action(l2: float) -> float:
        th.manual_seed(0)
        _, venv, model = _model(action_l2=l2, learning_starts=0, seed=3)
        model.learn(total_timesteps=200)
        model.train(gradient_steps=60, batch_size=32)
        obs = venv.normalize_obs(venv.get_original_obs())
        return float(np.abs(model.predict(obs, deterministic=True)[0]).mean())

    assert mean_abs_action(100.0) < 0.5 * mean_abs_action(0.0)


def test_action_l2_is_validated_and_reaches_the_model():
    for bad in (-1.0, math.nan, math.inf, "2", True):
        with pytest.raises(ValueError, match="action_l2"):
            TrainConfig(action_l2=bad).validate()
    TrainConfig(action_l2=0.0).validate()
    _, _, model = _model(action_l2=3.0)
    assert model.action_l2 == 3.0


def test_critic_target_clip_follows_the_recipe_or_the_return_range():
    _, venv, model = _model(reward="sparse")
    assert model.q_clip == pytest.approx((-1 / (1 - 0.98), 0.0))
    _, venv, dense = _model(reward="dense")  # the recipe clips every reward to [-1/(1-gamma), 0]
    assert dense.q_clip == pytest.approx((-1 / (1 - 0.98), 0.0))
    _, venv, ranged = _model(reward="dense", target_clip="reward_range")
    assert ranged.q_clip == pytest.approx((-math.pi / 0.02, 1.0 / 0.02))
    # a config saved before the field existed resumes with the clip it was trained with
    old = {k: v for k, v in TrainConfig(reward="dense").to_json().items() if k not in ("target_clip", "goal_stats")}
    assert TrainConfig.from_json(old).target_clip == "reward_range"
    old_sparse = {k: v for k, v in TrainConfig(reward="sparse").to_json().items() if k != "target_clip"}
    assert TrainConfig.from_json(old_sparse).target_clip == "recipe"  # the same clip: no change to report on resume
    with pytest.raises(ValueError, match="target_clip"):
        TrainConfig(target_clip="none").validate()


def test_sparse_threshold_reaches_the_training_env_and_old_runs_keep_0_1():
    assert TrainConfig.from_json({"reward": "sparse"}).sparse_threshold == 0.1
    for bad in (0.0, 4.0, "0.05"):
        with pytest.raises(ValueError, match="sparse_threshold"):
            TrainConfig(sparse_threshold=bad).validate()
    _, venv, _ = _model(reward="sparse", sparse_threshold=0.05)
    assert venv.venv.envs[0].unwrapped.sparse_threshold == 0.05


def test_rescoring_the_buffer_gives_every_stored_transition_the_new_reward():
    from efold_lib.train import rescore_replay_buffer

    _, venv, model = _model(reward="sparse", learning_starts=10_000)
    model.learn(total_timesteps=300)  # collection only
    buf, n = model.replay_buffer, model.replay_buffer.pos
    ag, dg = buf.next_observations["achieved_goal"][:n], buf.observations["desired_goal"][:n]
    base = venv.venv.envs[0].unwrapped
    assert rescore_replay_buffer(model) == 0  # the same reward: nothing changes
    old = buf.rewards[:n].copy()
    base.sparse_threshold = 2.5  # much looser: many misses (random goals, random actions) become successes
    changed = rescore_replay_buffer(model)
    expected = base.compute_reward(ag, dg, None).reshape(old.shape)
    np.testing.assert_array_equal(buf.rewards[:n], expected)
    assert changed == int(np.count_nonzero(expected != old)) > 0
    assert np.all(expected >= old)  # a looser threshold only turns -1 into 0
    assert buf.rewards[n:].sum() == 0  # the empty part is left alone


def test_a_resume_with_a_new_threshold_rescores_the_restored_buffer(tmp_path, capsys):
    cfg = TrainConfig(**{**TINY, "epochs": 2, "reward": "sparse", "eval_every": 2})
    train(cfg, tmp_path, progress=False, max_minutes=0.0)
    capsys.readouterr()
    cfg.sparse_threshold = 0.5
    assert train(cfg, tmp_path, progress=False).epochs == 2
    out = capsys.readouterr().out
    assert "sparse_threshold 0.1 -> 0.5" in out and "stored rewards re-scored" in out
    assert json.loads((tmp_path / "config.json").read_text())["sparse_threshold"] == 0.5


def test_mixed_goals_give_the_human_like_goal_to_the_asked_fraction_of_episodes():
    def moving_fraction(frac, episodes=40):
        cfg = TrainConfig(reward="sparse", human_fraction=frac, episode_steps=100)
        env = make_vec_env(cfg).venv.envs[0]
        env.reset(seed=1)
        moving = []
        for _ in range(episodes):
            goals = []
            for _ in range(100):
                *_, info = env.step(np.zeros(20))
                goals.append(info["goal_angle"])
            moving.append(np.ptp(goals) > 1e-9)
            env.reset()
        return float(np.mean(moving))

    assert moving_fraction(0.0) == 0.0  # upstream's held goal in every episode
    assert moving_fraction(1.0) > 0.85  # the paper's curriculum (a human-like goal can hold still for 100 steps)
    assert 0.25 < moving_fraction(0.5) < 0.75
    assert TrainConfig.from_json({"reward": "sparse"}).human_fraction == 1.0
    for bad in (-0.1, 1.5, "half"):
        with pytest.raises(ValueError, match="human_fraction"):
            TrainConfig(human_fraction=bad).validate()


def test_human_max_speed_bounds_the_training_goals_speed():
    def top_speed(vmax, episodes=30):
        cfg = TrainConfig(reward="sparse", human_max_speed=vmax, episode_steps=100)
        env = make_vec_env(cfg).venv.envs[0]
        env.reset(seed=3)
        fastest = 0.0
        for _ in range(episodes):
            goals = []
            for _ in range(100):
                *_, info = env.step(np.zeros(20))
                goals.append(info["goal_angle"])
            fastest = max(fastest, float(np.max(np.abs(np.diff(np.unwrap(goals))))) * 25.0)
            env.reset()
        return fastest

    slow, fast = top_speed(2.0), top_speed(3.0)
    assert slow <= 2.0 + 1e-6 and fast <= 3.0 + 1e-6
    assert fast > 2.5  # the fast curriculum reaches the metrics' fastest sinusoid (2.5 rad/s), the default cannot
    for bad in (0.0, -1.0, float("nan"), float("inf"), 25.0, "fast", True):
        with pytest.raises(ValueError, match="human_max_speed"):
            TrainConfig(human_max_speed=bad).validate()


def test_curve_names_tell_the_variants_apart():
    from efold_lib.train import curve_name

    def name(**kw):
        return curve_name(TrainConfig(**{"goal_stats": "desired", "drop_fails": False, **kw}).to_json())

    assert name(reward="sparse", seed=2) == "ddpg_sparse_seed2"
    assert name(reward="sparse", human_goals=False) == "ddpg_sparse_seed0_upstream_goals"
    assert name(reward="dense") == "ddpg_dense_seed0_recipe_clip"
    assert name(reward="dense", target_clip="reward_range") == "ddpg_dense_seed0"
    assert name(reward="sparse", target_clip="reward_range") == name(reward="sparse")  # the same clip for sparse
    old = {
        k: v
        for k, v in TrainConfig(reward="dense").to_json().items()
        if k not in ("target_clip", "goal_stats", "drop_fails")
    }
    assert curve_name(old) == "ddpg_dense_seed0"  # the shipped first dense run keeps its name
    assert name(reward="sparse", human_goals=False, learning_rate=3e-4) == "ddpg_sparse_seed0_upstream_goals_lr3e-04"
    assert name(reward="sparse", human_goals=False, batch_size=1024) == "ddpg_sparse_seed0_upstream_goals_bs1024"
    assert (
        name(reward="sparse", human_goals=False, learning_rate=1e-4, action_l2=3.0)
        == "ddpg_sparse_seed0_upstream_goals_lr1e-04_al23"
    )
    assert (
        name(reward="dense", dense_scale=1 / math.pi, dense_bonus=0.0)
        == "ddpg_dense_seed0_recipe_clip_dscale0.318_dbonus0"
    )
    assert name(reward="sparse", dense_scale=0.5, goal_stats="desired") == "ddpg_sparse_seed0"  # dense-only settings
    assert name(reward="sparse", human_goals=False, goal_stats="her") == "ddpg_sparse_seed0_upstream_goals_her_gstats"
    assert name(reward="sparse", goal_stats="her", drop_fails=True) == "ddpg_sparse_seed0_her_gstats_dropfail"
    assert curve_name(TrainConfig(reward="sparse").to_json()) == "ddpg_sparse_seed0_her_gstats_dropfail"  # defaults
    assert name(reward="sparse", sparse_threshold=0.05) == "ddpg_sparse_seed0_thr0.05"
    assert name(reward="sparse", human_fraction=0.5) == "ddpg_sparse_seed0_mixed_goals0.5"
    assert name(reward="sparse", human_fraction=0.5, human_goals=False) == "ddpg_sparse_seed0_upstream_goals"
    assert name(reward="dense", sparse_threshold=0.05) == "ddpg_dense_seed0_recipe_clip"  # a sparse-only setting
    assert name(reward="sparse", human_fraction=0.5, human_max_speed=3.0) == "ddpg_sparse_seed0_mixed_goals0.5_vmax3"
    assert name(reward="sparse", human_goals=False, human_max_speed=3.0) == "ddpg_sparse_seed0_upstream_goals"


def test_a_scaled_dense_run_trains_on_its_own_reward():
    cfg = TrainConfig(**{**TINY, "reward": "dense", "dense_scale": 1 / math.pi, "dense_bonus": 0.0})
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    assert model.q_clip == pytest.approx((-50.0, 0.0))
    model.learn(total_timesteps=200)
    data = model.replay_buffer.sample(64, env=model._vec_normalize_env)
    r = data.rewards.numpy()
    assert r.min() >= -1.0 and r.max() <= 0.0 and r.min() < -0.05  # -d/pi: inside [-1, 0], no bonus
    venv.close()
    with pytest.raises(ValueError, match="dense_scale"):
        TrainConfig(reward="dense", dense_scale=0.0).validate()


def test_checkpoint_round_trip_gives_the_same_actions(tmp_path):
    cfg, venv, model = _model()
    model.learn(total_timesteps=300)
    save_checkpoint(tmp_path, model, venv, cfg, {"epoch": 1, "env_steps": 300, "gradient_steps": model._n_updates})
    payload = load_checkpoint(tmp_path)
    assert payload is not None
    cfg2, venv2, model2 = _model(seed=99)
    state = restore(model2, venv2, payload)
    assert state["epoch"] == 1 and model2.num_timesteps == 300
    raw = venv.get_original_obs()
    a1 = export_policy(model, venv, cfg).act({k: v[0] for k, v in raw.items()})
    a2 = export_policy(model2, venv2, cfg2).act({k: v[0] for k, v in raw.items()})
    np.testing.assert_allclose(a1, a2, atol=1e-5)


def test_interrupted_save_leaves_the_previous_checkpoint_loadable(tmp_path, monkeypatch):
    cfg, venv, model = _model()
    save_checkpoint(tmp_path, model, venv, cfg, {"epoch": 1, "env_steps": 0})
    good = (tmp_path / CHECKPOINT).read_bytes()

    def crash(obj, f, *a, **k):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(th, "save", crash)
    with pytest.raises(OSError):
        save_checkpoint(tmp_path, model, venv, cfg, {"epoch": 2, "env_steps": 0})
    monkeypatch.undo()
    assert (tmp_path / CHECKPOINT).read_bytes() == good
    assert load_checkpoint(tmp_path)["state"] == '{"epoch": 1, "env_steps": 0}'
    # a second save keeps the first as the previous one; a truncated newest falls back to it
    save_checkpoint(tmp_path, model, venv, cfg, {"epoch": 2, "env_steps": 0})
    assert (tmp_path / PREVIOUS_CHECKPOINT).read_bytes() == good
    data = (tmp_path / CHECKPOINT).read_bytes()
    (tmp_path / CHECKPOINT).write_bytes(data[: len(data) // 2])
    payload = load_checkpoint(tmp_path)
    assert payload is not None and payload["path"].endswith(PREVIOUS_CHECKPOINT)


def test_checkpoint_loading_never_unpickles_code(tmp_path):
    sentinel = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(sentinel), "w"))

    th.save({"format": "efold-checkpoint-1", "x": Evil()}, tmp_path / CHECKPOINT)
    assert load_checkpoint(tmp_path) is None
    assert not sentinel.exists()


def test_short_real_training_run_and_resume(tmp_path):
    cfg = TrainConfig(**{**TINY, "epochs": 1, "reward": "sparse"})
    result = train(cfg, tmp_path, progress=False)
    assert result.epochs == 1 and result.env_steps >= cfg.steps_per_epoch
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    assert len(rows) == 1
    for key in ("actor_loss", "critic_loss", "success_01", "success_005", "standard_success"):
        assert math.isfinite(float(rows[0][key]))
    assert 0.0 <= float(rows[0]["success_01"]) <= 1.0
    from efold_lib.policies import load_policy

    policy = load_policy(tmp_path / "policy")
    from efold_lib.env import make_env

    obs, _ = make_env("sparse").reset(seed=0)
    action = policy.act(obs)
    assert action.shape == (20,) and np.all(np.abs(action) <= 1.0)
    # resume to a second epoch: the step count continues
    cfg.epochs = 2
    again = train(cfg, tmp_path, progress=False)
    assert again.epochs == 2 and again.env_steps > result.env_steps
    assert len(list(csv.DictReader(open(tmp_path / "progress.csv")))) == 2


def test_a_staged_run_keeps_its_replay_buffer(tmp_path, capsys):
    from efold_lib.train import REPLAY, load_replay_buffer

    cfg = TrainConfig(**{**TINY, "epochs": 3, "reward": "sparse", "eval_every": 3})
    first = train(cfg, tmp_path, progress=False, max_minutes=0.0)  # stops after one epoch: a stage
    assert first.epochs == 1 and (tmp_path / REPLAY).exists()
    with np.load(tmp_path / REPLAY, allow_pickle=False) as z:
        saved_actions = z["actions"].copy()
        assert int(z["meta"][0]) == first.env_steps and len(saved_actions) == first.env_steps
    # the buffer a resumed model gets is the one the stage left, transition for transition
    cfg_, venv, model = _model(**{"epochs": 3, "reward": "sparse"})
    assert load_replay_buffer(tmp_path, model, first.env_steps) == first.env_steps
    np.testing.assert_array_equal(model.replay_buffer.actions[: first.env_steps], saved_actions)
    assert model.replay_buffer.pos == first.env_steps
    # a buffer from another step is not used with this checkpoint
    assert load_replay_buffer(tmp_path, model, first.env_steps + 1) == 0
    capsys.readouterr()
    second = train(cfg, tmp_path, progress=False, max_minutes=0.0)
    assert second.epochs == 2
    assert f"{first.env_steps} transitions restored" in capsys.readouterr().out
    assert json.loads((tmp_path / "config.json").read_text())["keep_buffer"] is True
    # a damaged buffer file is reported and ignored: the run goes on with an empty buffer
    (tmp_path / REPLAY).write_bytes(b"not a zip")
    third = train(cfg, tmp_path, progress=False)
    assert third.epochs == 3
    out = capsys.readouterr().out
    assert "cannot be used" in out and "replay buffer: empty" in out
    side = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert "restored at 1 and lost at 1" in side["metadata"]["replay_buffer_note"]


def test_a_stop_file_ends_the_stage_cleanly(tmp_path, capsys):
    from efold_lib.train import REPLAY, STOP, read_checkpoint

    cfg = TrainConfig(**{**TINY, "epochs": 3, "reward": "sparse", "eval_every": 3})
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / STOP).touch()
    first = train(cfg, tmp_path, progress=False)
    assert first.epochs == 1 and (tmp_path / REPLAY).exists() and not (tmp_path / STOP).exists()
    assert "asked for it" in capsys.readouterr().out
    # the next stage runs to the end (the file was used up), here with a lower learning rate, which the optimisers take
    cfg.learning_rate = 3e-4
    assert train(cfg, tmp_path, progress=False).epochs == 3
    assert "learning_rate 0.001 -> 0.0003" in capsys.readouterr().out
    opts = read_checkpoint(tmp_path / CHECKPOINT)["optimizers"]
    assert [o["param_groups"][0]["lr"] for o in opts.values()] == [3e-4, 3e-4]


def test_cli_train_passes_the_learning_rate_batch_and_keep_top(tmp_path, monkeypatch):
    import efold_lib.train as tr
    from efold_lib.cli import main

    seen = []
    monkeypatch.setattr(tr, "sweep", lambda configs, *a, **k: seen.extend(configs) or [])
    assert (
        main(
            [
                "train",
                "--reward",
                "sparse",
                "--seed",
                "0",
                "1",
                "--out",
                str(tmp_path),
                "--learning-rate",
                "3e-4",
                "--keep-top",
                "0",
                "--batch-size",
                "1024",
                "--no-progress",
            ]
        )
        == 0
    )
    assert [(c.seed, c.learning_rate, c.keep_top, c.batch_size) for c in seen] == [
        (0, 3e-4, 0, 1024),
        (1, 3e-4, 0, 1024),
    ]
    assert main(["train", "--out", str(tmp_path), "--learning-rate", "-1"]) == 2
    assert main(["train", "--out", str(tmp_path), "--batch-size", "0"]) == 2
    seen.clear()
    assert main(["train", "--reward", "sparse", "--out", str(tmp_path), "--action-l2", "3", "--no-progress"]) == 0
    assert [c.action_l2 for c in seen] == [3.0]
    for bad in ("-1", "nan", "inf", "x"):
        assert main(["train", "--out", str(tmp_path), "--action-l2", bad]) == 2
    seen.clear()
    assert (
        main(
            [
                "train",
                "--reward",
                "dense",
                "--out",
                str(tmp_path),
                "--dense-scale",
                "0.5",
                "--dense-bonus",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    assert [(c.dense_scale, c.dense_bonus, c.goal_stats) for c in seen] == [(0.5, 0.0, "her")]
    seen.clear()
    assert (
        main(["train", "--reward", "sparse", "--out", str(tmp_path), "--goal-stats", "desired", "--no-progress"]) == 0
    )
    assert [c.goal_stats for c in seen] == ["desired"]
    seen.clear()
    assert main(["train", "--reward", "sparse", "--out", str(tmp_path), "--no-progress"]) == 0
    assert main(["train", "--reward", "sparse", "--out", str(tmp_path), "--drop-fails", "off", "--no-progress"]) == 0
    assert [c.drop_fails for c in seen] == [True, False]
    assert main(["train", "--out", str(tmp_path), "--drop-fails", "maybe"]) == 2
    seen.clear()
    assert (
        main(["train", "--reward", "sparse", "--out", str(tmp_path), "--sparse-threshold", "0.05", "--no-progress"])
        == 0
    )
    assert [c.sparse_threshold for c in seen] == [0.05]
    assert main(["train", "--out", str(tmp_path), "--sparse-threshold", "0"]) == 2
    seen.clear()
    assert main(["train", "--reward", "sparse", "--out", str(tmp_path), "--goals", "mixed", "--no-progress"]) == 0
    assert (
        main(
            [
                "train",
                "--reward",
                "sparse",
                "--out",
                str(tmp_path),
                "--goals",
                "mixed",
                "--human-fraction",
                "0.25",
                "--no-progress",
            ]
        )
        == 0
    )
    assert [(c.human_goals, c.human_fraction) for c in seen] == [(True, 0.5), (True, 0.25)]
    assert main(["train", "--out", str(tmp_path), "--goals", "mixed", "--human-fraction", "2"]) == 2
    assert main(["train", "--out", str(tmp_path), "--human-fraction", "0.5"]) == 2  # needs --goals mixed
    seen.clear()
    assert (
        main(
            [
                "train",
                "--reward",
                "sparse",
                "--out",
                str(tmp_path),
                "--goals",
                "mixed",
                "--human-max-speed",
                "3",
                "--no-progress",
            ]
        )
        == 0
    )
    assert [c.human_max_speed for c in seen] == [3.0]
    assert main(["train", "--out", str(tmp_path), "--goals", "upstream", "--human-max-speed", "3"]) == 2
    for bad in ("0", "-1", "nan", "fast"):
        assert main(["train", "--out", str(tmp_path), "--human-max-speed", bad]) == 2
    assert main(["train", "--out", str(tmp_path), "--dense-scale", "0"]) == 2
    assert main(["train", "--out", str(tmp_path), "--dense-bonus", "nan"]) == 2


def test_a_checkpoint_from_before_kept_buffers_counts_every_resume_as_lost(tmp_path):
    import os

    from efold_lib.train import REPLAY, _atomic_torch_save, payload_digest, read_checkpoint

    cfg = TrainConfig(**{**TINY, "epochs": 2, "reward": "sparse", "eval_every": 2})
    train(cfg, tmp_path, progress=False, max_minutes=0.0)
    path = tmp_path / CHECKPOINT  # make it look like an old one: 3 stages, no buffer count, no buffer file
    p = read_checkpoint(path)
    st = json.loads(p["state"])
    st.pop("buffer_losses")
    st["stages"] = 3
    p["state"] = json.dumps(st)
    p.pop("path")
    p["sha256"] = payload_digest(p)
    _atomic_torch_save(p, tmp_path / "old.pt")
    os.replace(tmp_path / "old.pt", path)
    (tmp_path / REPLAY).unlink()
    train(cfg, tmp_path, progress=False)
    state = json.loads(read_checkpoint(path)["state"])
    assert state["stages"] == 4 and state["buffer_losses"] == 3


def test_keep_top_keeps_the_best_validated_epochs_only(tmp_path):
    from efold_lib.policies import load_policy
    from efold_lib.train import TOP, _keep_top

    cfg, venv, model = _model()
    policy = export_policy(model, venv, cfg)
    venv.close()
    rows = []
    for epoch, success in [(1, 0.2), (2, 0.6), (3, 0.4), (4, 0.6), (5, 0.1)]:
        rows.append({"epoch": epoch, "success_01": success, "success_005": 0.0, "drops": 0})
        _keep_top(tmp_path / TOP, policy, {"epoch": epoch, "note": "x"}, rows, k=2)
    kept = sorted(d.name for d in (tmp_path / TOP).iterdir())
    assert kept == ["epoch_0002", "epoch_0004"]  # the two 0.6 epochs; 0.2 and 0.4 were kept, then pushed out
    # rows of epochs without a kept policy (a run from before keep_top, a fork's parent) do not crowd new ones out
    fresh = tmp_path / "fork"
    old_rows = [{"epoch": e, "success_01": 0.9, "success_005": 0.5, "drops": 0} for e in (1, 2, 3)]
    _keep_top(
        fresh, policy, {"epoch": 4}, old_rows + [{"epoch": 4, "success_01": 0.3, "success_005": 0.1, "drops": 1}], k=2
    )
    assert [d.name for d in fresh.iterdir()] == ["epoch_0004"]
    assert load_policy(tmp_path / TOP / "epoch_0004").metadata["metadata"]["epoch"] == 4


def test_a_run_keeps_its_top_epochs(tmp_path):
    from efold_lib.train import TOP

    cfg = TrainConfig(**{**TINY, "epochs": 2, "reward": "sparse", "keep_top": 1})
    train(cfg, tmp_path, progress=False)
    assert len(list((tmp_path / TOP).glob("epoch_*"))) == 1
    assert TrainConfig.from_json({"reward": "sparse"}).keep_top == 5  # runs from before the field keep 5 from now on


def test_resume_refuses_a_different_run(tmp_path):
    train(TrainConfig(**{**TINY, "epochs": 1, "cycles_per_epoch": 1, "reward": "sparse"}), tmp_path, progress=False)
    with pytest.raises(ValueError, match="holds a run"):
        train(TrainConfig(**{**TINY, "epochs": 2, "reward": "dense"}), tmp_path, progress=False)


def test_config_validation():
    with pytest.raises(ValueError):
        TrainConfig(reward="medium").validate()
    with pytest.raises(ValueError):
        TrainConfig(algo="ppo").validate()
    cfg = TrainConfig(hidden=(64, 64))
    assert TrainConfig.from_json(cfg.to_json()) == cfg


def test_tqc_recipe_builds_and_steps():
    cfg, venv, model = _model(algo="tqc", learning_starts=100)
    model.learn(total_timesteps=200)
    policy = export_policy(model, venv, cfg)
    raw = venv.get_original_obs()
    a = policy.act({k: v[0] for k, v in raw.items()})
    assert a.shape == (20,) and np.all(np.isfinite(a))
    assert isinstance(model, type(model)) and not isinstance(model, EfoldDDPG)


def test_training_table_reads_the_curves(tmp_path):
    from efold_lib.train import PROGRESS_FIELDS, _write_progress, training_table

    rows = [
        {
            "epoch": 1,
            "env_steps": 10000,
            "wall_clock_s": 3600.0,
            "success_01": 0.2,
            "success_005": 0.1,
            "drops": 3,
            "standard_success": 0.3,
        },
        {
            "epoch": 2,
            "env_steps": 20000,
            "wall_clock_s": 7200.0,
            "success_01": 0.1,
            "success_005": 0.05,
            "drops": 1,
            "standard_success": 0.4,
        },
    ]
    _write_progress(tmp_path / "ddpg_dense_seed7.csv", rows)
    table = training_table(tmp_path).splitlines()
    assert len(table) == 3 and set(PROGRESS_FIELDS) >= {"epoch", "env_steps"}
    assert table[2] == "| ddpg_dense_seed7 | 2 | 20,000 | 2.00 | 3 | 0.10 (0.20) | 0.05 | 1 | 0.40 (0.40) | - | - | - |"
    _write_progress(
        tmp_path / "ddpg_dense_seed7.csv", rows + [dict(rows[1], epoch=3, wall_clock_s=9000.0, success_01=0.6)]
    )
    assert (
        training_table(tmp_path).splitlines()[2].endswith("| 2.50 | 2.50 | - |")
    )  # first reached 0.25 and 0.5 at 2.5 h


def test_seed_table_compares_the_seeds_of_a_variant_at_one_epoch(tmp_path):
    from efold_lib.train import _write_progress, seed_table

    def curve(name, successes, drops=0):
        _write_progress(
            tmp_path / f"{name}.csv",
            [
                {
                    "epoch": 2 * (i + 1),
                    "env_steps": 20000 * (i + 1),
                    "wall_clock_s": 1800.0 * (i + 1),
                    "success_01": s,
                    "success_005": 0.0,
                    "drops": drops,
                    "standard_success": s / 2,
                }
                for i, s in enumerate(successes)
            ],
        )

    curve("ddpg_sparse_seed0", [0.1, 0.5, 0.4, 0.9])  # longer: only its epoch-4 row counts
    curve("ddpg_sparse_seed1", [0.3, 0.2], drops=2)
    curve("ddpg_sparse_seed2", [0.2])  # too short for epoch 4
    curve("ddpg_dense_seed0_recipe_clip", [0.0, 0.1])
    curve("tqc_dense_seed3", [0.05])
    curve("ddpg_sparse_seed0_lr3e-04", [0.1, 0.5, 0.3])  # forked at epoch 4: its row there is the parent's
    curve("ddpg_sparse_seed0_upstream_goals", [0.1, 0.6])  # forked at epoch 2: its own row at epoch 4
    curve("paper-sparse-seed0", [0.15, 0.45])  # a recipe's runs: <recipe>-seed<S>
    curve("paper-sparse-seed1", [0.25, 0.65])
    curve("paper-sparse-collectorprocess-seed0", [0.2, 0.55])  # an override that renames: its own variant
    lines = seed_table(4, tmp_path).splitlines()
    rows = {line.split(" | ")[0][2:]: line for line in lines[2:]}
    assert set(rows) == {
        "ddpg_sparse",
        "ddpg_dense_recipe_clip",
        "ddpg_sparse_upstream_goals",
        "paper-sparse",
        "paper-sparse-collectorprocess",
    }  # tqc: too short
    assert rows["paper-sparse"].startswith("| paper-sparse | 0, 1 | 0.55 (0.45-0.65) | 0.55 (0.45-0.65) |")
    assert rows["ddpg_sparse_upstream_goals"].startswith("| ddpg_sparse_upstream_goals | 0 | 0.60 (0.60-0.60) |")
    assert rows["ddpg_sparse"] == (
        "| ddpg_sparse | 0, 1 | 0.35 (0.20-0.50) | 0.40 (0.30-0.50) | 0.17 | 2 | 1.00 | seed 2 (2) |"
    )
    assert rows["ddpg_dense_recipe_clip"].startswith("| ddpg_dense_recipe_clip | 0 | 0.10 (0.10-0.10) |")


def test_window_table_compares_runs_over_the_same_epochs(tmp_path):
    from efold_lib.train import _write_progress, window_table

    def curve(name, successes, drops, seconds_per_epoch):
        _write_progress(
            tmp_path / f"{name}.csv",
            [
                {
                    "epoch": 2 * (i + 1),
                    "env_steps": 20000 * (i + 1),
                    "wall_clock_s": seconds_per_epoch * 2 * (i + 1),
                    "success_01": s,
                    "success_005": s / 2,
                    "drops": drops,
                    "standard_success": s,
                }
                for i, s in enumerate(successes)
            ],
        )

    curve("fork", [0.9, 0.2, 0.4, 0.6], drops=1, seconds_per_epoch=240.0)
    curve("control", [0.9, 0.5, 0.7, 0.3], drops=0, seconds_per_epoch=120.0)
    lines = window_table(4, 8, ["fork", "control"], tmp_path).splitlines()
    assert lines[2] == "| fork | 3 | 0.40 (0.20-0.60) | 0.20 | 3 | 240 |"  # epoch 2 lies outside the window
    assert lines[3] == "| control | 3 | 0.50 (0.30-0.70) | 0.25 | 0 | 120 |"
    with pytest.raises(ValueError, match="no validation in epochs 10-12"):
        window_table(10, 12, ["fork"], tmp_path)
    with pytest.raises(KeyError):
        window_table(4, 8, ["missing"], tmp_path)
    assert len(window_table(10, 12, directory=tmp_path).splitlines()) == 2  # default: only curves in the window


# ---------------------------------------------------------------------------- scaling out
def test_subproc_vec_env_collects_the_cycle_in_parallel_processes():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    cfg, venv, model = _model(n_envs=2, learning_starts=50)
    try:
        assert isinstance(venv.venv, SubprocVecEnv) and venv.num_envs == 2
        model.learn(total_timesteps=2 * cfg.episode_steps * 2, progress_bar=False)
        assert model.num_timesteps == 200  # two cycles of one episode per process
        assert model._n_updates == 2 * cfg.gradient_steps_per_cycle  # 40 per cycle, as with one process
    finally:
        venv.close()
    with pytest.raises(ValueError, match="multiple of n_envs"):
        TrainConfig(n_envs=3).validate()


def test_local_sweep_trains_every_reward_and_seed_in_a_process_pool(tmp_path):
    from efold_lib.train import sweep

    cfgs = [TrainConfig(**{**TINY, "epochs": 1, "reward": r, "seed": s}) for r in ("sparse", "dense") for s in (0, 1)]
    results = sweep(cfgs, tmp_path, workers=2)
    assert [(r["reward"], r["seed"]) for r in results] == [("sparse", 0), ("sparse", 1), ("dense", 0), ("dense", 1)]
    for r in results:
        assert r["epochs"] == 1 and (tmp_path / f"ddpg-{r['reward']}-seed{r['seed']}" / "checkpoint.pt").exists()
    # the seeds really differ
    a = (tmp_path / "ddpg-sparse-seed0" / "progress.csv").read_text().splitlines()[1]
    b = (tmp_path / "ddpg-sparse-seed1" / "progress.csv").read_text().splitlines()[1]
    assert a.split(",")[-3:-1] != b.split(",")[-3:-1]  # losses


def test_ray_sweep_on_one_local_node(tmp_path):
    pytest.importorskip("ray")
    from efold_lib.train import sweep

    cfgs = [TrainConfig(**{**TINY, "epochs": 1, "reward": "sparse", "seed": s}) for s in (0, 1)]
    results = sweep(cfgs, tmp_path, workers=2, engine="ray")
    assert [r["seed"] for r in results] == [0, 1] and all(r["epochs"] == 1 for r in results)


def test_unknown_engine_is_refused(tmp_path):
    from efold_lib.train import sweep

    with pytest.raises(ValueError, match="unknown engine"):
        sweep([TrainConfig(**{**TINY, "epochs": 1})], tmp_path, engine="spark")


def test_numpy_rollout_actor_gives_the_torch_actions():
    cfg, venv, model = _model(learning_starts=50)
    try:
        model.learn(total_timesteps=150, progress_bar=False)  # some updates: non-trivial weights
        obs = venv.reset()
        fast, _ = model.predict(obs)
        slow, _ = DDPG.predict(model, obs)  # SB3's torch path
        np.testing.assert_allclose(fast, slow, atol=1e-5)
        before = model._numpy_actor()
        model.train(gradient_steps=1, batch_size=16)
        assert model._numpy_actor() is not before  # refreshed after an update
        np.testing.assert_allclose(model.predict(obs)[0], DDPG.predict(model, obs)[0], atol=1e-5)
    finally:
        venv.close()


def test_ship_copies_the_policy_and_its_curve(tmp_path, monkeypatch):
    import efold_lib.train as tr
    import efold_lib.training.sweeps as sweeps
    from efold_lib.policies import load_policy

    monkeypatch.setattr(sweeps, "POLICIES_DIR", tmp_path / "policies")
    monkeypatch.setattr(sweeps, "TRAINING_DIR", tmp_path / "training")
    (tmp_path / "policies").mkdir()
    run = tmp_path / "run"
    train(TrainConfig(**{**TINY, "epochs": 1, "reward": "sparse"}), run, progress=False)
    dest = tr.ship(run, "mine")
    assert dest == tmp_path / "policies" / "mine" and load_policy(dest).metadata["metadata"]["epoch"] == 1
    # TINY's batch is not the recipe's; the goal normaliser takes in HER's goals; a drop fails every goal
    curve = tmp_path / "training" / f"ddpg_sparse_seed0_bs{TINY['batch_size']}_her_gstats_dropfail.csv"
    assert curve.read_text() == (run / "progress.csv").read_text()
    with pytest.raises(FileNotFoundError):
        tr.ship(run, "other", which="top/epoch_9999")


def test_the_return_clip_diagnostic():
    """Sparse returns always fit the recipe's clip; the dense reward's go past it, and the shares say how often."""
    import numpy as np

    from efold_lib.policies import ZeroPolicy
    from efold_lib.training.diagnostics import return_clip_shares

    sparse = return_clip_shares(ZeroPolicy(), reward="sparse", episodes=2, steps=100)
    assert sparse["share_above_0"] == 0.0 and sparse["share_below_floor"] == 0.0  # r in [-1, 0], 100 steps: >= -43.4
    assert sparse["floor"] == pytest.approx(-50.0) and -1.0 <= sparse["mean_reward"] <= 0.0
    dense = return_clip_shares(ZeroPolicy(), reward="dense", episodes=2, steps=100)
    assert 0.0 <= dense["share_above_0"] <= 1.0 and 0.0 <= dense["share_below_floor"] <= 1.0
    assert dense["mean_reward"] < 0 and np.isfinite(dense["mean_return"])
    with pytest.raises(ValueError):
        return_clip_shares(ZeroPolicy(), gamma=1.0)


def test_spread_check_counts_the_epochs_inside_the_seeds_range(tmp_path):
    from efold_lib.train import _write_progress, spread_check

    def curve(name, pairs):
        _write_progress(
            tmp_path / f"{name}.csv",
            [
                {
                    "epoch": e,
                    "env_steps": 10000 * e,
                    "wall_clock_s": 60.0 * e,
                    "success_01": s,
                    "success_005": s,
                    "drops": 0,
                    "standard_success": s,
                }
                for e, s in pairs
            ],
        )

    curve("seed0", [(2, 0.1), (4, 0.3), (6, 0.5), (8, 0.6)])
    curve("seed1", [(2, 0.2), (4, 0.4), (6, 0.4), (8, 0.7)])
    curve("new", [(2, 0.15), (4, 0.2), (6, 0.45), (8, 0.9), (10, 0.1)])  # epoch 10: no seed has it
    out = spread_check("new", ["seed0", "seed1"], 1, 10, tmp_path)
    assert (out["epochs"], out["inside"], out["below"], out["above"]) == (4, 2, 1, 1)
    assert out["chance_inside"] == pytest.approx(1 / 3)  # a third seed lands between two with probability 1/3
    assert out["rows"][1] == (4, 0.2, 0.3, 0.4)
    assert out["mean_candidate"] == pytest.approx((0.15 + 0.2 + 0.45 + 0.9) / 4)
    assert out["mean_seeds"] == pytest.approx((0.15 + 0.35 + 0.45 + 0.65) / 4)
    assert spread_check("new", ["seed0"], 3, 6, tmp_path)["inside"] == 0  # 0.2 < 0.3 and 0.45 < 0.5
    with pytest.raises(ValueError, match="share no validated epoch"):
        spread_check("new", ["seed0"], 9, 10, tmp_path)
    with pytest.raises(KeyError, match="no training curve 'gone'"):
        spread_check("gone", ["seed0"], 1, 10, tmp_path)


def test_jumping_held_goals_replace_upstreams_held_goal_in_their_share_and_leave_other_runs_alone():
    from efold_lib.env import make_env
    from efold_lib.goal_trajectories import SequentialGoals

    def sources(**kw):
        """The goal source of each of 12 seeded resets (None: upstream's held goal) and the reset's goal angle."""
        env = HumanGoalCurriculum(make_env("sparse", max_steps=50, terminate_on_drop=False), **kw)
        out = []
        seen = []
        original = env.env.reset

        def spy(*, seed=None, options=None):
            if seed is None:  # not the call that only seeds the generator
                seen.append((options or {}).get("goal_source"))
            return original(seed=seed, options=options)

        env.env.reset = spy
        env.reset(seed=3)
        for _ in range(11):
            obs, _ = env.reset()
            out.append(float(obs["desired_goal"][6]))
        env.close()
        return seen, out

    jumps, _ = sources(human_fraction=0.0, jump_fraction=1.0)
    assert all(isinstance(s, SequentialGoals) and len(s.angles) >= 2 for s in jumps)  # every held episode jumps
    half, _ = sources(human_fraction=0.5, jump_fraction=0.5)
    kinds = {type(s).__name__ for s in half}
    assert kinds == {"HumanLike", "SequentialGoals", "NoneType"}  # all three kinds in 12 episodes
    # jump_fraction 0 draws nothing more (runs before the option keep their episodes): any share above 0 draws once
    # per held episode, which shifts every later episode's goal even when no episode jumps
    tiny = sources(human_fraction=0.5, jump_fraction=1e-12)
    assert {type(s).__name__ for s in tiny[0]} == {"HumanLike", "NoneType"}  # no jump at that share
    assert tiny[1] != sources(human_fraction=0.5, jump_fraction=0.0)[1] == sources(human_fraction=0.5)[1]


def test_jump_fraction_is_checked():
    for bad in (dict(jump_fraction=1.5), dict(jump_fraction=-0.1), dict(jump_fraction=0.5, human_fraction=1.0)):
        with pytest.raises(ValueError, match="jump_fraction"):
            TrainConfig(**bad).validate()
    TrainConfig(jump_fraction=0.5, human_fraction=0.5).validate()
