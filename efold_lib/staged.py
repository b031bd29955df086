"""A recipe's run from start to end, stage by stage, across sittings.

:func:`train_recipe` trains ``runs/<name>`` (:func:`efold_lib.train.run_name`) through the recipe's stages
(:mod:`efold_lib.recipes`): each stage is one :func:`efold_lib.train.train` call with that stage's settings, which
resumes from the previous stage's checkpoint and replay buffer (re-scored when the reward changed). A run folder
that has no checkpoint yet starts from the committed one in ``data/checkpoints/<name>/`` when there is one, so a run
resumes from the repository alone (without its replay buffer, which is never committed: that stage collects
``learning_starts`` fresh steps before it updates again, and the sidecar counts the lost buffer).

:func:`snapshot_run` copies a run's checkpoint, curve and kept top epochs into ``data/`` for a commit, while the run
goes on (every file it copies is written atomically by the run).

:func:`run_statuses` says where every run stands across sittings (``python -m efold_lib runs``): the epochs
committed and on this machine, whether a resume here keeps the replay buffer, the live trainer (its lock,
:mod:`efold_lib.training.runlock`), and the next command.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from efold_lib.common import replace_dir
from efold_lib.paths import DATA_DIR, REPO_DIR, TRAINING_DIR
from efold_lib.recipes import Recipe, config, load_recipe
from efold_lib.training.config import CHECKPOINT, PROGRESS, STOP
from efold_lib.training.runlock import lock_holder, run_lock

RUNS_DIR: Path = REPO_DIR / "runs"
"""Where runs train (ignored by git: replay buffers and run folders never enter the repository)."""
CHECKPOINTS_DIR: Path = DATA_DIR / "checkpoints"
"""Committed checkpoints of the runs that still matter, one folder per run name."""
_CARRIED = ("checkpoint.pt", "progress.csv", "config.json")


def _state_of(run_dir: Path) -> dict[str, Any] | None:
    """The training state (epoch, env steps, ...) of a run folder's newest loadable checkpoint, or ``None``."""
    from efold_lib.train import load_checkpoint

    payload = load_checkpoint(run_dir)
    return None if payload is None else json.loads(payload["state"])


def _epoch_of(run_dir: Path) -> int:
    state = _state_of(run_dir)
    return 0 if state is None else int(state["epoch"])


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
    with run_lock(run_dir):  # one trainer per run, across all its stages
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


@dataclass(frozen=True)
class RunStatus:
    """Where one run stands across sittings: what the repository holds, what this machine holds, what to do next."""

    name: str
    recipe: str | None
    seed: int | None
    target_epochs: int | None
    """The epoch the run trains to (its recipe's end, or its ``epochs`` override); ``None`` if unknown."""
    committed_epoch: int
    """The epoch of ``data/checkpoints/<name>/checkpoint.pt`` (0: none committed)."""
    local_epoch: int
    """The epoch of ``runs/<name>/checkpoint.pt`` on this machine (0: none)."""
    buffer_transitions: int | None
    """Transitions in ``runs/<name>/replay_buffer.npz`` when the file matches the local checkpoint (``None``: no
    file, or one from another step that a resume would not use)."""
    stale_buffer_step: int | None
    """The env step a replay buffer file that does not match the local checkpoint was written at (a live trainer
    holds its buffer in memory and writes it when it stops)."""
    trainer: dict[str, Any] | None
    """The live process training the run (:func:`efold_lib.training.runlock.lock_holder`), if any."""
    stop_pending: bool
    """A ``STOP`` file waits for the trainer's next finished epoch."""
    minutes_since_write: float | None
    """Minutes since the local curve (``runs/<name>/progress.csv``) was last written."""
    command: str
    """The command that trains (resumes) the run."""

    @property
    def epoch(self) -> int:
        return max(self.committed_epoch, self.local_epoch)

    @property
    def finished(self) -> bool:
        return self.target_epochs is not None and self.epoch >= self.target_epochs

    @property
    def state(self) -> str:
        """One phrase: finished, training, or how it would resume."""
        if self.trainer is not None:
            return f"training (process {self.trainer.get('pid')})" + (", STOP pending" if self.stop_pending else "")
        if self.finished:
            return "finished"
        if self.local_epoch >= self.committed_epoch and self.local_epoch > 0:
            return "resumes here " + ("with its replay buffer" if self.buffer_transitions else "with an empty buffer")
        if self.local_epoch > 0:  # train_recipe resumes a local checkpoint; the repository's newer one is not used
            return f"behind the repository here (epoch {self.local_epoch}): move runs/{self.name} aside to resume"
        return "resumes from the repository with an empty buffer"

    @property
    def next_step(self) -> str:
        """What to run next: snapshot uncommitted epochs, resume, or nothing."""
        snap = (
            f"{self.command} --snapshot"
            if self.recipe
            else f'python -c "from efold_lib.staged import snapshot_run; snapshot_run({self.name!r})"'
        )
        if self.local_epoch > self.committed_epoch:
            return f"commit epochs {self.committed_epoch + 1}-{self.local_epoch}: {snap}"
        if self.trainer is not None or self.finished:
            return "-"
        if 0 < self.local_epoch < self.committed_epoch:
            return f"mv runs/{self.name} runs/{self.name}.old && {self.command}"
        return self.command

    def to_json(self) -> dict[str, Any]:
        return {
            **dataclasses.asdict(self),
            "epoch": self.epoch,
            "finished": self.finished,
            "state": self.state,
            "next": self.next_step,
        }


