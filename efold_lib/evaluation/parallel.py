"""Engines that run a protocol's trials: here, in spawned worker processes, or as Ray tasks.

:func:`run_trials` is the one entry point. Every trial is seeded by its spec, so the results do not depend
on the engine or on ``workers``. A worker's state (the policy, loaded once, and one environment per protocol)
lives in a :class:`TrialRunner` object that the worker owns: there are no module globals.

* ``engine="local"``, ``workers == 1``: the trials run in this process, one after the other.
* ``engine="local"``, ``workers > 1``: that many *spawned* processes (not forked: torch and MuJoCo state stay
  out of the children) take trials from a queue, one at a time, and send back each result as it is done. A
  trial that raises stops the run with that exception; a worker that dies stops it with ``RuntimeError``.
* ``engine="ray"``: the trials run in chunks as Ray tasks of one CPU each (a local one-node Ray, or a cluster
  at ``ray_address``; see :func:`efold_lib.engines.ray_session`).
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
import traceback
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from efold_lib.evaluation.trials import PROTOCOLS, EnvCache, PolicySpec, resolve_policy, run_trial

__all__ = ["ENGINES", "Payload", "Task", "TrialRunner", "check_positive_int", "policy_payload", "run_trials"]

ENGINES: tuple[str, ...] = ("local", "ray")
"""How trials run in parallel: ``local`` spawned processes on this machine, or ``ray`` tasks (a local one-node Ray
or a cluster)."""

Task = tuple[int, str, dict[str, Any]]
"""``(index, protocol, spec)``: one trial and its place in the results."""
Payload = tuple[str, Any]
"""How a worker gets the policy: ``("spec", name_or_path)`` (it loads it) or ``("pickle", bytes)``."""

_POLL_S = 1.0
"""How often (s) the parent checks that its workers are alive while it waits for a result."""


def check_positive_int(value: Any, name: str) -> int:
    """``value`` as an ``int`` >= 1; ``ValueError`` naming ``name`` otherwise (``2.0`` passes, ``2.5`` does not)."""
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive integer, got {value!r}") from None
    if n < 1 or n != value:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return n


def policy_payload(policy: PolicySpec) -> Payload:
    """What a worker needs to get ``policy``: its name or path, or the pickled object (``ValueError`` if it cannot
    be pickled)."""
    if isinstance(policy, (str, os.PathLike)):
        return ("spec", os.fspath(policy))
    try:
        return ("pickle", pickle.dumps(resolve_policy(policy)))
    except Exception as exc:  # noqa: BLE001 - pickling fails with TypeError, AttributeError, PicklingError, ...
        raise ValueError(
            f"the policy object cannot be sent to worker processes ({exc}); pass its name or path"
        ) from None


class TrialRunner:
    """One worker's state: the policy (loaded once) and one environment per protocol kind, reused across trials."""

    def __init__(self, policy: PolicySpec) -> None:
        self.policy = resolve_policy(policy)
        self.envs = EnvCache()

    @classmethod
    def from_payload(cls, payload: Payload) -> TrialRunner:
        """The runner of a worker process or Ray task: one torch thread, the policy from :func:`policy_payload`."""
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover
            pass
        how, value = payload
        return cls(value if how == "spec" else pickle.loads(value))

    def __call__(self, task: Task) -> tuple[int, dict[str, Any]]:
        index, kind, spec = task
        return index, run_trial(kind, self.policy, self.envs.get(kind), spec)

    def close(self) -> None:
        self.envs.close()


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Children spawned inside inherit one BLAS/OpenMP thread each (the parent's setting is restored)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update(dict.fromkeys(keys, "1"))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_trials(
    policy: PolicySpec,
    kind: str,
    specs: Sequence[dict[str, Any]],
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    desc: str | None = None,
) -> list[dict[str, Any]]:
    """Run the trials ``specs`` of protocol ``kind``; results in the order of ``specs``.

    ``workers == 1`` runs here; more spawn that many processes (each loads the policy once:
    by name/path, or by unpickling the object; an unpicklable object raises ``ValueError``).
    Results do not depend on ``workers``. ``progress`` shows a tqdm bar on stderr.
    ``engine="ray"`` runs them as Ray tasks instead (``ray_address`` joins a cluster), with the same results.

    Workers are *spawned*, so a plain script that calls this with ``workers > 1`` must do so under
    ``if __name__ == "__main__":``; the CLI and notebooks need nothing.
    """
    from tqdm.auto import tqdm

    if kind not in PROTOCOLS:
        raise ValueError(f"unknown protocol {kind!r}; expected one of {', '.join(PROTOCOLS)}")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")
    workers = min(check_positive_int(workers, "workers"), max(1, len(specs)))
    results: list[dict[str, Any] | None] = [None] * len(specs)
    bar = tqdm(total=len(specs), desc=desc or kind, unit="trial", disable=not progress, leave=False)
    try:
        if engine == "local" and workers == 1:
            runner = TrialRunner(policy)
            try:
                for i, spec in enumerate(specs):
                    results[i] = runner((i, kind, spec))[1]
                    bar.update(1)
            finally:
                runner.close()
        else:
            payload = policy_payload(policy)
            tasks = [(i, kind, spec) for i, spec in enumerate(specs)]
            done = (
                _run_pool(payload, tasks, workers)
                if engine == "local"
                else _run_ray(payload, tasks, workers, ray_address)
            )
            for i, res in done:
                results[i] = res
                bar.update(1)
    finally:
        bar.close()
    return [r for r in results if r is not None]


