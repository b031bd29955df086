"""Several runs side by side (a local process pool or Ray), and shipping a run's policy and curve to ``data/``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from efold_lib.common import replace_dir
from efold_lib.paths import POLICIES_DIR, TRAINING_DIR
from efold_lib.training.config import PROGRESS, TrainConfig
from efold_lib.training.loop import train
from efold_lib.training.names import curve_file_name


def _sweep_job(cfg_json: dict[str, Any], out: str, max_minutes: float | None) -> dict[str, Any]:
    """One job of a sweep (runs in a worker process or a Ray task): train, return the summary."""
    cfg = TrainConfig.from_json(cfg_json)
    run_dir = Path(out) / f"{cfg.algo}-{cfg.reward}-seed{cfg.seed}"
    r = train(cfg, run_dir, progress=False, max_minutes=max_minutes)
    return {
        "reward": cfg.reward,
        "algo": cfg.algo,
        "seed": cfg.seed,
        "run_dir": str(run_dir),
        "epochs": r.epochs,
        "env_steps": r.env_steps,
        "wall_clock_s": r.wall_clock_s,
        "last": r.last,
        "best": r.best,
    }


def sweep(
    configs: list[TrainConfig],
    out: str | Path,
    workers: int = 1,
    engine: str = "local",
    max_minutes: float | None = None,
    ray_address: str | None = None,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Train several runs (seeds x rewards x recipes) side by side; each resumes from its own checkpoint.

    ``engine="local"``: a process pool of ``workers`` fresh (``spawn``) processes on this machine.
    ``engine="ray"``: one Ray task per run (``pip install ray``); ``ray_address=None`` starts a local one-node Ray
    with ``workers`` CPUs, ``"auto"`` or ``"ray://head:10001"`` joins a cluster, where each task asks for
    ``1 + n_envs - 1`` CPUs. Runs on a cluster write to ``out`` on the node that runs them: point ``out`` at a
    shared file system. Returns one summary per run, in the order of ``configs``.
    """
    for c in configs:
        c.validate()
    jobs = [(c.to_json(), str(out), max_minutes) for c in configs]
    if engine == "local":
        if workers <= 1 or len(jobs) == 1:
            results = []
            for j in jobs:
                results.append(_sweep_job(*j))
                if progress:
                    progress(results[-1])
            return results
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(max_workers=int(workers), mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(_sweep_job, *j) for j in jobs]
            results = []
            for f in futures:
                results.append(f.result())
                if progress:
                    progress(results[-1])
            return results
    if engine == "ray":
        from efold_lib.engines import ray_session

        with ray_session(workers, ray_address) as ray:
            remote = ray.remote(_sweep_job)
            refs = [remote.options(num_cpus=TrainConfig.from_json(j[0]).n_envs).remote(*j) for j in jobs]
            results = []
            for ref in refs:
                results.append(ray.get(ref))
                if progress:
                    progress(results[-1])
            return results
    raise ValueError(f"unknown engine {engine!r}; use 'local' or 'ray'")


def ship(run_dir: str | Path, name: str, which: str = "best") -> Path:
    """Copy a run's exported policy (``best`` or ``policy`` = latest) to ``data/policies/<name>/``
    and its curve to ``data/training/``."""
    run_dir = Path(run_dir)
    src = run_dir / which
    if not (src / "policy.json").exists():
        raise FileNotFoundError(f"{src} has no exported policy")
    dest = replace_dir(POLICIES_DIR / name, lambda tmp: shutil.copytree(src, tmp))
    ship_curve(run_dir)
    return dest


def ship_curve(run_dir: str | Path) -> Path:
    """Copy only a run's training curve to ``data/training/`` (a run whose policy is not shipped)."""
    run_dir = Path(run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    TRAINING_DIR.mkdir(parents=True, exist_ok=True)
    dest = TRAINING_DIR / f"{curve_file_name(cfg)}.csv"
    shutil.copy(run_dir / PROGRESS, dest)
    return dest
