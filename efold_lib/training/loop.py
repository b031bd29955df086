"""The training loop: epochs of cycles, validation (in the loop or in a second process), top-k epochs, checkpoints."""

from __future__ import annotations

import csv
import functools
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch as th

from efold_lib.common import cpu_model
from efold_lib.env import make_env
from efold_lib.training.build import build_model, export_policy, make_vec_env, reward_kwargs
from efold_lib.training.checkpoints import (
    load_checkpoint,
    load_replay_buffer,
    rescore_replay_buffer,
    restore,
    save_checkpoint,
    save_replay_buffer,
)
from efold_lib.training.config import CHECKPOINT, PENDING, PROGRESS, PROGRESS_FIELDS, STOP, TOP, TrainConfig
from efold_lib.training.runlock import run_lock
from efold_lib.validator import AsyncValidator, validation_numbers


@dataclass
class RunResult:
    run_dir: Path
    epochs: int
    env_steps: int
    wall_clock_s: float
    last: dict[str, Any] = field(default_factory=dict)
    best: dict[str, Any] = field(default_factory=dict)


def versions() -> dict[str, str]:
    import gymnasium_robotics
    import mujoco
    import stable_baselines3

    return {
        "python": platform.python_version(),
        "torch": th.__version__,
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
        "gymnasium": gymnasium.__version__,
        "gymnasium_robotics": gymnasium_robotics.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}",
        "cpu": cpu_model() or "unknown",
    }


def _read_progress(path: Path, upto_epoch: int) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["epoch"]) <= upto_epoch]


def _write_progress(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=PROGRESS_FIELDS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in PROGRESS_FIELDS})
    os.replace(tmp, path)


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    progress: bool = True,
    max_minutes: float | None = None,
    keep_buffer_at_end: bool = False,
) -> RunResult:
    """Train (or resume) one run in ``out_dir``; see the module docstring.

    ``max_minutes`` stops cleanly after the epoch that crosses that wall-clock budget (for staged runs); so does a
    :data:`STOP` file in ``out_dir``, which is removed when it is obeyed. ``keep_buffer_at_end`` writes the replay
    buffer also when ``cfg.epochs`` is reached (a recipe's stage that the next stage goes on from).

    One process trains a folder at a time (:func:`efold_lib.training.runlock.run_lock`): a second one raises
    :class:`~efold_lib.training.runlock.RunLockedError` before it reads or writes anything there.
    """
    cfg.validate()
    run_dir = Path(out_dir)
    with run_lock(run_dir):
        return _train(cfg, run_dir, progress, max_minutes, keep_buffer_at_end)


