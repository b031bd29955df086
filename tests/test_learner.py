"""The fast learner (compiled / bf16 gradient step), its fallbacks, and validation off the critical path."""

from __future__ import annotations

import copy
import csv
import os
import signal

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger

from efold_lib import learner
from efold_lib.train import EfoldDDPG, TrainConfig, build_model, export_policy, learner_label, make_vec_env, train
from efold_lib.validator import AsyncValidator, validation_numbers

SMALL = dict(
    buffer_size=5_000, learning_starts=150, cycles_per_epoch=2, val_trials=2, val_standard_episodes=2, episode_steps=50
)


def _filled_model(**kw):
    cfg = TrainConfig(**{**SMALL, "compile": False, **kw})
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.learn(total_timesteps=300, progress_bar=False)
    return cfg, venv, model


def _params(model):
    return th.cat(
        [p.detach().reshape(-1).clone() for p in list(model.actor.parameters()) + list(model.critic.parameters())]
    )


def _one_step_update(model, batch):
    """The weight change of one gradient step (and the losses) on a fixed batch."""
    model.replay_buffer.sample = lambda *a, **k: batch
    before = _params(model)
    model.train(gradient_steps=1, batch_size=batch.rewards.shape[0])
    return _params(model) - before, model.last_losses


def test_compiled_and_bf16_steps_change_the_weights_like_the_eager_fp32_step():
    cfg, venv, eager = _filled_model()
    batch = eager.replay_buffer.sample(256, env=eager._vec_normalize_env)
    state = copy.deepcopy(eager.policy.state_dict())
    results = {}
    for name, kw in {
        "eager": None,
        "compiled-fp32": dict(precision="fp32", compile=True),
        "eager-bf16": dict(precision="bf16", compile=False),
        "eager-bf16critic": dict(precision="bf16critic", compile=False),
        "eager-fp32-learner": dict(precision="fp32", compile=False),
    }.items():
        cls = EfoldDDPG if kw is None else learner.CompiledEfoldDDPG
        model = cls(
            "MultiInputPolicy",
            venv,
            learning_rate=cfg.learning_rate,
            batch_size=256,
            gamma=cfg.gamma,
            tau=1 - cfg.polyak,
            q_clip=eager.q_clip,
            action_l2=cfg.action_l2,
            device="cpu",
            policy_kwargs=eager.policy_kwargs,
            seed=0,
            **(kw or {}),
        )
        model.policy.load_state_dict(state)  # the same weights and targets, a fresh Adam for each
        model.set_logger(Logger(None, []))
        results[name] = _one_step_update(model, batch)
    ref, ref_loss = results["eager"]
    # Adam's first step moves every weight by about lr * sign(grad): compare the update vectors' directions
    # eager-fp32-learner: the fast learner's step without compile (fused Adam, the losses summed as tensors): the same
    # update to float rounding (Adam's first step divides by |g|, so a gradient near 0 may flip a weight's step)
    for name, min_cos, loss_rtol in (
        ("compiled-fp32", 0.999, 1e-4),
        ("eager-fp32-learner", 0.9995, 1e-6),
        ("eager-bf16", 0.95, 3e-2),
        ("eager-bf16critic", 0.95, 3e-2),
    ):
        delta, losses = results[name]
        cos = float(th.nn.functional.cosine_similarity(delta, ref, dim=0))
        assert cos > min_cos, (name, cos)
        for k in ("critic_loss", "actor_loss"):
            assert losses[k] == pytest.approx(ref_loss[k], rel=loss_rtol), (name, k)
    venv.close()


def test_bf16_falls_back_to_fp32_with_one_line_without_bf16_units(capsys):
    lines = []
    assert learner.resolve_precision("bf16", supported=lambda: False, log=lines.append) == "fp32"
    assert len(lines) == 1 and "fp32" in lines[0]
    assert learner.resolve_precision("bf16", supported=lambda: True, log=lines.append) == "bf16"
    assert learner.resolve_precision("fp32", supported=lambda: False, log=lines.append) == "fp32"
    assert len(lines) == 1
    with pytest.raises(ValueError, match="precision"):
        learner.resolve_precision("fp16")


def test_cpu_bf16_detection_reads_the_cpu_flags(tmp_path):
    (tmp_path / "none").write_text("processor : 0\nflags : fpu sse avx2\n")
    assert learner.cpu_bf16_units(tmp_path / "none") is False
    assert learner.cpu_bf16_units(tmp_path / "missing") is False