def _status_of(name: str, runs_root: Path, checkpoints: Path) -> RunStatus:
    from efold_lib.train import TrainConfig
    from efold_lib.training.checkpoints import replay_buffer_header
    from efold_lib.training.loop import regenerate_command

    local, committed = runs_root / name, checkpoints / name
    cfg_json: dict[str, Any] = {}
    for d in (local, committed):
        try:
            cfg_json = json.loads((d / "config.json").read_text(encoding="utf-8"))
            break
        except (OSError, ValueError):
            continue
    cfg = TrainConfig.from_json(cfg_json) if cfg_json else None
    target = None if cfg is None else int(cfg.epochs)
    if cfg is not None and cfg.recipe:
        try:
            target = int(cfg.overrides.get("epochs", load_recipe(cfg.recipe).settings["epochs"]))
        except ValueError:
            pass
    state = _state_of(local)
    local_epoch = 0 if state is None else int(state["epoch"])
    steps = None if state is None else int(state["env_steps"])
    buf = replay_buffer_header(local)
    curve = local / PROGRESS
    return RunStatus(
        name=name,
        recipe=None if cfg is None else cfg.recipe or None,
        seed=None if cfg is None else int(cfg.seed),
        target_epochs=target,
        committed_epoch=_epoch_of(committed),
        local_epoch=local_epoch,
        buffer_transitions=buf[1] if buf is not None and buf[0] == steps else None,
        stale_buffer_step=buf[0] if buf is not None and buf[0] != steps else None,
        trainer=lock_holder(local) if local.is_dir() else None,
        stop_pending=(local / STOP).exists(),
        minutes_since_write=round((time.time() - curve.stat().st_mtime) / 60.0, 1) if curve.exists() else None,
        command="-" if cfg is None else regenerate_command(cfg),
    )


def run_statuses(
    names: list[str] | None = None, runs_root: str | Path = RUNS_DIR, checkpoints: Path = CHECKPOINTS_DIR
) -> list[RunStatus]:
    """:class:`RunStatus` of every run with a checkpoint in ``data/checkpoints/`` or ``runs/`` (or of ``names``),
    sorted by name."""
    runs_root, checkpoints = Path(runs_root), Path(checkpoints)
    if names is None:
        found = {p.parent.name for root in (runs_root, checkpoints) for p in root.glob(f"*/{CHECKPOINT}")}
        names = sorted(found)
    return [_status_of(n, runs_root, checkpoints) for n in names]


def status_markdown(statuses: list[RunStatus]) -> str:
    """The statuses as a Markdown table (one row per run)."""
    lines = [
        "| run | epoch / target | committed | on this machine | replay buffer | last write (min ago) | state | next |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for s in statuses:
        buf = "-" if s.buffer_transitions is None else f"{s.buffer_transitions:,}"
        if s.stale_buffer_step is not None:
            buf = f"file from step {s.stale_buffer_step:,}"
        ago = "-" if s.minutes_since_write is None else f"{s.minutes_since_write:g}"
        target = "?" if s.target_epochs is None else str(s.target_epochs)
        lines.append(
            f"| {s.name} | {s.epoch} / {target} | {s.committed_epoch} | {s.local_epoch} | {buf} | {ago} | "
            f"{s.state} | `{s.next_step}` |"
        )
    return "\n".join(lines)