def _train(  # noqa: C901 - one loop: stages, epochs, validation and its two paths, checkpoints
    cfg: TrainConfig, run_dir: Path, progress: bool, max_minutes: float | None, keep_buffer_at_end: bool
) -> RunResult:
    th.set_num_threads(max(1, int(cfg.threads)))
    run_dir.mkdir(parents=True, exist_ok=True)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    payload = load_checkpoint(run_dir)
    state: dict[str, Any] = {
        "epoch": 0,
        "env_steps": 0,
        "gradient_steps": 0,
        "wall_clock_s": 0.0,
        "stages": 0,
        "best_success_01": -1.0,
        "buffer_losses": 0,
    }
    if payload is not None:
        saved_cfg = TrainConfig.from_json(json.loads(payload["config"]))
        if (saved_cfg.reward, saved_cfg.algo, saved_cfg.seed) != (cfg.reward, cfg.algo, cfg.seed):
            raise ValueError(f"{run_dir} holds a run of {saved_cfg.reward}/{saved_cfg.algo}/seed {saved_cfg.seed}")
        now = cfg.to_json()
        changed = {
            k: (v, now[k])
            for k, v in saved_cfg.to_json().items()
            if k not in ("epochs", "threads", "overrides") and v != now[k]
        }
        if changed:
            print(
                f"note: {run_dir} resumes with changed settings: "
                + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items())
            )
        saved_state = restore(model, venv, payload)
        state.update(saved_state)
        kept = load_replay_buffer(run_dir, model, state["env_steps"]) if cfg.keep_buffer else 0
        if kept and reward_kwargs(saved_cfg) != reward_kwargs(cfg):
            print(
                f"note: the reward changed; {rescore_replay_buffer(model)} of the {kept} restored transitions' "
                "stored rewards re-scored"
            )
        if "buffer_losses" not in saved_state:  # a checkpoint from before buffers were kept: every resume lost it
            state["buffer_losses"] = max(0, int(state.get("stages", 1)) - 1)
        if not kept:
            # no buffer to go on with: collect fresh data before updating again
            model.learning_starts = model.num_timesteps + cfg.learning_starts
            state["buffer_losses"] = int(state["buffer_losses"]) + 1
        print(
            f"resumed {run_dir} at epoch {state['epoch']} ({state['env_steps']} env steps) from {payload['path']}"
            f"; replay buffer: {f'{kept} transitions restored' if kept else 'empty'}"
        )
    elif cfg.init_from:
        from efold_lib.staged import CHECKPOINTS_DIR
        from efold_lib.training.checkpoints import read_checkpoint
        from efold_lib.training.warmstart import warm_start

        parent = CHECKPOINTS_DIR / cfg.init_from / CHECKPOINT
        if not parent.exists():
            raise FileNotFoundError(f"init_from: {parent} not found")
        done = warm_start(model, venv, read_checkpoint(parent), cfg)
        state["init_from"] = {"run": cfg.init_from, **done}
        print(f"started {run_dir} from {parent} (widened: {', '.join(done['widened']) or 'nothing'})")
    state["stages"] = int(state.get("stages", 0)) + 1
    rows = _read_progress(run_dir / PROGRESS, state["epoch"])
    (run_dir / "config.json").write_text(json.dumps(cfg.to_json(), indent=2))

    val_env = make_env(reward=cfg.reward, max_steps=300, goal_rate=True)
    std_env = make_env(reward="sparse", max_steps=100, goal_rate=True)
    validator = (
        AsyncValidator(cfg.reward, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed)
        if cfg.async_validation
        else None
    )

    def finish(row: dict[str, Any], policy: Any, at: dict[str, Any]) -> None:
        """One validated epoch: its row in the curve, the latest / best / top-k policies."""
        rows.append(row)
        _write_progress(run_dir / PROGRESS, rows)
        meta = sidecar_meta(cfg, {**at, "stages": state["stages"]}, row)
        _save_policy_dir(policy, run_dir / "policy", meta)
        if row.get("success_01", "") == "":  # the validator gave up on this epoch: nothing to rank it by
            return
        if row["success_01"] > state["best_success_01"]:
            state["best_success_01"] = row["success_01"]
            _save_policy_dir(policy, run_dir / "best", meta)
        if cfg.keep_top > 0:
            _keep_top(run_dir / TOP, policy, meta, [r for r in rows if r.get("success_01", "") != ""], cfg.keep_top)
        if bar is not None:
            bar.set_postfix(succ=f"{row['success_01']:.2f}", std=f"{row['standard_success']:.2f}", drops=row["drops"])

    start_wall = time.time() - float(state["wall_clock_s"])
    stage_start = time.time()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=cfg.epochs, initial=state["epoch"], desc=f"{cfg.algo}/{cfg.reward}/seed{cfg.seed}", unit="epoch"
        )
    try:
        while state["epoch"] < cfg.epochs:
            t0 = time.time()
            model.learn(total_timesteps=cfg.steps_per_epoch, reset_num_timesteps=False, progress_bar=False)
            state["epoch"] += 1
            state["env_steps"] = int(model.num_timesteps)
            state["gradient_steps"] = int(model._n_updates)
            epoch_rate = cfg.steps_per_epoch / max(time.time() - t0, 1e-9)
            if state["epoch"] % cfg.eval_every == 0 or state["epoch"] == cfg.epochs:
                policy = export_policy(model, venv, cfg)
                state["wall_clock_s"] = time.time() - start_wall
                row = {
                    "epoch": state["epoch"],
                    "env_steps": state["env_steps"],
                    "gradient_steps": state["gradient_steps"],
                    "wall_clock_s": round(state["wall_clock_s"], 1),
                    "env_steps_per_s": round(epoch_rate, 1),
                    "learner": learner_label(model),
                    **{k: round(v, 5) for k, v in getattr(model, "last_losses", {}).items()},
                }
                if validator is not None:
                    snap = run_dir / PENDING / f"epoch_{state['epoch']:04d}"
                    _save_policy_dir(policy, snap, {"epoch": state["epoch"], "pending_validation": True})
                    validator.submit(state["epoch"], snap, row, payload=(policy, dict(state)))
                else:
                    row.update(
                        validation_numbers(
                            policy, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed, val_env, std_env
                        )
                    )
                    finish(row, policy, dict(state))
            if validator is not None:
                for row, (policy, at) in validator.ready():
                    finish(row, policy, at)
            state["wall_clock_s"] = time.time() - start_wall
            save_checkpoint(run_dir, model, venv, cfg, state)
            if bar is not None:
                bar.update(1)
            if max_minutes is not None and time.time() - stage_start > 60.0 * max_minutes:
                print(f"stopping after epoch {state['epoch']}: the {max_minutes} min budget of this stage is spent")
                break
            if (run_dir / STOP).exists():
                (run_dir / STOP).unlink()
                print(f"stopping after epoch {state['epoch']}: {run_dir / STOP} asked for it")
                break
        if validator is not None and validator.pending:  # the stage's last epochs: their rows, then the checkpoint
            for row, (policy, at) in validator.ready(wait=True):
                finish(row, policy, at)
            save_checkpoint(run_dir, model, venv, cfg, state)
        if cfg.keep_buffer and (state["epoch"] < cfg.epochs or keep_buffer_at_end):  # a later stage goes on from it
            save_replay_buffer(run_dir, model, state["env_steps"])
    finally:
        if hasattr(model, "close_collector"):
            model.close_collector()
        if validator is not None:
            validator.close()
            shutil.rmtree(run_dir / PENDING, ignore_errors=True)
        if bar is not None:
            bar.close()
        val_env.close()
        std_env.close()
        venv.close()
    best = max(rows, key=lambda r: float(r["success_01"]), default={})
    return RunResult(
        run_dir,
        int(state["epoch"]),
        int(state["env_steps"]),
        float(state["wall_clock_s"]),
        rows[-1] if rows else {},
        dict(best),
    )


