"""A training run's validation, in the loop or off the critical path in a second process.

Every validated epoch gets one row of the paper's validation (:func:`efold_lib.evaluate.sequential_validation`,
success at 0.1 and 0.05 rad and drops) and upstream's standard single-goal success
(:func:`efold_lib.evaluate.standard_episodes`). :func:`validation_numbers` computes it for a policy in memory;
:class:`AsyncValidator` computes the same numbers in one worker process (the other core) from the policy files
the epoch exported, while training goes on.

The asynchronous validator keeps the rows in epoch order: :meth:`AsyncValidator.ready` hands back only the
oldest pending epochs whose validation is done. If the worker process dies (killed, out of memory), the pending
epochs are resubmitted to a fresh worker and each gets a note in the curve's ``validator_note`` column; after
``max_tries`` failures of one epoch its row is written without validation numbers, with the reason. Training
never stops for the validator.
"""

from __future__ import annotations

import os
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from efold_lib.evaluate import sequential_validation, standard_episodes

VALIDATION_KEYS: tuple[str, ...] = ("success_01", "success_005", "drops", "standard_success", "standard_drops")
"""The columns one validation adds to a row of the training curve."""


def validation_numbers(
    policy: Any, val_trials: int, val_standard_episodes: int, val_seed: int, val_env: Any = None, std_env: Any = None
) -> dict[str, Any]:
    """The validation columns (:data:`VALIDATION_KEYS`) of ``policy``: the paper's sequential validation of
    ``val_trials`` trials and ``val_standard_episodes`` standard episodes, both from seed ``val_seed``."""
    val = sequential_validation(policy, n_trials=val_trials, seed=val_seed, env=val_env)
    std = standard_episodes(policy, n_episodes=val_standard_episodes, seed=val_seed, env=std_env)
    return {
        "success_01": val.success_01,
        "success_005": val.success_005,
        "drops": val.drops,
        "standard_success": std.success,
        "standard_drops": std.drops,
    }


_ENVS: dict[str, Any] = {}  # the worker process's own validation environments, made once per process


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def validate_policy_dir(
    policy_dir: str, val_trials: int, val_standard_episodes: int, val_seed: int, reward: str
) -> dict[str, Any]:
    """:func:`validation_numbers` of the policy files in ``policy_dir`` (runs in the worker process)."""
    from efold_lib.env import make_env
    from efold_lib.policies import load_policy_dir

    if "val" not in _ENVS:
        _ENVS["val"] = make_env(reward=reward, max_steps=300, goal_rate=True)
        _ENVS["std"] = make_env(reward="sparse", max_steps=100, goal_rate=True)
    policy = load_policy_dir(policy_dir, backend="numpy")
    return validation_numbers(policy, val_trials, val_standard_episodes, val_seed, _ENVS["val"], _ENVS["std"])


@dataclass
class _Job:
    epoch: int
    policy_dir: str
    row: dict[str, Any]
    payload: Any = None
    tries: int = 0
    notes: list[str] = field(default_factory=list)
    future: Future | None = None
    result: dict[str, Any] | None = None


class AsyncValidator:
    """Validation of exported policies in one worker process; see the module docstring.

    ``reward``, ``val_trials``, ``val_standard_episodes`` and ``val_seed`` are the run's validation settings.
    """

    def __init__(
        self, reward: str, val_trials: int, val_standard_episodes: int, val_seed: int, max_tries: int = 3
    ) -> None:
        self.args = (int(val_trials), int(val_standard_episodes), int(val_seed), str(reward))
        self.max_tries = int(max_tries)
        self._pool: ProcessPoolExecutor | None = None
        self._jobs: list[_Job] = []
        self.restarts = 0

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"), initializer=_worker_init)
        return self._pool

    def worker_pid(self) -> int | None:
        """The worker process's PID (``None`` before the first job); the tests kill it."""
        procs = getattr(self._pool, "_processes", None) or {}
        return next(iter(procs), None)

    def submit(self, epoch: int, policy_dir: str | os.PathLike[str], row: dict[str, Any], payload: Any = None) -> None:
        """Validate the policy in ``policy_dir`` for ``epoch``; ``row`` holds the epoch's other columns and
        ``payload`` anything the caller wants back with it (the policy object)."""
        job = _Job(int(epoch), str(Path(policy_dir)), dict(row), payload)
        self._jobs.append(job)
        self._start(job)

    def _start(self, job: _Job) -> None:
        job.tries += 1
        try:
            job.future = self._executor().submit(validate_policy_dir, job.policy_dir, *self.args)
        except BrokenProcessPool:  # the worker died before this job: not its try; a fresh worker takes every job
            job.tries -= 1
            job.future = None
            self._restart("BrokenProcessPool")

    def _restart(self, reason: str) -> None:
        """The worker died: a fresh one, and every unfinished job resubmitted (or given up after max_tries)."""
        self.restarts += 1
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None
        for job in self._jobs:
            if job.result is not None:
                continue
            if job.future is None:  # never reached the dead worker
                self._start(job)
                continue
            if job.future is not None and job.future.done() and job.future.exception() is None:
                job.result = job.future.result()
                continue
            job.notes.append(f"validator crashed ({reason}) at try {job.tries}")
            if job.tries >= self.max_tries:
                job.result = {}
                job.notes.append(f"no validation after {job.tries} tries")
            else:
                self._start(job)

    def _collect(self, wait: bool) -> None:
        for job in self._jobs:
            if job.result is not None or job.future is None:
                continue
            if not wait and not job.future.done():
                break
            try:
                job.result = job.future.result()
            except BrokenProcessPool as exc:
                self._restart(type(exc).__name__)
                return self._collect(wait)
            except Exception as exc:  # noqa: BLE001 - the validation itself raised: record it, do not retry the same error
                job.result = {}
                job.notes.append(f"validation raised {type(exc).__name__}: {str(exc)[:120]}")

    def ready(self, wait: bool = False) -> list[tuple[dict[str, Any], Any]]:
        """The rows of the oldest epochs whose validation has finished, in epoch order, each with its payload;
        ``wait=True`` waits for every pending epoch."""
        self._collect(wait)
        out = []
        while self._jobs and self._jobs[0].result is not None:
            job = self._jobs.pop(0)
            row = {**job.row, **job.result}
            if job.notes:
                row["validator_note"] = "; ".join(job.notes)
            out.append((row, job.payload))
        return out

    @property
    def pending(self) -> int:
        return len(self._jobs)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