# --------------------------------------------------------------------------- spawned worker processes
def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (with the worker's traceback as a note), else a ``RuntimeError`` saying it."""
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    try:
        exc = pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - whatever does not survive pickling is reported as text
        exc = RuntimeError(f"a worker raised {type(exc).__name__}: {exc}")
    if hasattr(exc, "add_note"):
        exc.add_note(f"in a worker process:\n{text}")
    return exc


def _pool_worker(payload: Payload, tasks: Any, results: Any) -> None:
    """A worker process: run trials from ``tasks`` until a ``None`` arrives; each result (or error) to ``results``."""
    try:
        runner = TrialRunner.from_payload(payload)
    except BaseException as exc:  # noqa: BLE001 - sent to the parent, which raises it
        results.put(("error", _portable(exc)))
        return
    try:
        while True:
            task = tasks.get()
            if task is None:
                return
            try:
                results.put(("done", runner(task)))
            except BaseException as exc:  # noqa: BLE001 - sent to the parent, which raises it
                results.put(("error", _portable(exc)))
                return
    finally:
        runner.close()


def _run_pool(payload: Payload, tasks: Sequence[Task], processes: int) -> Iterator[tuple[int, dict[str, Any]]]:
    """Yield ``(index, result)`` of ``tasks`` as ``processes`` spawned workers finish them."""
    ctx = multiprocessing.get_context("spawn")
    task_q, result_q = ctx.Queue(), ctx.Queue()
    for t in tasks:
        task_q.put(t)
    for _ in range(processes):
        task_q.put(None)
    procs = [ctx.Process(target=_pool_worker, args=(payload, task_q, result_q), daemon=True) for _ in range(processes)]
    left = len(tasks)
    try:
        with _single_threaded_children():  # the children read the environment when they start
            for p in procs:
                p.start()
        while left:
            try:
                status, value = result_q.get(timeout=_POLL_S)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    codes = [p.exitcode for p in procs]
                    raise RuntimeError(
                        f"the worker processes ended with {left} trials left (exit codes {codes})"
                    ) from None
                continue
            if status == "error":
                raise value
            left -= 1
            yield value
    finally:
        for p in procs:
            if p.pid is None:  # never started
                continue
            if not left:  # every worker has its stop sign: let it close its environments
                p.join(timeout=10.0)
            if p.is_alive():
                p.terminate()
            p.join()
        task_q.cancel_join_thread()  # tasks nobody will read must not keep this process from exiting
        task_q.close()
        result_q.close()


# --------------------------------------------------------------------------- Ray
def _run_chunk(payload: Payload, tasks: Sequence[Task]) -> list[tuple[int, dict[str, Any]]]:
    """One Ray task: load the policy once, run a chunk of trials (the same :class:`TrialRunner` as a worker)."""
    runner = TrialRunner.from_payload(payload)
    try:
        return [runner(t) for t in tasks]
    finally:
        runner.close()


def _run_ray(
    payload: Payload, tasks: Sequence[Task], workers: int, address: str | None
) -> Iterator[tuple[int, dict[str, Any]]]:
    """Yield ``(index, result)`` of ``tasks`` run as Ray tasks of one CPU each, in chunks (4 per worker).

    ``address=None`` starts a local one-node Ray with ``workers`` CPUs (and shuts it down after);
    ``"auto"`` or ``"ray://HEAD:10001"`` joins a running cluster, whose nodes must have this package installed.
    Results are the same as with the worker processes: each trial is seeded by its spec.
    """
    from efold_lib.engines import ray_session

    with _single_threaded_children(), ray_session(workers, address) as ray:  # local workers: one BLAS thread
        n_chunks = max(1, min(len(tasks), 4 * int(workers)))
        chunks = [list(tasks[j::n_chunks]) for j in range(n_chunks)]
        remote = ray.remote(num_cpus=1)(_run_chunk)
        pending = [remote.remote(payload, c) for c in chunks if c]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(ready[0])
