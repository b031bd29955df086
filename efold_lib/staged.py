"""A recipe's run from start to end, stage by stage, across sittings.

:func:`train_recipe` trains ``runs/<name>`` (:func:`efold_lib.train.run_name`) through the recipe's stages
(:mod:`efold_lib.recipes`): each stage is one :func:`efold_lib.train.train` call with that stage's settings, which
resumes from the previous stage's checkpoint and replay buffer (re-scored when the reward changed). A run folder
that has no checkpoint yet starts from the committed one in ``data/checkpoints/<name>/`` when there is one, so a run
resumes from the repository alone (without its replay buffer, which is never committed: that stage collects
``learning_starts`` fresh steps before it updates again, and the sidecar counts the lost buffer).

:func:`snapshot_run` copies a run's checkpoint, curve and kept top epochs into ``data/`` for a commit, while the run
goes on (every file it copies is written atomically by the run).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

from efold_lib.common import replace_dir
from efold_lib.paths import DATA_DIR, REPO_DIR, TRAINING_DIR
from efold_lib.recipes import Recipe, config, load_recipe

RUNS_DIR: Path = REPO_DIR / "runs"
"""Where runs train (ignored by git: replay buffers and run folders never enter the repository)."""
CHECKPOINTS_DIR: Path = DATA_DIR / "checkpoints"
"""Committed checkpoints of the runs that still matter, one folder per run name."""
_CARRIED = ("checkpoint.pt", "progress.csv", "config.json")


def _epoch_of(run_dir: Path) -> int:
    from efold_lib.train import load_checkpoint

    payload = load_checkpoint(run_dir)
    if payload is None:
        return 0
    import json

    return int(json.loads(payload["state"])["epoch"])


def seed_from_data(run_dir: Path, name: str, checkpoints: Path = CHECKPOINTS_DIR) -> bool:
    """Give an empty ``run_dir`` the committed checkpoint of run ``name`` (and its curve and top epochs); returns
    whether it did."""
    src = Path(checkpoints) / name
    if (run_dir / "checkpoint.pt").exists() or not (src / "checkpoint.pt").exists():
        return False
    run_dir.mkdir(parents=True, exist_ok=True)
    for f in _CARRIED:
        if (src / f).exists():
            shutil.copy2(src / f, run_dir / f)
    if (src / "top").is_dir():
        shutil.copytree(src / "top", run_dir / "top", dirs_exist_ok=True)
    print(f"note: {run_dir} starts from the committed checkpoint {src} (its replay buffer is not in the repository)")
    return True


def _note_new_name(run_dir: Path, base: str, overrides: dict[str, Any], checkpoints: Path) -> None:
    """One line when a run with learning-changing overrides starts from epoch 1 while the recipe's own run ``base``
    of the seed exists: such overrides name a new run (:func:`efold_lib.training.names.run_name`), which does not go
    on with the existing one. A deliberate A/B from scratch reads the same line and goes on."""
    from efold_lib.training.names import renaming_overrides

    name = run_dir.name
    if name == base or (run_dir / "checkpoint.pt").exists():
        return
    found = [d for d in (run_dir.parent / base, checkpoints / base) if (d / "checkpoint.pt").exists()]
    if not found:
        return
    changed = ", ".join(renaming_overrides(overrides))
    print(
        f"note: {name} starts at epoch 1: {changed} change what a run learns, so it is a new run and does not go "
        f"on with {base} (epoch {_epoch_of(found[0])} in {found[0]})"
    )


def train_recipe(
    recipe: str | Recipe,
    seed: int,
    overrides: dict[str, Any] | None = None,
    runs_root: str | Path = RUNS_DIR,
    progress: bool = True,
    max_minutes: float | None = None,
    checkpoints: Path = CHECKPOINTS_DIR,
) -> Any:
    """Train (or go on with) one seed of a recipe through all its stages; returns the last stage's
    :class:`efold_lib.train.RunResult` (``None`` if the run had already finished).

    ``overrides`` replace recipe settings in every stage (``epochs`` shortens the run and drops the stages after it).
    ``max_minutes`` is a budget for the whole call: the stage running when it is spent stops after its epoch."""
    from efold_lib.train import run_name, train

    rec = load_recipe(recipe) if isinstance(recipe, str) else recipe
    first = config(rec, seed, 1, overrides)
    first.validate()
    name = run_name(first)
    run_dir = Path(runs_root) / name
    seed_from_data(run_dir, name, checkpoints)
    _note_new_name(run_dir, run_name(config(rec, seed, 1, None)), overrides or {}, Path(checkpoints))
    last_epoch = int(first.epochs)
    ends = sorted({min(e, last_epoch) for e in rec.boundaries()})
    start, result = time.time(), None
    for end in ends:
        done = _epoch_of(run_dir)
        if done >= end:
            continue
        cfg = config(rec, seed, done + 1, overrides)
        cfg.epochs = end
        left = None if max_minutes is None else max_minutes - (time.time() - start) / 60.0
        if left is not None and left <= 0:
            break
        result = train(cfg, run_dir, progress=progress, max_minutes=left, keep_buffer_at_end=end < last_epoch)
        if result.epochs < end:  # stopped early (budget or STOP file): the next call goes on from here
            break
    return result


def snapshot_run(
    name: str, runs_root: str | Path = RUNS_DIR, checkpoints: Path = CHECKPOINTS_DIR, training: Path = TRAINING_DIR
) -> Path:
    """Copy run ``name``'s checkpoint, config, curve and top epochs to ``data/checkpoints/<name>/`` and its curve to
    ``data/training/<name>.csv``, ready to commit. Raises ``FileNotFoundError`` if the run has no checkpoint."""
    run_dir = Path(runs_root) / name
    if not (run_dir / "checkpoint.pt").exists():
        raise FileNotFoundError(f"{run_dir} has no checkpoint")

    def fill(tmp: Path) -> None:
        tmp.mkdir(parents=True)
        for f in _CARRIED:
            if (run_dir / f).exists():
                shutil.copy2(run_dir / f, tmp / f)
        if (run_dir / "top").is_dir():
            shutil.copytree(run_dir / "top", tmp / "top")

    dest = replace_dir(Path(checkpoints) / name, fill)
    Path(training).mkdir(parents=True, exist_ok=True)
    if (dest / "progress.csv").exists():
        shutil.copy2(dest / "progress.csv", Path(training) / f"{name}.csv")
    return dest
