"""Episodes that start from a saved simulator state: the env option, the state banks, training's recovery
episodes, the collection from operator sessions, the recovery test and its CLI."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from efold_lib import recipes
from efold_lib.cli import main
from efold_lib.env import make_env
from efold_lib.sim_state import SimState, StateBank, StateBankError, check_state, load_bank, save_bank
from efold_lib.teleop.recovery import collect_states, recovery_compare, recovery_markdown, recovery_test
from efold_lib.train import TrainConfig, run_name
from efold_lib.training.extensions import HumanGoalCurriculum


class Still:
    """A policy that sends the actuators' centre command: the hand holds its pose."""

    def act(self, obs):
        return np.zeros(20)


def _state_after(steps: int = 30, seed: int = 1) -> tuple[dict[str, np.ndarray], float]:
    env = make_env(reward="sparse")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-0.3, 0.3, 20))
    out = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy()}, env.block_angle
    env.close()
    return out


def _bank(states: list[dict[str, np.ndarray]], goals: list[float]) -> StateBank:
    n = len(states)
    return StateBank(
        np.array([s["qpos"] for s in states]),
        np.array([s["qvel"] for s in states]),
        np.array(goals, dtype=float),
        np.zeros(n),
        np.full(n, 0.5),
        np.arange(n, dtype=np.int64) + 7,
        {"what": "test"},
    )


def test_a_reset_from_a_state_continues_exactly_like_the_episode_it_was_taken_from():
    env = make_env(reward="sparse")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(25):
        env.step(rng.uniform(-0.5, 0.5, 20))
    state = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy()}
    actions = rng.uniform(-0.5, 0.5, (10, 20))
    first = [env.step(a)[0]["observation"] for a in actions]
    other = make_env(reward="sparse")
    other.reset(seed=99, options={"initial_state": state})
    np.testing.assert_array_equal(other.data.qpos, state["qpos"])
    np.testing.assert_array_equal(other.data.qvel, state["qvel"])
    assert other.block_angle == pytest.approx(env.block_angle, abs=math.pi)  # the yaw of the restored block
    again = [other.step(a)[0]["observation"] for a in actions]
    np.testing.assert_allclose(np.array(again), np.array(first), atol=1e-9)
    # the option does not stick: the next seeded reset is upstream's, as in a fresh env
    fresh = make_env(reward="sparse")
    np.testing.assert_array_equal(other.reset(seed=5)[0]["observation"], fresh.reset(seed=5)[0]["observation"])
    for e in (env, other, fresh):
        e.close()


def test_a_bad_initial_state_is_refused_before_the_simulator_sees_it():
    env = make_env(reward="sparse")
    env.reset(seed=0)
    good = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy()}
    nan = {"qpos": good["qpos"].copy(), "qvel": good["qvel"].copy()}
    nan["qvel"][3] = np.nan
    bad_quat = {"qpos": good["qpos"].copy(), "qvel": good["qvel"]}
    bad_quat["qpos"][-4:] = [1.0, 1.0, 0.0, 0.0]
    cases = [
        (nan, "non-finite"),
        ({"qpos": good["qpos"][:-1], "qvel": good["qvel"]}, "shape"),
        ({"qpos": good["qpos"]}, "no qvel"),
        (bad_quat, "quaternion"),
        ({"qpos": ["a"] * env.model.nq, "qvel": good["qvel"]}, "numeric"),
        ([1, 2, 3], "mapping"),
    ]
    before = env.data.qpos.copy()
    for state, words in cases:
        with pytest.raises(ValueError, match=words):
            env.reset(seed=0, options={"initial_state": state})
        assert np.isfinite(env.data.qpos).all()
    np.testing.assert_array_equal(env.data.qpos, before)  # a refused reset left the simulator as it was
    with pytest.raises(ValueError, match="exclude"):
        env.reset(options={"initial_state": good, "initial_angle": 0.3})
    s = check_state(SimState(good["qpos"], good["qvel"]), env.model.nq, env.model.nv)
    assert s.qpos is not good["qpos"] and np.array_equal(s.qpos, good["qpos"])
    env.close()