def learner_label(model: Any) -> str:
    """How the model's gradient steps run: ``compiled-fp32``, ``compiled-bf16``, ``eager-bf16`` or ``eager-fp32``
    (the last also for SAC / TQC and for a compile that failed and fell back)."""
    if hasattr(model, "compile_step"):
        compiled = model.compile_step and model.compile_fallback is None
        return f"{'compiled' if compiled else 'eager'}-{model.precision}"
    return "eager-fp32"


@functools.cache
def git_commit() -> str:
    """The repository's commit (``HEAD``, with ``+dirty`` when tracked files differ), or ``"unknown"`` outside git."""
    import subprocess

    from efold_lib.paths import REPO_DIR

    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO_DIR, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_DIR,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def regenerate_command(cfg: TrainConfig) -> str:
    """The one command that trains this run again: its recipe, seed and overrides (or every setting without one)."""

    def flag(k: str, v: Any) -> str:
        if isinstance(v, bool):
            v = "on" if v else "off"
        elif isinstance(v, (list, tuple)):
            v = ",".join(map(str, v))
        return f"--{k.replace('_', '-')} {v}"

    if cfg.recipe:
        extra = " ".join(flag(k, v) for k, v in sorted(cfg.overrides.items()))
        return f"python -m efold_lib train --recipe {cfg.recipe} --seed {cfg.seed}" + (f" {extra}" if extra else "")
    base = TrainConfig().to_json()
    diff = {
        k: v
        for k, v in cfg.to_json().items()
        if k not in ("seed", "reward", "recipe", "overrides") and v != base.get(k)
    }
    extra = " ".join(flag(k, v) for k, v in sorted(diff.items()))
    return f"python -m efold_lib train --reward {cfg.reward} --seed {cfg.seed} --out runs" + (
        f" {extra}" if extra else ""
    )


