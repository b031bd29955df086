"""The bench's training measurements (``python -m efold_lib bench``): the recipes it trains, the epoch profiles,
the rollout's action selection and one HER minibatch. :mod:`efold_lib.bench` runs them beside the others, each in a
fresh process."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from efold_lib.profiling import call_rate

TRAIN_RECIPES: dict[str, dict[str, Any]] = {
    "ddpg": {"algo": "ddpg", "compile": False},
    "ddpg_compiled": {"algo": "ddpg", "compile": True},
    "ddpg_compiled_bf16": {"algo": "ddpg", "compile": True, "precision": "bf16"},
    "ddpg_compiled_bf16critic": {"algo": "ddpg", "compile": True, "precision": "bf16critic"},
    "ddpg_collector": {"algo": "ddpg", "compile": True, "collector": "process"},
    "ddpg_collector_bf16": {"algo": "ddpg", "compile": True, "precision": "bf16", "collector": "process"},
    "ddpg_collector_bf16critic": {"algo": "ddpg", "compile": True, "precision": "bf16critic", "collector": "process"},
    "ddpg_1to1": {"algo": "ddpg", "gradient_steps_per_cycle": 200},
    "tqc": {"algo": "tqc"},
    "sac": {"algo": "sac"},
}
"""Recipes timed by the bench: the paper's DDPG (40 gradient steps per 2 episodes) on the eager fp32 learner (the
path before the compiled one), on the compiled fp32, bf16 and bf16critic learners (:mod:`efold_lib.learner`), the
compiled fp32, bf16 and bf16critic ones with the rollouts in a second process one cycle ahead
(``collector = "process"``: one run on both cores), DDPG with SB3's default ratio of one gradient step per env step,
and the stronger recipes of :mod:`efold_lib.train`."""

PROFILES: dict[str, dict[str, Any]] = {
    "eager": {"compile": False, "sb3_her": True},
    "compiled": {"compile": True},
    "compiled_bf16": {"compile": True, "precision": "bf16"},
    "compiled_bf16critic": {"compile": True, "precision": "bf16critic"},
    "twocore": {"compile": True, "precision": "bf16", "overlap": True},
}
"""Epoch profiles (:func:`efold_lib.profiling.profile_epoch`) of the paper's recipe: the path before the speed work
(the eager learner and SB3's HER sampler), the compiled fp32, bf16 and bf16critic learners with the cached HER
sampler, and one run using both cores: the bf16 learner on one, the validation overlapped in
the second process on the other (a second torch thread for the learner would compete with that validation)."""


def _m_profile(name: str, seconds: float) -> dict[str, Any]:
    from efold_lib.profiling import profile_epoch
    from efold_lib.train import TrainConfig

    kw = dict(PROFILES[name])
    overlap = kw.pop("overlap", False)
    sb3_her = kw.pop("sb3_her", False)
    full = seconds >= 20  # a full-length bench profiles a whole epoch; --quick a fifth of one
    cycles, trials = (50, 50) if full else (10, 10)
    cfg = TrainConfig(
        reward="sparse", seed=0, cycles_per_epoch=cycles, val_trials=trials, val_standard_episodes=trials, **kw
    )
    out = profile_epoch(cfg, overlap_validation=overlap, sb3_her=sb3_her)
    out["cycles"] = cycles
    out["scale_to_epoch"] = 50 / cycles
    return out


def _m_train(recipe: str, seconds: float) -> dict[str, Any]:
    import torch

    from efold_lib.train import TrainConfig, build_model, make_vec_env
    from efold_lib.training.loop import learner_label

    torch.set_num_threads(1)
    cfg = TrainConfig(reward="dense", seed=0, learning_starts=200, buffer_size=20_000, **TRAIN_RECIPES[recipe])
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    try:
        model.learn(total_timesteps=400, progress_bar=False)  # past learning_starts: updates run from here on
        steps = 200 * max(1, int(round(seconds * 150 / 200 / (5 if recipe == "ddpg_1to1" else 1))))
        col = getattr(model, "collector", None)
        w0, i0, l0 = (0.0, 0.0, 0.0) if col is None else (col.worker_cpu_s, col.worker_idle_s, col.learner_wait_s)
        n0, g0, t0, c0 = model.num_timesteps, model._n_updates, time.perf_counter(), time.process_time()
        model.learn(total_timesteps=steps, reset_num_timesteps=False, progress_bar=False)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        worker_cpu = 0.0 if col is None else col.worker_cpu_s - w0
        waits = (
            {}
            if col is None
            else {"collector_idle_s": col.worker_idle_s - i0, "learner_wait_s": col.learner_wait_s - l0}
        )
    finally:
        if hasattr(model, "close_collector"):
            model.close_collector()
        venv.close()
    n = model.num_timesteps - n0
    return {
        "env_steps": int(n),
        "seconds": dt,
        "env_steps_per_s": n / dt,
        "gradient_steps_per_s": (model._n_updates - g0) / dt,
        "gradient_steps_per_env_step": (model._n_updates - g0) / max(1, n),
        # this process's CPU plus the collector's (its cycles taken during the timing; one in flight is not)
        "core_s_per_10k_steps": (cpu + worker_cpu) * 10_000 / max(1, n),
        "collector_core_s_per_10k_steps": worker_cpu * 10_000 / max(1, n),
        # how the gradient steps actually ran: a CPU without bf16 units, or a failed compile, falls back
        "learner": learner_label(model),
        **waits,
    }


def m_rollout_action(seconds: float) -> dict[str, Any]:
    """The training rollout's action selection, one env: SB3's torch ``predict`` vs the NumPy actor of EfoldDDPG."""
    import torch
    from stable_baselines3 import DDPG

    from efold_lib.train import TrainConfig, build_model, make_vec_env

    torch.set_num_threads(1)
    cfg = TrainConfig(reward="dense", seed=0, learning_starts=100, buffer_size=5_000)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    obs = venv.reset()
    torch_rate, _ = call_rate(lambda: DDPG.predict(model, obs), seconds / 2)
    numpy_rate, _ = call_rate(lambda: model.predict(obs), seconds / 2)
    diff = float(np.max(np.abs(model.predict(obs)[0] - DDPG.predict(model, obs)[0])))
    venv.close()
    return {
        "torch_us": 1e6 / torch_rate,
        "numpy_us": 1e6 / numpy_rate,
        "speedup": numpy_rate / torch_rate,
        "max_abs_diff": diff,
    }


def m_her_sample(seconds: float) -> dict[str, Any]:
    """One HER minibatch (256, the recipes' size) from a full buffer of the recipes' 10^6 transitions in 100-step
    episodes: SB3's ``HerReplayBuffer.sample`` vs the cached sampler, and whether the batches are the same."""
    import torch
    from stable_baselines3 import HerReplayBuffer

    from efold_lib.train import TrainConfig, build_model, make_vec_env

    torch.set_num_threads(1)
    cfg = TrainConfig(reward="sparse", seed=0)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    buf, rng = model.replay_buffer, np.random.default_rng(0)
    n = buf.buffer_size
    for store in (buf.observations, buf.next_observations):
        for arr in store.values():
            arr[:] = rng.standard_normal(arr.shape, dtype=np.float32)
    buf.actions[:] = rng.uniform(-1, 1, buf.actions.shape).astype(np.float32)
    buf.ep_start[:, 0] = (np.arange(n) // cfg.episode_steps) * cfg.episode_steps
    buf.ep_length[:] = cfg.episode_steps
    buf.pos, buf.full = 0, True
    buf.mark_changed()
    sb3 = HerReplayBuffer.sample.__get__(buf)
    same = True
    for seed in range(3):
        np.random.seed(seed)
        a = sb3(256, env=venv)
        np.random.seed(seed)
        b = buf.sample(256, env=venv)
        same = same and all(
            torch.equal(x[k], y[k])
            for x, y in ((a.observations, b.observations), (a.next_observations, b.next_observations))
            for k in x
        )
        same = same and torch.equal(a.rewards, b.rewards) and torch.equal(a.actions, b.actions)
    sb3_rate, _ = call_rate(lambda: sb3(256, env=venv), seconds / 2)
    fast_rate, _ = call_rate(lambda: buf.sample(256, env=venv), seconds / 2)
    venv.close()
    return {"sb3_us": 1e6 / sb3_rate, "cached_us": 1e6 / fast_rate, "speedup": fast_rate / sb3_rate, "same": same}
