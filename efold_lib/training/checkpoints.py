"""Checkpoints (atomic, SHA-256 checked, loaded weights-only) and the replay buffer kept between stages."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecNormalize

from efold_lib.common import atomic_write
from efold_lib.training.config import CHECKPOINT, PREVIOUS_CHECKPOINT, REPLAY, TrainConfig


def _atomic_write(path: Path, write: Any) -> None:
    """``write(file)`` into a temp file next to ``path``, fsync, then rename over ``path``: never a partial file."""
    atomic_write(path, write)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    _atomic_write(path, lambda f: th.save(obj, f))


def payload_digest(payload: dict[str, Any]) -> str:
    """SHA-256 over a checkpoint payload's content (keys, strings, numbers and tensor bytes, in sorted key order),
    without its own ``"sha256"`` entry: a flipped bit or an edited tensor changes it."""
    import hashlib

    h = hashlib.sha256()

    def feed(x: Any) -> None:
        if isinstance(x, dict):
            for k in sorted(x, key=str):
                if k in ("sha256", "path"):
                    continue
                h.update(b"k" + str(k).encode())
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            h.update(b"l%d" % len(x))
            for v in x:
                feed(v)
        elif isinstance(x, th.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"t{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).numpy().tobytes())
        else:
            h.update(b"v" + repr(x).encode())

    feed(payload)
    return h.hexdigest()


class CheckpointError(ValueError):
    """A training checkpoint is truncated, foreign or fails its SHA-256 check."""


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load one training checkpoint weights-only (no code in the file runs) and verify its SHA-256.

    Raises :class:`CheckpointError` with the reason (unreadable or truncated, not an efold checkpoint, SHA-256
    mismatch). Checkpoints written before the digest existed load with ``payload["sha256"] = None``.
    """
    path = Path(path)
    try:
        payload = th.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - truncated, foreign, or a pickle that wants to run code
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(f"{path}: cannot be loaded weights-only ({type(exc).__name__}: {first[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != "efold-checkpoint-1":
        raise CheckpointError(f"{path}: not an efold checkpoint")
    want = payload.get("sha256")
    if want is not None:
        got = payload_digest(payload)
        if got != want:
            raise CheckpointError(
                f"{path}: SHA-256 mismatch (recorded {want[:16]}..., content {got[:16]}...): "
                "the file was modified or corrupted"
            )
    else:
        payload["sha256"] = None
    payload["path"] = str(path)
    return payload


def save_checkpoint(run_dir: Path, model: Any, venv: VecNormalize, cfg: TrainConfig, state: dict[str, Any]) -> Path:
    """Write ``checkpoint.pt`` atomically; the previous one is kept as ``checkpoint.prev.pt``.

    Order of operations, so that a kill at any point leaves a loadable checkpoint: the new payload goes to a temp
    file (fsync), the current checkpoint is hard-linked (or copied) to ``checkpoint.prev.pt`` through a temp name
    and an atomic rename, and only then the temp file is renamed over ``checkpoint.pt``. There is no moment
    without a complete ``checkpoint.pt`` or ``checkpoint.prev.pt``. The payload records the SHA-256 of its
    content (:func:`payload_digest`), checked on load. It holds only tensors, numbers and strings, so it loads
    with ``torch.load(weights_only=True)``.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": "efold-checkpoint-1",
        "config": json.dumps(cfg.to_json()),
        "state": json.dumps(state),
        "policy": model.policy.state_dict(),
        "optimizers": {name: opt.state_dict() for name, opt in _optimizers(model).items()},
        "vecnorm": {
            key: {"mean": th.as_tensor(rms.mean), "var": th.as_tensor(rms.var), "count": float(rms.count)}
            for key, rms in venv.obs_rms.items()
        },
    }
    payload["sha256"] = payload_digest(payload)
    final = run_dir / CHECKPOINT
    tmp = run_dir / (CHECKPOINT + ".new")
    _atomic_torch_save(payload, tmp)
    if final.exists():
        prev_tmp = run_dir / (PREVIOUS_CHECKPOINT + ".new")
        prev_tmp.unlink(missing_ok=True)
        try:
            os.link(final, prev_tmp)
        except OSError:  # a file system without hard links
            shutil.copyfile(final, prev_tmp)
        os.replace(prev_tmp, run_dir / PREVIOUS_CHECKPOINT)
    os.replace(tmp, final)
    return final


def _optimizers(model: Any) -> dict[str, th.optim.Optimizer]:
    opts = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    if getattr(model, "ent_coef_optimizer", None) is not None:
        opts["ent_coef"] = model.ent_coef_optimizer
    return opts


def load_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest loadable checkpoint of a run (falls back to the previous one), or ``None``.

    Loads weights-only (no code in the file is executed) and checks each file's SHA-256
    (:func:`read_checkpoint`); a file that fails is reported on stdout and skipped.
    """
    for name in (CHECKPOINT, PREVIOUS_CHECKPOINT):
        path = Path(run_dir) / name
        if not path.exists():
            continue
        try:
            return read_checkpoint(path)
        except CheckpointError as exc:  # truncated, foreign or tampered: say so, try the previous one
            print(f"warning: {exc}; trying the previous checkpoint")
    return None


_BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length")


def save_replay_buffer(run_dir: Path, model: Any, env_steps: int) -> Path:
    """Write the model's (HER) replay buffer to ``run_dir/replay_buffer.npz`` atomically (temp file, fsync, rename).

    Only the filled part is written, as plain arrays (no pickle), with ``meta`` = ``[env_steps, buffer_size,
    n_envs, pos, full]`` so that :func:`load_replay_buffer` uses it only with the checkpoint of the same step.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    arrays: dict[str, np.ndarray] = {
        "meta": np.array([env_steps, buf.buffer_size, buf.n_envs, buf.pos, int(buf.full)], dtype=np.int64),
        "current_ep_start": np.asarray(buf._current_ep_start),
    }
    for key, v in buf.observations.items():
        arrays[f"obs.{key}"] = v[:n]
    for key, v in buf.next_observations.items():
        arrays[f"next.{key}"] = v[:n]
    for name in _BUFFER_ARRAYS:
        arrays[name] = getattr(buf, name)[:n]
    final = Path(run_dir) / REPLAY
    _atomic_write(final, lambda f: np.savez(f, **arrays))
    return final


def replay_buffer_header(run_dir: Path) -> tuple[int, int] | None:
    """``(env_steps it was written at, transitions it holds)`` of ``run_dir/replay_buffer.npz``, read from its
    ``meta`` array alone (:func:`save_replay_buffer`); ``None`` when there is no readable file."""
    import zipfile

    path = Path(run_dir) / REPLAY
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            env_steps, size, _, pos, full = (int(x) for x in z["meta"][:5])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None
    return env_steps, (size if full else pos)


def load_replay_buffer(run_dir: Path, model: Any, env_steps: int) -> int:
    """Restore ``run_dir/replay_buffer.npz`` into the model's buffer; returns the transitions restored (0: none).

    The file is used only when it was written at ``env_steps`` (the checkpoint being resumed) for a buffer of the
    same size; a stale, foreign or damaged file is reported and ignored (the run then starts with an empty buffer).
    Loads with ``allow_pickle=False``: no code in the file runs.
    """
    import zipfile

    path = Path(run_dir) / REPLAY
    if not path.exists():
        return 0
    buf = model.replay_buffer
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = [int(x) for x in z["meta"]]
            if meta[:3] != [int(env_steps), buf.buffer_size, buf.n_envs]:
                print(
                    f"warning: {path} is from step {meta[0]} (buffer {meta[1]} x {meta[2]}), the checkpoint from "
                    f"step {env_steps}: not used, starting with an empty buffer"
                )
                return 0
            pos, full = meta[3], bool(meta[4])
            n = buf.buffer_size if full else pos
            pairs = [(buf.observations[k], z[f"obs.{k}"]) for k in buf.observations]
            pairs += [(buf.next_observations[k], z[f"next.{k}"]) for k in buf.next_observations]
            pairs += [(getattr(buf, name), z[name]) for name in _BUFFER_ARRAYS]
            for dst, src in pairs:
                if src.shape != (n, *dst.shape[1:]):
                    raise ValueError(f"array of shape {src.shape}, expected {(n, *dst.shape[1:])}")
            for dst, src in pairs:
                dst[:n] = src
            buf._current_ep_start[:] = z["current_ep_start"]
            buf.pos, buf.full = pos, full
            if hasattr(buf, "mark_changed"):  # the arrays were written by hand: drop the sampler's cache
                buf.mark_changed()
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        print(f"warning: {path} cannot be used ({exc}); starting with an empty buffer")
        return 0
    return n


def rescore_replay_buffer(model: Any) -> int:
    """Recompute the stored rewards of the model's replay buffer with its env's current ``compute_reward``.

    HER recomputes the reward of every relabelled sample, but a real (not relabelled) sample is scored by the reward
    stored when it was collected. After a resume that changes the reward (:func:`reward_kwargs`), this makes the
    restored transitions score as new ones would: ``r = compute_reward(next achieved goal, desired goal)``, the
    identity the env guarantees for every step. Returns how many stored rewards changed.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    if n == 0:
        return 0
    ag = buf.next_observations["achieved_goal"][:n]
    dg = buf.observations["desired_goal"][:n]
    new = np.asarray(
        model.get_env().env_method("compute_reward", ag, dg, None, indices=[0])[0], dtype=buf.rewards.dtype
    ).reshape(buf.rewards[:n].shape)
    changed = int(np.count_nonzero(new != buf.rewards[:n]))
    buf.rewards[:n] = new
    return changed


def restore(model: Any, venv: VecNormalize, payload: dict[str, Any]) -> dict[str, Any]:
    model.policy.load_state_dict(payload["policy"])
    if hasattr(model, "invalidate_numpy_actor"):
        model.invalidate_numpy_actor()
    for name, opt in _optimizers(model).items():
        if name in payload["optimizers"]:
            opt.load_state_dict(payload["optimizers"][name])
    for key, stats in payload["vecnorm"].items():
        rms = venv.obs_rms[key]
        rms.mean = stats["mean"].numpy().astype(np.float64)
        rms.var = stats["var"].numpy().astype(np.float64)
        rms.count = float(stats["count"])
    state = json.loads(payload["state"])
    model.num_timesteps = int(state["env_steps"])
    model._n_updates = int(state.get("gradient_steps", 0))
    return state


def policy_from_checkpoint(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """The deterministic actor stored in a training checkpoint, and the run's state at it (epoch, env steps, ...).

    The file is read weights-only and its digest checked (:func:`read_checkpoint`); the model is built with a
    small buffer and no compilation, since only its weights and normaliser are read."""
    import dataclasses

    from efold_lib.training.build import build_model, export_policy, make_vec_env

    payload = read_checkpoint(path)
    cfg = TrainConfig.from_json(json.loads(payload["config"]))
    build_cfg = dataclasses.replace(cfg, buffer_size=1000, compile=False, precision="fp32")
    venv = make_vec_env(build_cfg)
    try:
        model = build_model(build_cfg, venv)
        state = restore(model, venv, payload)
        policy = export_policy(model, venv, cfg)
    finally:
        venv.close()
    return policy, state
