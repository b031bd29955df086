"""Where one training epoch's time goes: env stepping, rollout actions, HER storage and sampling, gradient steps,
target updates, validation and checkpointing, in seconds and in % of the epoch.

:func:`profile_epoch` builds a run of ``cfg`` (the recipe's shapes), collects ``learning_starts`` steps and one
cycle untimed (so a compiled learner has compiled), then trains one epoch with a timer around each part, and
validates and checkpoints it as the training loop does. Each part is timed in wall-clock seconds and in this
process's CPU seconds (core-seconds: what a campaign of runs sharing the cores pays). Used by
``python -m efold_lib bench`` (the ``train_profile_*`` rows).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

PARTS: tuple[str, ...] = (
    "env_step",
    "rollout_action",
    "her_store",
    "her_sample",
    "gradient_steps",
    "target_update",
    "rollout_other",
    "validation",
    "checkpoint",
)
"""The parts of an epoch, in the order of the profile table. ``rollout_other`` is SB3's loop, the exploration
noise and the input normaliser: the epoch's training time minus the timed parts."""


class _Timer:
    def __init__(self) -> None:
        self.wall: dict[str, float] = dict.fromkeys(PARTS, 0.0)
        self.cpu: dict[str, float] = dict.fromkeys(PARTS, 0.0)
        self.calls: dict[str, int] = dict.fromkeys(PARTS, 0)
        self.active = False

    def wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*a: Any, **k: Any) -> Any:
            if not self.active:
                return fn(*a, **k)
            w, c = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self.wall[part] += time.perf_counter() - w
                self.cpu[part] += time.process_time() - c
                self.calls[part] += 1

        return timed


def call_rate(fn: Callable[[], Any], seconds: float, min_calls: int = 20) -> tuple[float, int]:
    """Calls of ``fn`` per second over about ``seconds`` (after 5 warm-up calls), and how many were timed."""
    for _ in range(5):
        fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        if n >= min_calls and time.perf_counter() - t0 >= seconds:
            break
    return n / (time.perf_counter() - t0), n


def profile_epoch(
    cfg: Any, validate: bool = True, overlap_validation: bool = False, sb3_her: bool = False
) -> dict[str, Any]:
    """Profile one epoch of ``cfg`` (a :class:`efold_lib.train.TrainConfig`); see the module docstring.

    ``overlap_validation``: the validation runs in the asynchronous validator's second process *while* the epoch
    trains (as ``TrainConfig.async_validation`` does in steady state, validating the epoch before), so the epoch's
    wall clock is the longer of the two, and the training's env steps/s is measured with the other core busy.

    ``sb3_her``: minibatches from SB3's own ``HerReplayBuffer.sample`` instead of the cached sampler of
    :class:`efold_lib.training.her.EfoldHerReplayBuffer` (the same batches; the path before that cache).

    Returns ``{"parts": {part: {"s", "cpu_s", "pct", "calls"}}, "epoch_s", "epoch_cpu_s", "train_s",
    "train_cpu_s", "env_steps", "gradient_steps", "learner"}``; ``pct`` is of the whole epoch (wall clock)."""
    import stable_baselines3.common.utils as sb3_utils
    import torch

    import efold_lib.train as tr
    import efold_lib.training.extensions as ext
    from efold_lib.env import make_env
    from efold_lib.validator import validation_numbers

    cfg.validate()
    torch.set_num_threads(max(1, int(cfg.threads)))
    venv = tr.make_vec_env(cfg)
    model = tr.build_model(cfg, venv)
    timer = _Timer()
    for env in venv.venv.envs:  # the wrapped training env inside the DummyVecEnv
        env.step = timer.wrap("env_step", env.step)
    model.predict = timer.wrap("rollout_action", model.predict)
    buf = model.replay_buffer
    buf.add = timer.wrap("her_store", buf.add)
    if sb3_her:
        from stable_baselines3 import HerReplayBuffer

        buf.sample = HerReplayBuffer.sample.__get__(buf)
    buf.sample = timer.wrap("her_sample", buf.sample)
    real_polyak = sb3_utils.polyak_update
    timed_polyak = timer.wrap("target_update", real_polyak)
    sb3_utils.polyak_update, ext.polyak_update = timed_polyak, timed_polyak
    real_train = model.train
    grad_wall = [0.0, 0.0]

    def timed_train(*a: Any, **k: Any) -> Any:
        w, c = time.perf_counter(), time.process_time()
        try:
            return real_train(*a, **k)
        finally:
            if timer.active:
                grad_wall[0] += time.perf_counter() - w
                grad_wall[1] += time.process_time() - c

    model.train = timed_train
    try:
        warm = cfg.learning_starts + cfg.episodes_per_cycle * cfg.episode_steps
        model.learn(total_timesteps=warm, progress_bar=False)  # untimed: fills learning_starts, compiles
        n0, g0 = model.num_timesteps, model._n_updates
        validator, snap_dir = None, None
        if overlap_validation:
            from efold_lib.policies import save_policy
            from efold_lib.validator import AsyncValidator

            snap_dir = tempfile.TemporaryDirectory()
            save_policy(tr.export_policy(model, venv, cfg), snap_dir.name, {"epoch": 0})
            validator = AsyncValidator(cfg.reward, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed)
            validator.submit(0, snap_dir.name, {"epoch": 0})
        timer.active = True
        w0, c0 = time.perf_counter(), time.process_time()
        model.learn(total_timesteps=cfg.steps_per_epoch, reset_num_timesteps=False, progress_bar=False)
        train_s, train_cpu = time.perf_counter() - w0, time.process_time() - c0
        overlapped_s = 0.0
        if validator is not None:
            validator.ready(wait=True)
            overlapped_s = time.perf_counter() - w0  # from the epoch's start to the validation's end
            validator.close()
            snap_dir.cleanup()
            validate = False
        # the gradient steps: the train() calls less their sampling and target updates
        timer.wall["gradient_steps"] = grad_wall[0] - timer.wall["her_sample"] - timer.wall["target_update"]
        timer.cpu["gradient_steps"] = grad_wall[1] - timer.cpu["her_sample"] - timer.cpu["target_update"]
        timer.calls["gradient_steps"] = model._n_updates - g0
        timed = ("env_step", "rollout_action", "her_store", "her_sample", "gradient_steps", "target_update")
        timer.wall["rollout_other"] = train_s - sum(timer.wall[p] for p in timed)
        timer.cpu["rollout_other"] = train_cpu - sum(timer.cpu[p] for p in timed)
        if validate:
            policy = tr.export_policy(model, venv, cfg)
            val_env, std_env = (
                make_env(reward=cfg.reward, max_steps=300, goal_rate=True),
                make_env(reward="sparse", max_steps=100, goal_rate=True),
            )
            w, c = time.perf_counter(), time.process_time()
            validation_numbers(policy, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed, val_env, std_env)
            timer.wall["validation"], timer.cpu["validation"] = time.perf_counter() - w, time.process_time() - c
            timer.calls["validation"] = 1
            val_env.close()
            std_env.close()
        with tempfile.TemporaryDirectory() as tmp:
            w, c = time.perf_counter(), time.process_time()
            tr.save_checkpoint(Path(tmp), model, venv, cfg, {"epoch": 1, "env_steps": model.num_timesteps})
            timer.wall["checkpoint"], timer.cpu["checkpoint"] = time.perf_counter() - w, time.process_time() - c
            timer.calls["checkpoint"] = 1
        label = tr.learner_label(model)
        env_steps, grad_steps = model.num_timesteps - n0, model._n_updates - g0
    finally:
        sb3_utils.polyak_update, ext.polyak_update = real_polyak, real_polyak
        venv.close()
    epoch_s = max(train_s, overlapped_s) + timer.wall["validation"] + timer.wall["checkpoint"]
    epoch_cpu = train_cpu + timer.cpu["validation"] + timer.cpu["checkpoint"]
    parts = {
        p: {"s": timer.wall[p], "cpu_s": timer.cpu[p], "pct": 100.0 * timer.wall[p] / epoch_s, "calls": timer.calls[p]}
        for p in PARTS
    }
    return {
        "parts": parts,
        "epoch_s": epoch_s,
        "epoch_cpu_s": epoch_cpu,
        "train_s": train_s,
        "train_cpu_s": train_cpu,
        "env_steps": int(env_steps),
        "gradient_steps": int(grad_steps),
        "learner": label,
        "overlapped_validation_s": overlapped_s if overlap_validation else None,
    }