def sidecar_meta(cfg: TrainConfig, state: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    from efold_lib.training.names import run_name

    return {
        "trained_by": "efold_lib.train",
        "recipe": cfg.recipe,
        "run": run_name(cfg),
        "command": regenerate_command(cfg),
        "git_commit": git_commit(),
        "checkpoint": f"data/checkpoints/{run_name(cfg)}/checkpoint.pt (the run's checkpoint at epoch "
        f"{state['epoch']}, committed with --snapshot)",
        "config": cfg.to_json(),
        "learner": row.get("learner", ""),
        "seed": cfg.seed,
        "reward": cfg.reward,
        "algo": cfg.algo,
        "epoch": state["epoch"],
        "env_steps": state["env_steps"],
        "gradient_steps": state["gradient_steps"],
        "wall_clock_hours": round(state["wall_clock_s"] / 3600.0, 3),
        "training_stages": state.get("stages", 1),
        "replay_buffer_note": _buffer_note(state),
        "validation": {
            k: row.get(k, "") for k in ("success_01", "success_005", "drops", "standard_success", "standard_drops")
        },
        "versions": versions(),
    }


def _buffer_note(state: dict[str, Any]) -> str:
    resumes = max(0, int(state.get("stages", 1)) - 1)
    lost = int(state.get("buffer_losses", resumes))
    if resumes == 0:
        return "trained in one stage (one replay buffer throughout)"
    return (
        f"{resumes} resume(s); the replay buffer was restored at {resumes - lost} and lost at {lost} "
        "(those stages started with an empty buffer)"
    )


def _keep_top(top_dir: Path, policy: Any, meta: dict[str, Any], rows: list[dict[str, Any]], k: int) -> None:
    """Save this epoch's policy under ``top_dir/epoch_NNNN`` and keep only the ``k`` best-validated epochs there
    (ranked by success@0.1, then success@0.05, then fewer drops; a tie keeps the later epoch).

    Only epochs whose policy is in ``top_dir`` compete with this one: the rows of a run from before ``keep_top``
    (or of the run a fork was copied from) have no policy to keep and do not crowd new epochs out."""

    def key(r: dict[str, Any]) -> tuple[float, float, float, int]:
        return float(r["success_01"]), float(r["success_005"]), -float(r["drops"]), int(float(r["epoch"]))

    epoch = int(meta["epoch"])
    present = {int(d.name.split("_")[1]): d for d in top_dir.glob("epoch_*") if d.is_dir()}  # none if no top_dir
    competing = [r for r in rows if int(float(r["epoch"])) in present.keys() | {epoch}]
    keep = {int(float(r["epoch"])) for r in sorted(competing, key=key, reverse=True)[:k]}
    if epoch in keep:
        _save_policy_dir(policy, top_dir / f"epoch_{epoch:04d}", meta)
    for e, d in present.items():
        if e not in keep:
            shutil.rmtree(d)


def _save_policy_dir(policy: Any, directory: Path, meta: dict[str, Any]) -> None:
    from efold_lib.policies import save_policy

    save_policy(policy, directory, meta)
