"""Where sweeps run: a Ray session shared by training sweeps (:func:`efold_lib.train.sweep`) and evaluation
trials (:func:`efold_lib.evaluation.parallel.run_trials`) when they are given ``engine="ray"``."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["ray_session"]


@contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator[Any]:
    """The ``ray`` module, initialised: joins ``address`` (``"auto"``, ``"ray://HEAD:10001"``) or, without one,
    starts a local one-node Ray with ``workers`` CPUs. A Ray this call started is shut down on exit; one that was
    already running is left as it was. Raises ``RuntimeError`` when Ray is not installed (``pip install ray``)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("engine 'ray' needs Ray: pip install 'ray>=2.9'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=int(workers), include_dashboard=False, log_to_driver=False)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