def test_build_model_without_bf16_units_trains_in_fp32(monkeypatch, capsys):
    monkeypatch.setattr(learner, "cpu_bf16_units", lambda *a: False)
    cfg = TrainConfig(**SMALL, precision="bf16", compile=False)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    assert isinstance(model, learner.CompiledEfoldDDPG) and model.precision == "fp32"
    assert "no bf16 matrix units" in capsys.readouterr().out
    assert learner_label(model) == "eager-fp32"
    venv.close()


def test_a_failed_compile_falls_back_to_eager_and_goes_on(monkeypatch, capsys):
    def broken_compile(fn, **kw):
        def call(*a, **k):
            raise RuntimeError("inductor: no C++ compiler\nlong trace")

        return call

    monkeypatch.setattr(learner.th, "compile", broken_compile)
    cfg, venv, _ = _filled_model()
    model = build_model(TrainConfig(**SMALL, compile=True), venv)
    assert learner_label(model) == "compiled-fp32"
    model.learn(total_timesteps=300, progress_bar=False)  # past learning_starts: gradient steps ran
    out = capsys.readouterr().out
    assert out.count("torch.compile failed") == 1 and "RuntimeError: inductor: no C++ compiler" in out
    assert model.compile_fallback is not None and learner_label(model) == "eager-fp32"
    assert model._n_updates > 0 and np.isfinite(model.last_losses["critic_loss"])
    venv.close()


def test_eager_fp32_is_the_old_learner_and_old_configs_resume_eager():
    cfg = TrainConfig(**SMALL, compile=False, precision="fp32")
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    assert type(model) is EfoldDDPG and learner_label(model) == "eager-fp32"
    assert TrainConfig.from_json({"reward": "sparse", "seed": 0}).compile is False
    assert TrainConfig().compile is True and TrainConfig().precision == "fp32"
    venv.close()
    for bad in (dict(precision="fp16"), dict(compile="yes"), dict(async_validation=1), dict(recipe="Bad Name")):
        with pytest.raises(ValueError):
            TrainConfig(**bad).validate()


def _snapshot(tmp_path):
    from efold_lib.policies import save_policy

    cfg, venv, model = _filled_model()
    policy = export_policy(model, venv, cfg)
    venv.close()
    save_policy(policy, tmp_path / "snap", {"epoch": 1})
    return policy, tmp_path / "snap"


def test_the_async_validators_row_equals_a_synchronous_validation_of_the_snapshot(tmp_path):
    policy, snap = _snapshot(tmp_path)
    sync = validation_numbers(policy, 3, 3, 10_000)
    v = AsyncValidator("sparse", 3, 3, 10_000)
    try:
        v.submit(7, snap, {"epoch": 7, "env_steps": 70})
        rows = v.ready(wait=True)
    finally:
        v.close()
    assert len(rows) == 1
    row, _ = rows[0]
    assert row["epoch"] == 7 and row["env_steps"] == 70 and "validator_note" not in row
    assert {k: row[k] for k in sync} == sync


def test_a_killed_validator_is_retried_and_noted(tmp_path):
    policy, snap = _snapshot(tmp_path)
    v = AsyncValidator("sparse", 2, 2, 10_000)
    try:
        v.submit(1, snap, {"epoch": 1})
        os.kill(v.worker_pid(), signal.SIGKILL)
        v.submit(2, snap, {"epoch": 2})
        rows = v.ready(wait=True)
    finally:
        v.close()
    assert [r["epoch"] for r, _ in rows] == [1, 2]  # in order, one row each
    first = rows[0][0]
    assert (
        "validator crashed" in first["validator_note"]
        and first["success_01"] == validation_numbers(policy, 2, 2, 10_000)["success_01"]
    )
    assert v.restarts >= 1


def test_training_goes_on_when_its_validator_is_killed(tmp_path, monkeypatch):
    import efold_lib.validator as val

    killed = []
    real_submit = val.AsyncValidator.submit

    def submit_then_kill(self, *a, **k):
        real_submit(self, *a, **k)
        if not killed:
            killed.append(self.worker_pid())
            os.kill(killed[0], signal.SIGKILL)

    monkeypatch.setattr(val.AsyncValidator, "submit", submit_then_kill)
    cfg = TrainConfig(**SMALL, epochs=3, compile=False, async_validation=True, keep_top=2)
    r = train(cfg, tmp_path / "run", progress=False)
    assert r.epochs == 3 and killed
    with open(tmp_path / "run" / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(x["epoch"]) for x in rows] == [1, 2, 3]
    assert "validator crashed" in rows[0]["validator_note"] and rows[0]["success_01"] != ""
    assert all(x["success_01"] != "" for x in rows)
    assert (tmp_path / "run" / "best" / "policy.json").exists() and not (tmp_path / "run" / "pending").exists()
    assert len(list((tmp_path / "run" / "top").glob("epoch_*"))) == 2
