"""The rollout collector in a second process (``TrainConfig.collector = "process"``)."""

from __future__ import annotations

import csv
import itertools
import os
import signal

import numpy as np
import pytest

from efold_lib.train import TrainConfig, build_model, make_vec_env, train
from efold_lib.training.collector import CollectorError, RolloutCollector

SMALL = dict(
    buffer_size=5_000, learning_starts=150, cycles_per_epoch=2, val_trials=2, val_standard_episodes=2, episode_steps=50
)
KEYS = ("observation", "achieved_goal", "desired_goal")


def _buffer(model):
    buf = model.replay_buffer
    n = buf.pos if not buf.full else buf.buffer_size
    out = {f"obs_{k}": buf.observations[k][:n].copy() for k in KEYS}
    out.update({f"next_{k}": buf.next_observations[k][:n].copy() for k in KEYS})
    out.update(actions=buf.actions[:n].copy(), rewards=buf.rewards[:n].copy(), dones=buf.dones[:n].copy())
    out.update(ep_start=buf.ep_start[:n].copy(), ep_length=buf.ep_length[:n].copy())
    return out


def _run(collector: str, steps: int, **kw):
    cfg = TrainConfig(**{**SMALL, "compile": False, "collector": collector, **kw})
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    try:
        model.learn(total_timesteps=steps, progress_bar=False)
        stats = {
            k: (venv.obs_rms[k].mean.copy(), venv.obs_rms[k].var.copy(), venv.obs_rms[k].count) for k in venv.obs_rms
        }
        return model, _buffer(model), stats
    finally:
        model.close_collector()
        venv.close()


def test_process_collector_stores_what_the_loop_stores_when_the_actor_is_fixed():
    # no gradient steps: the actor never changes, so acting one cycle late changes nothing, and the worker (same
    # config, same seed) must produce the loop's transitions, normaliser statistics and counters exactly
    steps = 500  # past learning_starts: random actions first, then the (noisy) actor with random_eps
    m_in, b_in, s_in = _run("inline", steps, gradient_steps_per_cycle=0)
    m_pr, b_pr, s_pr = _run("process", steps, gradient_steps_per_cycle=0)
    assert m_in.num_timesteps == m_pr.num_timesteps == steps
    assert m_in._episode_num == m_pr._episode_num == steps // SMALL["episode_steps"]
    assert b_in.keys() == b_pr.keys()
    for k in b_in:
        np.testing.assert_array_equal(b_in[k], b_pr[k], err_msg=k)
    assert np.abs(b_in["actions"]).max() > 0.1  # it stored real actions, not zeros
    for k in s_in:
        np.testing.assert_array_equal(s_in[k][0], s_pr[k][0])
        np.testing.assert_array_equal(s_in[k][1], s_pr[k][1])
        assert s_in[k][2] == s_pr[k][2]


def test_process_collector_acts_with_the_actor_of_one_train_call_earlier(monkeypatch):
    # with gradient steps, cycle k is collected with the weights the learner had after k - 2 train calls
    sent: list[int] = []
    real = RolloutCollector._send_request

    def spy(self):
        sent.append(int(self.model._n_updates))
        real(self)

    monkeypatch.setattr(RolloutCollector, "_send_request", spy)
    model, buf, _ = _run("process", 600, gradient_steps_per_cycle=5)
    g = 5
    # 100 steps per cycle, learning_starts 150: train calls after the cycles ending at 200, 300, ... 600
    assert model._n_updates == 5 * g
    # requests: the first cycle (0 updates), then after taking cycle k (before train k) the actor has k - 1 calls
    assert sent[:4] == [0, 0, 0, g]
    assert all(b - a in (0, g) for a, b in itertools.pairwise(sent))
    assert np.isfinite(buf["actions"]).all() and np.abs(buf["actions"]).max() <= 1.0


def test_training_run_with_the_process_collector_resumes_and_survives_a_killed_worker(tmp_path, monkeypatch, capsys):
    killed: list[int] = []
    real_take = RolloutCollector.take

    def take_then_kill(self):
        if not killed and self.pid is not None and self.model.num_timesteps >= 200:
            killed.append(self.pid)
            os.kill(self.pid, signal.SIGKILL)
        return real_take(self)

    monkeypatch.setattr(RolloutCollector, "take", take_then_kill)
    cfg = TrainConfig(**SMALL, epochs=2, compile=False, collector="process", keep_top=0)
    r = train(cfg, tmp_path / "run", progress=False)
    assert killed and r.epochs == 2 and r.env_steps == 2 * cfg.steps_per_epoch
    assert "the rollout collector died" in capsys.readouterr().out and killed[0] != -1
    r = train(
        TrainConfig(**{**SMALL, "epochs": 3, "compile": False, "collector": "process", "keep_top": 0}),
        tmp_path / "run",
        progress=False,
    )
    assert r.epochs == 3 and r.env_steps == 3 * cfg.steps_per_epoch
    with open(tmp_path / "run" / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(x["epoch"]) for x in rows] == [1, 2, 3]
    assert all(0.0 <= float(x["success_01"]) <= 1.0 for x in rows)
    assert not any(p.name == "efold-collector" for p in __import__("multiprocessing").active_children())


def test_collector_error_in_the_worker_reaches_the_learner():
    cfg = TrainConfig(**SMALL, compile=False, collector="process", gradient_steps_per_cycle=0)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.collector.cfg_json = {**model.collector.cfg_json, "reward": "bogus"}  # the worker cannot build its env
    try:
        with pytest.raises(
            CollectorError, match=r"the collector failed: ValueError: reward must be 'dense' or 'sparse', got 'bogus'"
        ):
            model.learn(total_timesteps=100, progress_bar=False)
    finally:
        model.close_collector()
        venv.close()


@pytest.mark.parametrize(
    "bad", [dict(collector="thread"), dict(collector="process", algo="sac"), dict(collector="process", n_envs=2)]
)
def test_bad_collector_settings_raise(bad):
    with pytest.raises(ValueError, match="collector"):
        TrainConfig(**SMALL, **bad).validate()
