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


WARM_START_EPOCH = dict(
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
"""Overrides for one tiny epoch of a fine-tune from best's run: its warm start, one validation, one kept epoch."""


@pytest.mark.parametrize(
    "recipe",
    [
        "efold-anticipate",
        "efold-anticipate-gain",
        "efold-anticipate-lead",
        "efold-anticipate-softlead",
        "efold-anticipate-lowpenalty",
        "efold-anticipate-heldsteps",
        "efold-anticipate-slowgoals",
        "efold-anticipate-lead-realgoals",
        "efold-anticipate-softlead-realgoals",
        "efold-anticipate-lead-path",
        "efold-anticipate-softlead-path",
        "efold-anticipate-softlead-progress",
        "efold-anticipate-softlead-realgoals-progress",
        "efold-anticipate-softlead-long",
    ],
)
def test_an_anticipate_run_starts_from_its_parent_and_validates(tmp_path, capsys, recipe):
    from efold_lib.staged import train_recipe

    ov = dict(WARM_START_EPOCH)
    res = train_recipe(recipe, 1, ov, runs_root=tmp_path / "runs", progress=False, checkpoints=tmp_path)
    assert res.epochs == 1
    assert "widened: actor.mu.0.weight" in capsys.readouterr().out
    pol = load_policy_dir(res.run_dir / "policy")
    assert pol.goal_dim == 8
    meta = json.loads((res.run_dir / "policy" / "policy.json").read_text())["metadata"]
    parent = recipes.load_recipe(recipe).settings["init_from"]
    assert meta["config"]["goal_rate"] is True and meta["config"]["init_from"] == parent
    gain = recipes.load_recipe(recipe).settings["goal_rate_gain"]
    assert meta["config"]["goal_rate_gain"] == gain and gain == (10.0 if recipe.endswith("gain") else 1.0)
    lead = (
        0.12
        if recipe.startswith("efold-anticipate-lead")
        else 0.06
        if recipe.endswith(("softlead", "penalty", "steps", "goals", "path", "progress", "long"))
        else 0.0
    )
    assert meta["config"]["reward_lead_s"] == lead
    mode = (
        "pose"
        if recipe.endswith(("realgoals", "realgoals-progress"))
        else "path"
        if recipe.endswith("path")
        else "rate"
    )
    assert meta["config"]["her_lead"] == mode
    assert meta["config"]["reward_progress"] == (1.0 if recipe.endswith("progress") else 0.0)
    bad = dict(ov, init_from="no-such-run")
    with pytest.raises(FileNotFoundError, match="no-such-run"):
        train_recipe(recipe, 2, bad, runs_root=tmp_path / "runs2", progress=False, checkpoints=tmp_path)


def test_best_long_starts_from_bests_lineage_with_its_seven_goal_entries(tmp_path, capsys):
    """``efold-best-long`` fine-tunes best's lineage as it is: no rate input to widen, no reward lead."""
    from efold_lib.staged import train_recipe

    ov = dict(WARM_START_EPOCH, episodes_per_cycle=1, episode_steps=40)  # one episode per cycle, as the recipe
    res = train_recipe("efold-best-long", 1, ov, runs_root=tmp_path / "runs", progress=False, checkpoints=tmp_path)
    assert res.epochs == 1 and "(widened: nothing)" in capsys.readouterr().out
    assert load_policy_dir(res.run_dir / "policy").goal_dim == 7
    cfg = json.loads((res.run_dir / "policy" / "policy.json").read_text())["metadata"]["config"]
    assert cfg["goal_rate"] is False and cfg["reward_lead_s"] == 0.0 and cfg["episode_steps"] == 40
    assert cfg["init_from"] == "ddpg-sparse-seed1-mixed-goals0.5-her-gstats-dropfail-thr0.05-lr1e-04-al21.5"


def test_the_safety_layer_sends_the_goals_rate():
    from efold_lib.teleop.safety import SafetyLayer

    v = 1.2  # rad/s, a ramp the layer passes through
    s = SafetyLayer(max_rate=3.0, blend_s=0.0)
    outs = [s.update(v * k * DT, k * DT, 0.0) for k in range(12)]
    assert outs[0].rate == 0.0  # one command: no slope yet
    assert all(o.rate == pytest.approx(v) for o in outs[2:])  # least squares through the last 4 commands
    # a measured rate (a gyro) is sent as it is while the goal follows the command
    assert s.update(v * 12 * DT, 12 * DT, 0.0, rate=0.7).rate == pytest.approx(0.7)
    assert s.update(v * 13 * DT, 13 * DT, 0.0, rate=float("nan")).rate == pytest.approx(v)  # bad rate: the slope
    # the rate limit shapes the goal: the rate is the goal's own motion, never above max_rate
    jump = s.update(2.0, 14 * DT, 0.0, rate=40.0)
    assert jump.limited and jump.rate == pytest.approx(3.0)
    # HOLD (stale data) and e-stop send 0
    assert s.update(2.0, 15 * DT, 0.0, stale=True).rate == 0.0
    s.estop(0.0)
    assert s.update(2.0, 16 * DT, 0.0).rate == 0.0


def test_the_imu_reports_its_gyro_rate_and_the_loop_passes_it_to_the_env():
    from efold_lib.sensors.imu import SimulatedImu, ideal_spec
    from efold_lib.teleop.loop import TeleopLoop
    from efold_lib.teleop.sources import SensorSource

    imu = SimulatedImu(ideal_spec(), seed=0)
    rates = [imu.read(1.5 * k * DT, k * DT).extra["rate"] for k in range(10)]
    assert rates[0] == 0.0 and rates[-1] == pytest.approx(1.5, rel=1e-6)

    class Ramp:
        def angle(self, t: float) -> float:
            return 1.5 * t

    env = make_env("dense", max_steps=None, goal_rate=True)
    loop = TeleopLoop(_rate_policy(), SensorSource(SimulatedImu(ideal_spec(), seed=0), Ramp()), env=env, seed=0)
    loop.reset(seed=0, initial_angle=0.0)
    sent = []
    for _ in range(20):
        loop.step()
        sent.append(loop.obs["desired_goal"][7])
    assert loop.obs["desired_goal"].shape == (8,)
    assert sent[3] != pytest.approx(1.5, rel=1e-3)  # the first 0.5 s blend in from the block: the goal's own motion
    assert sent[-1] == pytest.approx(1.5, rel=1e-3)  # then the gyro's rate
    env.close()


def test_lead_policy_and_delay():
    from efold_lib.evaluation.anticipation import LeadPolicy, delay_steps, policy_from_spec

    g = np.sin(0.1 * np.arange(300))
    for lag in (0, 3, -2):
        assert delay_steps(np.sin(0.1 * (np.arange(300) - lag)), g) == pytest.approx(lag, abs=0.05)
    assert delay_steps(np.sin(0.1 * (np.arange(300) - 2.5)), g) == pytest.approx(2.5, abs=0.1)
    with pytest.raises(ValueError):
        delay_steps(g[:50], g[:50])

    seen = []
    inner = type("Inner", (), {"act": lambda self, obs: seen.append(obs["desired_goal"]) or np.zeros(20)})()
    lead = LeadPolicy(inner, 0.2, max_lead=0.5)
    env = make_env("sparse", goal_rate=True)
    env.reset(seed=0)
    obs = env.set_goal(1.0, rate=2.0)
    lead.act(obs)
    assert seen[-1].shape == (8,) and float(quat_yaw(seen[-1][3:7])) == pytest.approx(1.0 + 0.4)
    assert seen[-1][7] == pytest.approx(2.0)  # the rate is passed on, for a policy with the rate input
    lead.act(env.set_goal(1.0, rate=-10.0))
    assert float(quat_yaw(seen[-1][3:7])) == pytest.approx(1.0 - 0.5)  # capped at max_lead
    # a goal past +-pi: the env writes it with w < 0; the shown goal keeps that hemisphere (a network reads q and -q
    # as different inputs), exactly the goal itself at zero rate
    far = env.set_goal(3.6, rate=0.0)
    assert far["desired_goal"][3] < 0
    lead.act(far)
    np.testing.assert_allclose(seen[-1][3:7], far["desired_goal"][3:7], atol=1e-12)
    lead.act(env.set_goal(3.6, rate=1.0))
    assert float(np.dot(seen[-1][3:7], far["desired_goal"][3:7])) > 0.97  # turned 0.2 rad, same hemisphere
    assert float(quat_yaw(seen[-1][3:7])) == pytest.approx(3.8 - 2 * math.pi)
    with pytest.raises(ValueError, match="goal_rate=True"):
        lead.act(make_env("sparse").reset(seed=0)[0])
    assert policy_from_spec("best+lead0.24").name == "best+lead0.24"
    env.close()


def test_the_self_tuning_lead_measures_the_hands_lag_per_trial_and_shortens_it():
    """``best+autolead`` on a Table II sinusoid: the lead is the lag estimated online (the safety layer's estimator),
    it starts again in every trial, so a trial run twice gives the same record, and it shortens the block's lag."""
    from efold_lib.evaluation.anticipation import AutoLeadPolicy, delay_steps, policy_from_spec
    from efold_lib.evaluation.rollouts import rollout
    from efold_lib.evaluation.trials import resolve_policy
    from efold_lib.goals import Sinusoid

    auto = policy_from_spec("best+autolead")
    assert isinstance(auto, AutoLeadPolicy) and auto.name == "best+autolead" and auto.lead_s == 0.0
    plain = rollout(resolve_policy("best"), Sinusoid(1.0, 0.05), 400, seed=3)
    first = rollout(auto, Sinusoid(1.0, 0.05), 400, seed=3)
    estimate = auto.lag.lag_s
    assert 0.04 < estimate < 0.4 and auto.lag.updates >= 8  # a first window after 100 steps, then one a second
    again = rollout(auto, Sinusoid(1.0, 0.05), 400, seed=3)
    assert np.array_equal(first.angle, again.angle) and auto.lag.lag_s == estimate
    # the first 100 steps are the plain policy's (no estimate yet), then the lead takes over
    assert np.array_equal(first.actions[:100], plain.actions[:100])
    late = slice(200, 400)
    lag_plain, lag_auto = (delay_steps(r.angle[late], r.goal[late]) for r in (plain, first))
    assert lag_plain > 1.0 and abs(lag_auto) < lag_plain - 1.0
    with pytest.raises(ValueError, match="one observation at a time"):
        auto.act({"desired_goal": np.zeros((2, 8)), "achieved_goal": np.zeros((2, 8))})


def test_the_leash_holds_the_goal_shown_near_the_block_on_the_side_the_goal_went():
    """``+leashR``: the safety layer's goal leash (one function, :func:`~efold_lib.teleop.safety.leash_target`) on the
    goal a policy is shown, after the lead, both angles unwrapped over the episode."""
    from efold_lib.evaluation.anticipation import AutoLeadPolicy, LeadPolicy, policy_from_spec
    from efold_lib.teleop.safety import leash_target

    assert leash_target(0.4, 0.0, 1.5) == (0.4, False)
    assert leash_target(3.0, 0.2, 1.5) == (pytest.approx(1.7), True)
    assert leash_target(-3.0, 0.2, 1.5) == (pytest.approx(-1.3), True)
    assert leash_target(9.0, 0.0, 0.0) == (9.0, False)  # 0: off

    seen = []
    inner = type("Inner", (), {"act": lambda self, obs: seen.append(obs["desired_goal"]) or np.zeros(20)})()
    pol = LeadPolicy(inner, 0.0, leash=1.5)
    env = make_env("sparse", goal_rate=True)
    obs, _ = env.reset(seed=0, options={"initial_angle": 0.0})
    pol.start_episode()
    b = float(quat_yaw(obs["achieved_goal"][3:7]))
    near = env.set_goal(b + 0.5, rate=1.0)
    pol.act(near)
    np.testing.assert_array_equal(seen[-1], near["desired_goal"])  # within the leash: the goal itself
    pol.act(env.set_goal(b + 3.0, rate=75.0))  # a 3 rad step
    assert float(quat_yaw(seen[-1][3:7])) == pytest.approx(b + 1.5)
    assert seen[-1][7] == pytest.approx(1.0 / DT)  # the goal shown moved 1 rad in one step: its own rate
    pol.act(env.set_goal(b + 3.6, rate=0.0))  # on past +pi: the goal is read unwrapped, the leash stays on its side
    assert float(quat_yaw(seen[-1][3:7])) == pytest.approx(b + 1.5) and seen[-1][7] == pytest.approx(0.0)
    assert pol.leashed_steps == 2
    pol.start_episode()
    assert pol.leashed_steps == 0
    with pytest.raises(ValueError, match="one observation at a time"):
        pol.act({"desired_goal": np.zeros((2, 8)), "achieved_goal": np.zeros((2, 7))})
    env.close()

    auto = policy_from_spec("best+autolead+leash1.5")
    assert isinstance(auto, AutoLeadPolicy) and auto.leash == 1.5 and auto.name == "best+autolead+leash1.5"
    only = policy_from_spec("best+leash1.5")
    assert type(only) is LeadPolicy and only.lead_s == 0.0 and only.leash == 1.5
    led = policy_from_spec("best+lead0.2+leash1")
    assert led.lead_s == 0.2 and led.leash == 1.0
    with pytest.raises(ValueError, match="leash"):
        policy_from_spec("best+leash0")


def test_the_leash_acts_on_a_large_step_and_leaves_a_small_sinusoid_alone():
    from efold_lib.evaluation.anticipation import policy_from_spec
    from efold_lib.evaluation.rollouts import rollout
    from efold_lib.evaluation.trials import resolve_policy
    from efold_lib.goals import Sinusoid, Step

    plain, leashed = resolve_policy("best"), policy_from_spec("best+leash1.5")
    a, b = (rollout(p, Sinusoid(0.5, 0.1), 100, seed=3) for p in (plain, leashed))
    assert np.array_equal(a.actions, b.actions) and leashed.leashed_steps == 0
    a, b = (rollout(p, Step(10, 3.0), 40, seed=4) for p in (plain, leashed))
    assert np.array_equal(a.actions[:10], b.actions[:10])  # before the step: the same policy
    assert 1 <= leashed.leashed_steps < 30 and not np.array_equal(a.actions[10:], b.actions[10:])


def test_the_error_gain_shows_a_multiple_of_the_error_near_the_goal_and_nothing_past_its_reach():
    """``+errK``: the goal shown is turned further by ``K`` times the block's wrapped error to the real goal, after the
    lead, held within ``ERR_GAIN_REACH`` of the block; a goal that is already that far is shown as it is."""
    from efold_lib.evaluation.anticipation import ERR_GAIN_REACH, AutoLeadPolicy, LeadPolicy, policy_from_spec

    assert ERR_GAIN_REACH == 2.0
    pol = LeadPolicy(type("Inner", (), {"act": lambda self, obs: np.zeros(20)})(), 0.0, err_gain=1.0)
    turn = pol.gain_turn(np.array([0.3, -0.3, 1.5, -1.5, 2.5, 3.1]), 0.0, np.zeros(6))
    np.testing.assert_allclose(turn, [0.3, -0.3, 0.5, -0.5, 0.0, 0.0])  # 1x the error, then held at the reach
    assert pol.gain_turn(-3.1, 0.0, 3.1) == pytest.approx(2 * math.pi - 6.2)  # across the seam: the wrapped error
    assert pol.gain_turn(0.5, 0.4, 0.0) == pytest.approx(0.5)  # after a lead: the led goal 0.9 away, then + 0.5
    assert pol.gain_turn(1.5, 0.4, 0.0) == pytest.approx(0.1)  # the led goal at 1.9: up to the reach and no farther

    seen = []
    inner = type("Inner", (), {"act": lambda self, obs: seen.append(obs["desired_goal"]) or np.zeros(20)})()
    gained = LeadPolicy(inner, 0.0, err_gain=2.0)
    env = make_env("sparse", goal_rate=True)
    obs, _ = env.reset(seed=0, options={"initial_angle": 0.0})
    b = float(quat_yaw(obs["achieved_goal"][3:7]))
    near = env.set_goal(b + 0.1, rate=0.7)
    gained.act(near)
    assert float(quat_yaw(seen[-1][3:7])) == pytest.approx(b + 0.3)  # the error shown 3x
    assert seen[-1][7] == pytest.approx(0.7)  # the real goal's rate passed on
    far = env.set_goal(b + 2.5, rate=0.0)
    gained.act(far)
    np.testing.assert_allclose(seen[-1], far["desired_goal"], atol=1e-12)  # a large step's goal: as it is
    env.close()

    auto = policy_from_spec("best+autolead+err1+leash1.5")
    assert isinstance(auto, AutoLeadPolicy) and (auto.err_gain, auto.leash) == (1.0, 1.5)
    assert auto.name == "best+autolead+err1+leash1.5"
    only = policy_from_spec("best+err0.5")
    assert type(only) is LeadPolicy and (only.lead_s, only.err_gain, only.leash) == (0.0, 0.5, 0.0)
    assert policy_from_spec("best+lead0.2+err2").err_gain == 2.0
    moving = policy_from_spec("best+autolead+err1moving0.5+leash1.5")
    assert (moving.err_gain, moving.err_moving, moving.leash) == (1.0, 0.5, 1.5)
    # only while the goal moves: none on a held goal, in proportion below 0.5 rad/s, all of it above
    np.testing.assert_allclose(moving.gain_turn(0.3, 0.0, 0.0, np.array([0.0, 0.25, -0.5, 3.0])), [0, 0.15, 0.3, 0.3])
    capped = policy_from_spec("best+err1moving0.5to3")
    assert capped.name == "best+err1moving0.5to3" and (capped.err_moving, capped.err_moving_max) == (0.5, 3.0)
    rates = np.array([0.25, 3.0, 3.1, 25.0])  # a jump's rate spike (25 rad/s for 1 rad in a step): no gain either
    np.testing.assert_allclose(capped.gain_turn(0.3, 0.0, 0.0, rates), [0.15, 0.3, 0.0, 0.0])
    for bad in ("best+err0", "best+err1moving0", "best+err1moving0.5to0.5"):
        with pytest.raises(ValueError, match="error gain"):
            policy_from_spec(bad)
    with pytest.raises(ValueError, match="err_gain"):
        LeadPolicy("best", 0.0, err_gain=float("nan"))


def test_the_error_gain_holds_a_goal_closer_and_leaves_the_autolead_measuring_the_hands_lag():
    """On a held goal, ``best+err1`` ends nearer the goal than ``best`` in the same trials; with ``+autolead`` the
    estimator is fed the led goal (before the gain), so the lag it measures is the hand's, not the gain's offset."""
    from efold_lib.evaluation.anticipation import policy_from_spec
    from efold_lib.evaluation.rollouts import rollout
    from efold_lib.evaluation.trials import resolve_policy
    from efold_lib.goals import Sinusoid, Step
    from efold_lib.metrics import wrap_angle

    plain, gained = resolve_policy("best"), policy_from_spec("best+err1")
    errs = {"plain": [], "gained": []}
    for seed in range(4):
        for key, pol in (("plain", plain), ("gained", gained)):
            r = rollout(pol, Step(10, 0.6), 100, seed=seed)
            assert not r.dropped
            errs[key].append(float(np.mean(np.abs(wrap_angle(r.angle[60:] - r.goal[60:])))))
    assert np.mean(errs["gained"]) < np.mean(errs["plain"])
    # gated on the goal's motion: on a held goal (rate 0 until the step's one-step spike) it is the plain policy
    moving = policy_from_spec("best+err1moving0.5")
    a, b = (rollout(p, Step(10, 0.6), 30, seed=0) for p in (plain, moving))
    assert np.array_equal(a.actions[:10], b.actions[:10]) and not np.array_equal(a.actions, b.actions)
    capped = policy_from_spec("best+err1moving0.5to3")  # and not on the jump's spike: the plain policy throughout
    assert np.array_equal(a.actions, rollout(capped, Step(10, 0.6), 30, seed=0).actions)
    auto = policy_from_spec("best+autolead+err1")
    r = rollout(auto, Sinusoid(1.0, 0.05), 300, seed=3)
    assert not r.dropped and 0.0 <= auto.lag.lag_s <= 0.4 and auto.lag.updates >= 3


def test_the_delay_aligned_mse_removes_a_pure_delay_and_keeps_a_shape_error():
    from efold_lib.evaluation.anticipation import delay_aligned_mse

    t = np.arange(400)
    goal = np.sin(0.1 * t)
    aligned, d = delay_aligned_mse(np.sin(0.1 * (t - 3.5)), goal)
    assert d == pytest.approx(3.5, abs=0.1) and aligned < 1e-4  # a delayed copy: nothing left after the shift
    assert float(np.mean((np.sin(0.1 * (t - 3.5)) - goal) ** 2)) > 0.05
    stroke = np.round(goal * 4) / 4  # a staircase: the same timing, a shape error the shift cannot remove
    aligned, d = delay_aligned_mse(stroke, goal)
    assert abs(d) < 0.5 and aligned == pytest.approx(float(np.mean((stroke - goal) ** 2)), rel=0.05)
    wrapped = np.angle(np.exp(1j * (3.0 * np.sin(0.05 * t) + 1.0)))  # across the +-pi seam: read unwrapped
    aligned, d = delay_aligned_mse(np.angle(np.exp(1j * (3.0 * np.sin(0.05 * (t - 2)) + 1.0))), wrapped)
    assert d == pytest.approx(2.0, abs=0.1) and aligned < 1e-3
    with pytest.raises(ValueError):
        delay_aligned_mse(goal[:40], goal[:40])


def test_lag_shape_repeats_the_sinusoid_protocols_mse_on_its_seeds():
    from efold_lib.evaluation.anticipation import lag_shape, lag_shape_markdown
    from efold_lib.evaluation.protocols import sinusoid_protocol

    rows = lag_shape("best", trials=1, seed=20_000)
    table = sinusoid_protocol("best", trials=1, seed=20_000, progress=False)
    for row, cond in zip(rows, table.conditions):
        assert (row["alpha"], row["omega"]) == (cond.alpha, cond.omega) and row["completed"] == cond.completed == 1
        assert row["mse"] == pytest.approx(cond.mse["mean"], rel=1e-12)
        assert 0 < row["aligned_mse"] <= row["mse"] and row["delay_steps"] > 0  # best trails on every cell
    md = lag_shape_markdown({"policies": {"best": rows, "efold-authors": rows}})
    ratios = " / ".join(f"{r['aligned_mse'] / r['mse']:.2f}" for r in rows)
    assert md.splitlines()[2].startswith("| best | ") and md.splitlines()[2].endswith(f"| {ratios} |")
    assert f"{rows[0]['mse']:.4f} / {rows[0]['aligned_mse']:.4f} / {rows[0]['delay_steps']:+.1f}" in md


def test_every_rollout_protocol_starts_a_policys_episode():
    """A policy with a per-episode state hears of every reset: one ``start_episode()`` per trial or episode."""
    from efold_lib.evaluation.rollouts import rollout, sequential_validation, standard_episodes
    from efold_lib.goals import Sinusoid

    class Counting:
        starts = 0

        def start_episode(self):
            self.starts += 1

        def act(self, obs):
            return np.zeros(20)

    pol = Counting()
    sequential_validation(pol, n_trials=2, n_goals=1, hold_steps=3)
    standard_episodes(pol, n_episodes=3, max_steps=3)
    rollout(pol, Sinusoid(0.5, 0.1), 3)
    assert pol.starts == 2 + 3 + 1


def test_the_motion_suite_goals():
    from efold_lib.goal_moves import MOTIONS, Chirp, Triangle, motion

    tri = Triangle(1.5, 3.0).values(200)
    assert tri.max() <= 1.5 + 1e-9 and tri.min() >= -1.5 - 1e-9
    assert np.abs(np.diff(tri)).max() == pytest.approx(3.0 * DT)
    ch = Chirp(0.6, 0.03, 0.2, 300).values(400)
    assert np.abs(np.diff(ch)).max() <= 0.6 * 0.2 + 1e-9 and np.abs(ch).max() <= 0.6
    swings = motion("swings", 1).values(300)
    assert np.abs(np.diff(swings)).max() <= 5.0 * DT + 1e-9 and np.ptp(swings) > 2.0
    seam = motion("seam", 2).values(360)
    jumps = np.diff(seam)[np.abs(np.diff(seam)) > 0]
    assert len(jumps) == 5 and np.all(np.abs(jumps[1:]) >= 0.9) and np.all(np.abs(jumps[1:]) <= 1.5)
    wrapped = np.pi - np.mod(np.pi - seam[61:], 2 * np.pi)
    assert np.all(np.abs(wrapped) > np.pi - 0.8)  # every held goal after the first sits near the seam
    assert set(MOTIONS) == {"chirp", "triangle", "swings", "seam"}
    with pytest.raises(ValueError, match="unknown motion"):
        motion("wiggle", 0)


def test_the_anticipation_command_writes_the_comparison_and_its_targets(tmp_path, capsys):
    from efold_lib.cli import main

    assert main(["anticipation", "--policies", "best", "no-such-policy", "--out", str(tmp_path)]) == 2
    assert main(["anticipation", "--policies", "best", "--candidate", "best", "--out", str(tmp_path)]) == 2
    assert main(["anticipation", "--policies", "best", "efold-authors", "--table-trials", "0"]) == 2
    assert "must include 'efold-authors'" in capsys.readouterr().err
    args = ["--table-trials", "1", "--step-trials", "1", "--speed-trials", "1", "--motion-trials", "1"]
    specs = ["best", "best+lead0.24", "efold-authors"]
    rc = main(["anticipation", "--policies", *specs, "--candidate", "best+lead0.24", "--out", str(tmp_path), *args])
    assert rc == 0
    res = json.loads((tmp_path / "anticipation.json").read_text())
    assert list(res["results"]) == specs and res["targets"]["candidate"] == "best+lead0.24"
    for spec in specs:
        r = res["results"][spec]
        assert len(r["table2"]) == 4 and set(r["large_steps"]) == {"2", "3"}
        assert set(r["motions"]) == {"chirp", "triangle", "swings", "seam"}
        assert all(c["mse"]["mean"] > 0 for c in r["table2"])
    # the lead predictor shortens the block's lag on Table II (it leads the goal along its rate)
    lag = {s: np.mean([c["latency_steps"]["mean"] for c in res["results"][s]["table2"]]) for s in specs}
    assert lag["best+lead0.24"] > lag["best"]
    assert isinstance(res["targets"]["table2_abs_latency_steps_max"]["met"], bool)
    md = (tmp_path / "anticipation.md").read_text()
    assert "Targets for `best+lead0.24`" in md
    met = sum(t["met"] for k, t in res["targets"].items() if k != "candidate")
    assert f"| targets met | {met} |" in md  # the matrix counts the candidate's targets as its own table does


def test_the_targets_spread_counts_each_seeds_targets_and_leaves_unsettled_steps_out_of_the_mean():
    from efold_lib.evaluation.anticipation import SPREAD_KEYS, targets, targets_spread, targets_spread_markdown
    from efold_lib.paths import RESULTS_DIR

    res = json.loads((RESULTS_DIR / "anticipation-seeds" / "anticipation.json").read_text())
    policies = ["best+autolead"] + [f"best-seed{s}+autolead" for s in (2, 3, 4, 5)]
    out = targets_spread([(res, p) for p in policies])
    assert out["seeds"] == 5 and [r["policy"] for r in out["rows"]] == policies
    for row in out["rows"]:
        t = targets(res, row["policy"], "efold-authors", "best")
        assert row["met"] == sum(v["met"] for v in t.values())
        assert all(row[k] == t[k]["value"] for k in SPREAD_KEYS)
    met = [r["met"] for r in out["rows"]]
    assert out["summary"]["met"] == {"mean": np.mean(met), "min": min(met), "max": max(met), "unsettled": 0}
    # a step with an unsettled trial has no worst settling: counted, and left out of the mean
    col = [r["step_2rad_settling_max_steps"] for r in out["rows"]]
    settled = [v for v in col if v is not None]
    s2 = out["summary"]["step_2rad_settling_max_steps"]
    assert s2["unsettled"] == col.count(None) > 0 and s2["mean"] == pytest.approx(np.mean(settled))
    assert s2["max"] == max(settled)
    md = targets_spread_markdown({"five seeds": out}).splitlines()
    assert len(md) == 3 and md[2].startswith("| five seeds | 5 | ")
    assert f"| {np.mean(met):.1f} ({min(met)}-{max(met)}) |" in md[2]
    assert f"{s2['mean']:.1f} ({s2['min']}-{s2['max']}), {s2['unsettled']} unsettled" in md[2]
    with pytest.raises(ValueError, match="at least one"):
        targets_spread([])
    with pytest.raises(ValueError, match="anticipate-seed9 not in that comparison"):
        targets_spread([(res, "anticipate-seed9")])
    # the committed five-seed arms read their comparisons from data/results (notebook 04, the experiment log)
    from efold_lib.evaluation.anticipation import SEED_ARMS, committed_targets_spreads

    committed = committed_targets_spreads()
    assert list(committed) == list(SEED_ARMS) and all(sp["seeds"] == 5 for sp in committed.values())
    assert committed["efold-best, +autolead"] == out
    with pytest.raises(FileNotFoundError, match=r"anticipation\.json not found"):
        committed_targets_spreads(results_dir=RESULTS_DIR / "no-such-folder")


def test_the_shortlist_takes_passing_candidates_first_by_mean_sinusoid_mse():
    from efold_lib.evaluation.selection import shortlist

    def row(name, passed, mses):
        return {"policy": name, "passed": passed, "sinusoid": [{"mse": m} for m in mses]}

    screen = {
        "candidates": [
            row("a", False, [0.01, 0.01]),
            row("b", True, [0.05, 0.03]),
            row("c", True, [0.02, 0.02]),
            row("d", False, [0.02, None]),
            row("e", False, [0.03, 0.03]),
        ]
    }
    assert shortlist(screen, 4) == ["c", "b", "a", "e"]
    assert shortlist(screen, 1) == ["c"]
    with pytest.raises(ValueError):
        shortlist(screen, 0)


def test_screens_of_several_seeds_tabulate_every_candidate_against_its_reference():
    from efold_lib.evaluation.selection import screen_markdown

    def row(policy, epoch, lat, mse, failures):
        sin = [
            {"alpha": a, "omega": w, "latency_steps": x, "mse": m}
            for (a, w), x, m in zip([(0.5, 0.1), (1.0, 0.05)], lat, mse)
        ]
        return {"policy": policy, "epoch": epoch, "sinusoid": sin, "step": {"tst_steps": 10.25}, "failures": failures}

    ref = row("best", None, [-2.2, -2.0], [0.015, 0.014], [])
    s1 = {"reference": ref, "candidates": [row("a/epoch_0004", 4, [-0.34, 0.5], [0.0122, None], ["x", "y"])]}
    s2 = {"reference": ref, "candidates": [row("b/epoch_0002", 2, [0.1, -1.0], [0.02, 0.03], [])]}
    lines = screen_markdown({"seed 1": s1, "seed 2": s2}).splitlines()
    assert "(0.5, 0.1) / (1, 0.05)" in lines[0] and len(lines) == 2 + 4
    assert lines[2] == "| seed 1 | reference best | -2.20 / -2.00 | 0.0150 / 0.0140 | 10.2 | - |"
    assert lines[3] == "| seed 1 | epoch 4 | -0.34 / +0.50 | 0.0122 / - | 10.2 | 2 |"  # a drop: no MSE
    assert lines[5].startswith("| seed 2 | epoch 2 | +0.10 / -1.00 |") and lines[5].endswith("| 0 |")
    with pytest.raises(ValueError):
        screen_markdown({})


def test_the_implied_lead_of_the_lead_predictor_is_its_lead_and_a_zero_rate_column_reads_nothing(tmp_path, capsys):
    import torch

    from efold_lib.cli import main
    from efold_lib.evaluation.anticipation import LeadPolicy
    from efold_lib.training.diagnostics import implied_lead, input_weight_norms

    got = implied_lead(LeadPolicy("best", 0.1), episodes=2)
    assert got["median_s"] == pytest.approx(0.1, abs=0.003) and got["unexplained"] < 1e-6 and got["states"] == 12
    torch.manual_seed(0)
    actor = MLPActor(69, 20, hidden=(32,))
    with torch.no_grad():
        actor.layers()[0].weight[:, 68] = 0.0  # a fresh warm start: the rate's column is zero
    rng = np.random.default_rng(0)
    pol = NormalizedMLPPolicy(actor, rng.standard_normal(61), np.ones(61), np.zeros(8), np.ones(8))
    norms = input_weight_norms(pol)
    assert norms["goal rate"] == 0.0 and norms["observation"] > 0.1
    blind = implied_lead(pol, episodes=1)  # the rate changes no action: no state counts
    assert blind["median_s"] == 0.0 and blind["unexplained"] == 1.0
    assert "goal rate" not in input_weight_norms(load_policy("best"))
    with pytest.raises(ValueError, match="goal_dim 8"):
        implied_lead(load_policy("best"))
    assert main(["rate-input", "--policies", "best+lead0.2", "--out", str(tmp_path)]) == 0
    assert "| best+lead0.2 | - / - / - | +0.200 (+0.200 to +0.200) | 0.00 |" in (tmp_path / "rate_input.md").read_text()
    assert main(["rate-input", "--kept", str(tmp_path / "no-top"), "--out", str(tmp_path)]) == 2
    # a repeated flag adds to the list, as the command written in rate_input.md repeats it: the first is read too
    capsys.readouterr()
    assert main(["rate-input", "--kept", str(tmp_path / "top-a"), "--kept", str(tmp_path / "top-b")]) == 2
    assert "top-a" in capsys.readouterr().err


@pytest.mark.parametrize("motion", [False, True])
def test_her_relabelled_goals_freeze_or_follow_the_blocks_own_path(motion):
    venv, buf, rows, samples = _relabelled(her_goal_motion=motion, episode_steps=30, episodes=3, rows=60, batch_size=16)
    goal, next_goal = (samples.observations["desired_goal"].numpy(), samples.next_observations["desired_goal"].numpy())
    achieved = buf.next_observations["achieved_goal"][:, 0]
    assert goal.shape == (60, 8)
    moved = 0
    for i, row in enumerate(rows):
        j, start, length = _step_of(buf, row, goal[i])
        want = achieved[start + min(j + 1, length - 1)] if motion else goal[i]
        np.testing.assert_array_equal(next_goal[i], want)
        moved += not np.array_equal(next_goal[i], goal[i])
    assert (moved > 40) if motion else (moved == 0)
    venv.close()


def _relabelled(episode_steps, episodes, rows, **over):
    """A buffer of ``episodes`` finished ``episode_steps``-step episodes (collected only: no gradient step) and one
    draw of relabelled samples for its first ``rows`` transitions, with raw goals (not normalised)."""
    from efold_lib.train import TrainConfig, build_model, make_vec_env

    cfg = TrainConfig(
        reward="sparse",
        goal_rate=True,
        episode_steps=episode_steps,
        buffer_size=1000,
        learning_starts=10_000,
        hidden=(16,),
        compile=False,
        **over,
    )
    cfg.validate()
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.learn(total_timesteps=episodes * episode_steps, reset_num_timesteps=False)
    buf = model.replay_buffer
    rows = np.arange(0, rows)
    np.random.seed(0)
    return venv, buf, rows, buf._get_virtual_samples(rows, np.zeros_like(rows), env=None)


def _step_of(buf, row, goal):
    """The later step of ``row``'s episode whose achieved goal is ``goal`` (HER's ``future`` draw), and the episode."""
    achieved = buf.next_observations["achieved_goal"][:, 0]
    start, length = int(buf.ep_start[row, 0]), int(buf.ep_length[row, 0])
    steps = [j for j in range(row - start, length) if np.array_equal(achieved[start + j], goal)]
    assert steps, "a relabelled goal is an achieved goal of a later step of the same episode"
    return steps[0], start, length


def _effective_rate_column(model) -> np.ndarray:
    """The actor's first-layer weights on the goal's rate as the network applies them (gain folded in)."""
    from efold_lib.training.warmstart import RATE_INPUT

    gain = model.actor.features_extractor.rate_gain
    return gain * model.actor.mu[0].weight.detach().numpy()[:, RATE_INPUT].copy()


def test_the_rate_gain_is_the_same_function_whose_rate_weights_learn_gain_times_faster():
    """``goal_rate_gain`` reparametrises the rate's first-layer weights as ``gain * w``: with ``w`` divided by the
    gain, the networks, the rollout's NumPy actor and the exported policy act exactly as at gain 1; one Adam step of
    the same loss then moves every other weight alike and the rate's (effective) weights ``gain`` times as far."""
    import torch as th

    from efold_lib.training.build import build_model, export_policy, make_vec_env
    from efold_lib.training.warmstart import RATE_INPUT

    gain = 10.0
    models, venvs = [], []
    for g in (1.0, gain):
        cfg = _anticipate_cfg(compile=False, goal_rate_gain=g, init_from="")
        venvs.append(make_vec_env(cfg))
        models.append(build_model(cfg, venvs[-1]))
    m1, mg = models
    state = {k: v.clone() for k, v in m1.policy.state_dict().items()}
    for k in state:  # the rate's column of every first layer (actor, critic, both targets) divided by the gain
        if k.endswith(("mu.0.weight", "qf0.0.weight")):
            state[k][:, RATE_INPUT] /= gain
    rng = np.random.default_rng(3)
    with th.no_grad():  # a rate column that matters, in both models
        col = th.as_tensor(rng.normal(0.0, 0.3, m1.actor.mu[0].weight.shape[0]), dtype=th.float32)
    state1 = m1.policy.state_dict()
    state1["actor.mu.0.weight"][:, RATE_INPUT] = col
    state["actor.mu.0.weight"][:, RATE_INPUT] = col / gain
    m1.policy.load_state_dict(state1)
    mg.policy.load_state_dict(state)
    for m in models:
        m.invalidate_numpy_actor()
    np.testing.assert_allclose(_effective_rate_column(mg), _effective_rate_column(m1), rtol=1e-6, atol=1e-7)

    obs = {
        "observation": rng.normal(size=(16, 61)).astype(np.float32),
        "achieved_goal": rng.normal(size=(16, 8)).astype(np.float32),
        "desired_goal": rng.normal(size=(16, 8)).astype(np.float32),
    }
    t_obs = {k: th.as_tensor(v) for k, v in obs.items()}
    with th.no_grad():
        a1, ag = m1.actor(t_obs).numpy(), mg.actor(t_obs).numpy()
    np.testing.assert_allclose(ag, a1, atol=1e-5)
    assert np.abs(a1).max() > 0.05  # the test means something: actions that are not all zero
    np.testing.assert_allclose(mg.predict(obs)[0], m1.predict(obs)[0], atol=1e-5)  # the rollout's NumPy actor
    cfg_g = _anticipate_cfg(compile=False, goal_rate_gain=gain, init_from="")
    cfg_1 = _anticipate_cfg(compile=False, init_from="")
    p1, pg = export_policy(m1, venvs[0], cfg_1), export_policy(mg, venvs[1], cfg_g)
    w1, wg = p1.actor.layers()[0].weight.detach().numpy(), pg.actor.layers()[0].weight.detach().numpy()
    np.testing.assert_allclose(wg, w1, rtol=1e-5, atol=1e-7)  # the exported policy has the gain folded in

    before = {id(m): _effective_rate_column(m) for m in models}
    others = {}
    for m in models:  # one Adam step of the same actor loss on the same batch
        loss = -m.critic.q1_forward(t_obs, m.actor(t_obs)).mean()
        m.actor.optimizer.zero_grad()
        loss.backward()
        m.actor.optimizer.step()
        w = m.actor.mu[0].weight.detach().numpy()
        others[id(m)] = np.delete(w, RATE_INPUT, axis=1)
    np.testing.assert_allclose(others[id(mg)], others[id(m1)], atol=1e-6)
    d1 = _effective_rate_column(m1) - before[id(m1)]
    dg = _effective_rate_column(mg) - before[id(mg)]
    moved = np.abs(d1) > 1e-7
    assert moved.sum() > 100
    ratio = dg[moved] / d1[moved]
    # Adam's step is lr * m / (sqrt(v) + eps): the gain cancels in m / sqrt(v) except where eps is comparable
    assert np.median(ratio) == pytest.approx(gain, rel=1e-3)
    assert np.mean(np.abs(ratio - gain) < 0.05 * gain) > 0.8 and ratio.min() > 0.5 * gain
    for v in venvs:
        v.close()


def test_the_rate_gain_is_checked():
    with pytest.raises(ValueError, match="goal_rate_gain"):
        _anticipate_cfg(goal_rate_gain=0.0).validate()
    with pytest.raises(ValueError, match="goal_rate_gain"):
        _anticipate_cfg(goal_rate_gain=float("nan")).validate()
    with pytest.raises(ValueError, match="needs goal_rate"):
        _anticipate_cfg(goal_rate_gain=10.0, goal_rate=False).validate()


def test_softlead_differs_from_lead_only_in_its_lead_and_its_later_learning_rate():
    lead, soft = recipes.load_recipe("efold-anticipate-lead"), recipes.load_recipe("efold-anticipate-softlead")
    diff = {k for k in lead.settings if lead.settings[k] != soft.settings[k]}
    assert diff == {"reward_lead_s"} and soft.settings["reward_lead_s"] == 0.06
    assert soft.settings_at(8)["learning_rate"] == 1e-4 and soft.settings_at(9)["learning_rate"] == 3e-5
    assert soft.boundaries() == [8, 100]


@pytest.mark.parametrize(
    "parent, recipe, changed",
    [
        ("efold-anticipate-softlead", "efold-anticipate-lowpenalty", {"action_l2": 1.0}),
        ("efold-anticipate-softlead", "efold-anticipate-heldsteps", {"human_fraction": 0.25}),
        ("efold-anticipate-softlead", "efold-anticipate-slowgoals", {"human_max_speed": 2.0}),
        ("efold-anticipate-softlead", "efold-anticipate-softlead-realgoals", {"her_lead": "pose"}),
        ("efold-anticipate-lead", "efold-anticipate-lead-realgoals", {"her_lead": "pose"}),
        ("efold-anticipate-softlead", "efold-anticipate-softlead-path", {"her_lead": "path"}),
        ("efold-anticipate-lead", "efold-anticipate-lead-path", {"her_lead": "path"}),
        ("efold-anticipate-softlead", "efold-anticipate-softlead-progress", {"reward_progress": 1.0}),
        (
            "efold-anticipate-softlead",
            "efold-anticipate-softlead-long",
            {"episode_steps": 200, "episodes_per_cycle": 1},
        ),
        ("efold-anticipate-softlead-long", "efold-best-long", {"goal_rate": False, "reward_lead_s": 0.0}),
        (
            "efold-anticipate-softlead-realgoals",
            "efold-anticipate-softlead-realgoals-progress",
            {"reward_progress": 1.0},
        ),
    ],
)
def test_the_diagnostic_variants_differ_from_their_parent_in_one_setting(parent, recipe, changed):
    soft, var = recipes.load_recipe(parent), recipes.load_recipe(recipe)
    diff = {k: var.settings[k] for k in soft.settings if soft.settings[k] != var.settings[k]}
    assert diff == changed and set(var.settings) == set(soft.settings)
    assert var.settings_at(9) == dict(soft.settings_at(9), **changed)
    assert var.boundaries() == soft.boundaries()


@pytest.mark.parametrize(
    "her_lead, lead_s, motion",
    [("pose", 0.12, False), ("pose", 0.12, True), ("path", 0.12, False), ("path", 0.06, False), ("path", 0.06, True)],
)
def test_relabelled_goals_are_scored_against_their_pose_or_the_blocks_later_path(her_lead, lead_s, motion):
    """``her_lead="pose"``: a relabelled transition's reward is the env's reward of the goal's pose with its rate read
    as 0; ``"path"``: of the pose the block reached ``lead_s`` after the goal's step (about z between the two steps
    around it, the episode's last pose past its end). The default ``"rate"`` leads it by the rate it carries. The
    draws, goals and observations are the same in every mode; the goals keep the block's rate."""
    from efold_lib.rotations import quat_yaw, rotation_distance, wrap_angle
    from efold_lib.training.her import FutureDraw

    runs = {}
    for mode in ("rate", her_lead):
        venv, buf, rows, out = _relabelled(
            episode_steps=40,  # four episodes of fast human-like goals
            episodes=4,
            rows=160,
            reward_lead_s=lead_s,
            her_lead=mode,
            her_goal_motion=motion,
            human_goals=True,
            human_max_speed=5.0,
            seed=3,
        )
        goal = out.observations["desired_goal"].numpy()
        achieved = buf.next_observations["achieved_goal"][rows, 0]
        env = venv.envs[0].unwrapped
        scored = goal.copy()
        scored[:, 7] = 0.0
        if mode == "path":
            steps = lead_s / 0.04
            every = buf.next_observations["achieved_goal"][:, 0]
            for i, row in enumerate(rows):
                j, start, length = _step_of(buf, row, goal[i])
                lo = every[start + min(j + int(steps), length - 1), 3:7].astype(np.float64)
                hi = every[start + min(j + int(steps) + 1, length - 1), 3:7].astype(np.float64)
                frac = steps - int(steps)
                yaw = quat_yaw(lo) + frac * wrap_angle(quat_yaw(hi) - quat_yaw(lo))
                draw = FutureDraw(goal[i : i + 1], *(np.array([v]) for v in (start, length, j, 0)))
                q = buf._path_pose(draw)[0]
                assert abs(wrap_angle(quat_yaw(q) - yaw)) < 1e-9  # turned about z by the share of the next step
                assert abs(rotation_distance(q, lo) - abs(frac * wrap_angle(quat_yaw(hi) - quat_yaw(lo)))) < 1e-6
                scored[i, 3:7] = q
        want = env.compute_reward(achieved, goal if mode == "rate" else scored, None)
        np.testing.assert_array_equal(out.rewards.numpy()[:, 0], want.astype(np.float32))
        runs[mode] = (goal, out.observations["observation"].numpy(), out.rewards.numpy()[:, 0])
        venv.close()
    np.testing.assert_array_equal(runs["rate"][0], runs[her_lead][0])  # the same relabelled goals, rate included
    np.testing.assert_array_equal(runs["rate"][1], runs[her_lead][1])
    assert np.abs(runs["rate"][0][:, 7]).max() > 1.0  # the block moved: relabelled goals carry its rate
    assert (runs["rate"][2] != runs[her_lead][2]).sum() >= 3  # and the mode changes some of their rewards


def test_her_lead_needs_a_reward_lead_and_reads_the_fields_first_name():
    from efold_lib.train import TrainConfig
    from efold_lib.training.her import EfoldHerReplayBuffer

    for mode in ("pose", "path"):
        with pytest.raises(ValueError, match="needs reward_lead_s > 0"):
            TrainConfig(goal_rate=True, her_lead=mode).validate()
        TrainConfig(goal_rate=True, reward_lead_s=0.06, her_lead=mode).validate()
    with pytest.raises(ValueError, match="her_lead must be one of rate, pose, path"):
        TrainConfig(goal_rate=True, reward_lead_s=0.06, her_lead="future").validate()
    # the two runs made under the field's first name (a bool) read as what they did
    old = TrainConfig(goal_rate=True, reward_lead_s=0.12).to_json()
    del old["her_lead"]
    assert TrainConfig.from_json(dict(old, her_reward_lead=False)).her_lead == "pose"
    assert TrainConfig.from_json(old).her_lead == "rate"
    # the buffer refuses a path lead of no length and nonsense modes itself, before it is built
    with pytest.raises(ValueError, match="lead_steps"):
        EfoldHerReplayBuffer(10, None, None, None, her_lead="path", lead_steps=0.0)
    with pytest.raises(ValueError, match="lead_steps"):
        EfoldHerReplayBuffer(10, None, None, None, her_lead="path", lead_steps=float("nan"))
    with pytest.raises(ValueError, match="her_lead must be one of"):
        EfoldHerReplayBuffer(10, None, None, None, her_lead="rates")