def profile_markdown(profiles: dict[str, dict[str, Any]]) -> str:
    """A markdown table of several :func:`profile_epoch` results side by side (seconds and % of the epoch)."""
    names = list(profiles)
    head = "| part | " + " | ".join(f"{n}: s (%)" for n in names) + " |"
    lines = [head, "|---|" + "---:|" * len(names)]
    for p in PARTS:
        cells = [f"{profiles[n]['parts'][p]['s']:.2f} ({profiles[n]['parts'][p]['pct']:.1f} %)" for n in names]
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines.append("| **epoch** | " + " | ".join(f"**{profiles[n]['epoch_s']:.1f}**" for n in names) + " |")
    lines.append(
        "| core-seconds (process CPU) | " + " | ".join(f"{profiles[n]['epoch_cpu_s']:.1f}" for n in names) + " |"
    )
    return "\n".join(lines)


def learner_budget(base: dict[str, Any], fast: dict[str, Any], target: float = 0.6) -> dict[str, Any]:
    """What a validated epoch's ``target`` x ``base``'s core-seconds leaves for ``fast``'s gradient steps.

    Both are :func:`profile_epoch` results. Everything but ``fast``'s ``gradient_steps`` part (env steps, rollouts,
    HER, validation, checkpoints) is kept as measured; the budget is what remains of ``target * base`` core-seconds,
    per epoch and per gradient step. ``floor_ratio`` is ``fast``'s epoch against ``base``'s with free gradient steps:
    no learner reaches a ratio below it unless the rest gets cheaper too."""
    if not (math.isfinite(target) and target > 0):
        raise ValueError(f"target must be a finite ratio > 0, got {target!r}")
    base_s, fast_s = float(base["epoch_cpu_s"]), float(fast["epoch_cpu_s"])
    grad = fast["parts"]["gradient_steps"]
    grad_s = float(grad.get("cpu_s", grad["s"]))
    rest_s = fast_s - grad_s
    budget_s = target * base_s - rest_s
    n = int(fast["gradient_steps"])
    return {
        "target": float(target),
        "ratio": fast_s / base_s,
        "floor_ratio": rest_s / base_s,
        "gradient_s": grad_s,
        "gradient_ms_per_step": 1000.0 * grad_s / n,
        "budget_s": budget_s,
        "budget_ms_per_step": 1000.0 * budget_s / n if budget_s > 0 else 0.0,
    }