def test_a_bank_round_trips_and_a_damaged_or_foreign_file_is_an_error(tmp_path):
    s1, _ = _state_after(10)
    s2, _ = _state_after(20)
    bank = _bank([s1, s2], [0.5, -2.0])
    path = save_bank(bank, tmp_path / "b.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["b.npz"]  # atomic: no temporary file left
    back = load_bank(path, len(s1["qpos"]), len(s1["qvel"]))
    for k in ("qpos", "qvel", "goal", "angle", "tilt", "operator"):
        np.testing.assert_array_equal(getattr(back, k), getattr(bank, k))
    assert back.meta == {"what": "test"} and len(back) == 2 and back.operator.dtype == np.int64
    np.testing.assert_array_equal(back.select(np.array([False, True])).goal, [-2.0])
    with pytest.raises(StateBankError, match="do not fit"):
        load_bank(path, len(s1["qpos"]) + 1, len(s1["qvel"]))
    with pytest.raises(StateBankError, match="no state bank"):
        load_bank(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(StateBankError, match="not a readable"):
        load_bank(tmp_path / "junk.npz")
    # an object array would need unpickling: refused, never run
    arrays = {k: getattr(bank, k) for k in ("qpos", "qvel", "goal", "angle", "tilt")}
    np.savez(tmp_path / "pickled.npz", operator=np.array([object(), object()], dtype=object), **arrays)
    with pytest.raises(StateBankError):
        load_bank(tmp_path / "pickled.npz")
    arrays["goal"] = np.array([np.nan, 1.0])
    np.savez(tmp_path / "nan.npz", operator=bank.operator, **arrays)
    with pytest.raises(StateBankError, match="non-finite"):
        load_bank(tmp_path / "nan.npz")


def test_training_starts_the_recovery_share_of_its_episodes_from_the_bank():
    s1, _ = _state_after(15, seed=1)
    s2, _ = _state_after(30, seed=2)
    bank = _bank([s1, s2], [4.0, -1.0])  # 4.0 rad wraps to 4 - 2 pi
    wrapped = {0: math.remainder(4.0, 2 * math.pi), 1: -1.0}

    def episodes(n: int, **kw):
        cur = HumanGoalCurriculum(make_env(reward="sparse"), human_fraction=0.5, **kw)
        out = []
        for ep in range(n):
            cur.reset(seed=100 if ep == 0 else None)
            base = cur.env.unwrapped
            src = base._goal_source
            hit = [i for i, s in enumerate((s1, s2)) if np.array_equal(base.data.qpos, s["qpos"])]
            out.append((hit[0] if hit else None, None if src is None else float(src(0)), base.data.qpos.copy()))
        cur.close()
        return out

    got = episodes(200, recovery_fraction=0.25, recovery=bank)
    from_bank = [e for e in got if e[0] is not None]
    assert 30 <= len(from_bank) <= 72  # 25 % of 200 (binomial: 50 +- 3 sd)
    assert {e[0] for e in from_bank} == {0, 1}
    for i, g0, _ in from_bank:  # a moving goal that starts at the goal recorded with the state
        assert g0 == pytest.approx(wrapped[i], abs=1e-12)
    # at 0.0 nothing is drawn for it: the episodes are those of a curriculum without the option
    plain = episodes(20)
    zero = episodes(20, recovery_fraction=0.0, recovery=bank)
    for a, b in zip(plain, zero):
        assert a[1] == b[1] and np.array_equal(a[2], b[2]) and b[0] is None
    with pytest.raises(ValueError, match="state bank"):
        HumanGoalCurriculum(make_env(reward="sparse"), recovery_fraction=0.5, recovery=None)


def test_the_recovery_settings_are_checked_and_the_recipes_control_is_named():
    for bad in (
        dict(recovery_fraction=1.5, recovery_states="x.npz"),
        dict(recovery_fraction=-0.1),
        dict(recovery_fraction=0.5),
        dict(recovery_fraction=0.5, recovery_states="x.npz", human_goals=False),
        dict(recovery_fraction=True, recovery_states="x.npz"),
    ):
        with pytest.raises(ValueError, match="recovery_fraction"):
            TrainConfig(**bad).validate()
    TrainConfig(recovery_fraction=0.0, recovery_states="x.npz").validate()  # a control: the bank is not read
    rec = recipes.load_recipe("efold-best-recover")
    cfg = recipes.config(rec, 1)
    assert (cfg.recovery_fraction, cfg.epochs, cfg.jump_fraction) == (0.25, 16, 0.0)
    # the recipe is efold-best-jumps' control (already the fine-tune without jumps) plus the recovery episodes
    jumps = dataclasses.asdict(recipes.config(recipes.load_recipe("efold-best-jumps"), 1, 1, {"jump_fraction": 0.0}))
    differ = {k for k, v in dataclasses.asdict(cfg).items() if v != jumps[k]} - {"recipe", "overrides"}
    assert differ == {"recovery_fraction", "recovery_states"}
    control = recipes.config(rec, 1, 1, {"recovery_fraction": 0.0})
    assert run_name(control) == "efold-best-recover-recoveryfraction0-seed1"
    own = recipes.config(rec, 1, 1, {"recovery_states": "data/recovery/my-bank.npz"})
    assert run_name(own) == "efold-best-recover-recoverystatesmy-bank-seed1"  # a bank is named by its stem
    # the bank the recipe names is in the repository and fits the model
    from efold_lib.paths import REPO_DIR

    env = make_env()
    assert len(load_bank(REPO_DIR / cfg.recovery_states, env.model.nq, env.model.nv)) > 0
    env.close()


def test_collected_states_are_the_tipped_steps_and_restore_the_tilt_they_recorded():
    bank = collect_states(
        Still(), sensors=("script",), operators=[3], seconds=4.0, tipped_deg=1.0, min_spell_s=0.0, every=3
    )
    assert len(bank) > 0 and (bank.tilt > math.radians(1.0)).all() and set(bank.operator) == {3}
    assert bank.meta["sessions"] == 1 and bank.meta["every"] == 3
    env = make_env(reward="dense", max_steps=None, goal_rate=True)
    env.reset(options={"initial_state": bank.state(0)})
    from efold_lib.rotations import _tilt_scalar

    assert _tilt_scalar(env.data.qpos[env._obj_qpos][3:]) == pytest.approx(bank.tilt[0], abs=1e-9)
    env.close()
    none = collect_states(Still(), sensors=("script",), operators=[3], seconds=1.0, tipped_deg=89.0)
    assert len(none) == 0 and none.qpos.shape[1] == bank.qpos.shape[1]
    with pytest.raises(ValueError, match="every"):
        collect_states(Still(), sensors=("script",), operators=[3], seconds=1.0, every=0)


def test_the_recovery_test_scores_real_trials():
    state, angle = _state_after(5)
    # the goal where the block is: recovered at once; half a turn away with a hand that holds still: a stall
    bank = _bank([state, state], [angle, angle + math.pi / 2])
    still = recovery_test(Still(), bank, steps=60)
    t0, t1 = still["trials"]
    assert t0["recovered"] and t0["steps_to_goal"] == 1 and t0["start_error"] < 0.1 and not t0["stalled"]
    assert not t1["recovered"] and math.isnan(t1["steps_to_goal"]) and t1["stalled"] and t1["failed"] == 1.0
    assert t1["start_error"] == pytest.approx(math.pi / 2, abs=1e-6) and t1["operator"] == 8
    assert still["summary"]["recovered"] == 1 and still["summary"]["trials"] == 2
    best = recovery_test("best", bank, steps=60)
    assert best["trials"][1]["recovered"]  # best turns the block the quarter turn
    c = recovery_compare(still, best)
    assert (c["only_policy"], c["only_reference"], c["failed_change"]) == (1, 0, -0.5)
    table = recovery_markdown([still, best])
    assert "| `best` | 2 | 1.000" in table and "-0.500" in table
    with pytest.raises(ValueError, match="steps"):
        recovery_test(Still(), bank, steps=1)


def test_the_recovery_cli_refuses_bad_input_with_one_line(tmp_path, capsys):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    for argv in (
        ["recovery-test", "--states", str(tmp_path / "missing.npz")],
        ["recovery-test", "--states", str(tmp_path / "junk.npz")],
        ["recovery-states", "--operators", "5", "3", "--out", str(tmp_path / "b.npz")],
        ["recovery-states", "--out", str(tmp_path / "b.txt")],
        ["recovery-states", "--every", "0", "--out", str(tmp_path / "b.npz")],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err, argv
    s, angle = _state_after(5)
    save_bank(_bank([s], [angle]), tmp_path / "one.npz")
    out = tmp_path / "r.json"
    assert main(["recovery-test", "--states", str(tmp_path / "one.npz"), "--policies", "best", "--out", str(out)]) == 0
    assert out.is_file() and out.with_suffix(".md").read_text().count("| `best` | 1 |") == 1


def test_policy_pairs_of_a_table_iv_file_are_paired_by_operator(tmp_path):
    import json

    from efold_lib.teleop.recovery import pair_markdown, pair_rows

    def cell(mses, stalls, failures):
        tests = [{"seed": 10 + i, "mse_operator": m, "stalls": s} for i, (m, s) in enumerate(zip(mses, stalls))]
        return {"tests": tests, "mse_operator": {"mean": float(np.mean(mses))}, "failures": failures}

    res = {
        "config": {"sensors": ["imu"], "seed": 10, "tests": 3},
        "cells": {"imu/new": cell([0.1, 0.2, 0.5], [0, 0, 1], 0), "imu/old": cell([0.2, 0.2, 0.9], [0, 1, 1], 2)},
    }
    (tmp_path / "t.json").write_text(json.dumps(res))
    (row,) = pair_rows([tmp_path / "t.json"], [("new", "old"), ("new", "absent")])
    assert row["change"] == pytest.approx((-0.1 + 0.0 - 0.4) / 3)
    assert (row["better"], row["worse"], row["stalled"], row["failures"]) == (2, 0, [1, 2], [0, 2])
    assert row["operators"] == "10-12" and row["ci"][0] <= row["change"] <= row["ci"][1]
    assert "| imu, 10-12 | `new` | `old` | 0.2667 / 0.4333 | -0.1667" in pair_markdown([row])
    from efold_lib.teleop.recovery import write_pairs

    text = write_pairs([tmp_path / "t.json"], [("new", "old")], tmp_path / "p.md").read_text()
    assert "From `t.json`" in text and text.endswith(pair_markdown([row]))


def test_the_recipes_training_env_carries_its_bank_and_the_control_reads_none():
    from efold_lib.training.build import make_vec_env

    rec = recipes.load_recipe("efold-best-recover")
    for overrides, size in (({}, 451), ({"recovery_fraction": 0.0}, None)):
        venv = make_vec_env(recipes.config(rec, 1, 1, overrides))
        cur = venv.venv.envs[0]
        while not isinstance(cur, HumanGoalCurriculum):
            cur = cur.env
        assert (None if cur.recovery is None else len(cur.recovery)) == size
        assert cur.recovery_fraction == (0.25 if size else 0.0)
        venv.close()
