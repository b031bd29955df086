"""``python -m efold_lib soak``: a long real-time teleoperation session that samples memory and loop timing."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from efold_lib.bench import _pct, rss_mb
from efold_lib.common import DT


def soak(
    seconds: float = 1800.0,
    source: str = "camera",
    policy: Any = "efold-authors",
    realtime: bool = True,
    sample_s: float = 5.0,
    seed: int = 0,
    max_records: int | None = 15_000,
    reset_on_drop: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """A long headless teleoperation run with the stand-in operator: memory and loop timing over time.

    Every ``sample_s`` of control time it records the resident memory (MB) and the compute p50/p99 of the
    steps since the last sample. A soak tests the loop, not the policy: with ``reset_on_drop`` (default) a
    dropped block is counted in ``drops`` and the hand is reset (as the app's Reset button does), and the run
    goes on; otherwise the run ends there.

    Returns ``steps``, ``seconds``, ``loop_ms_p50``/``p99``/``max`` and ``overruns`` (compute over the 40 ms
    budget) over the whole run, ``late_steps``, ``drops``, ``samples``, and ``rss_mb_start`` (after the first
    sample), ``rss_mb_end``, ``rss_mb_max``, ``rss_growth_mb``, ``rss_growth_after_window_mb`` (growth after the
    loop's record window is full: a leak shows here), ``p50_first``/``p50_last`` (median of the first and last
    tenth of the samples) and ``p50_drift`` (their ratio).

    ``max_records``: the loop keeps the newest 15,000 step records (10 minutes) by default, so a long session's
    memory is bounded."""
    from array import array

    from efold_lib.env import make_env
    from efold_lib.policies import load_policy
    from efold_lib.teleop import StandInOperator, TeleopLoop, make_source

    env = make_env(reward="dense", max_steps=None)
    src = make_source(source, StandInOperator(seed=seed), seed=seed)
    pol = load_policy(policy) if isinstance(policy, str) else policy
    policy = policy if isinstance(policy, str) else type(policy).__name__
    loop = TeleopLoop(pol, src, env=env, seed=seed, max_records=max_records)
    per = max(1, int(round(sample_s / DT)))
    n_samples = max(1, int(round(seconds / (per * DT))))
    samples: list[dict[str, float]] = []
    compute = array("d")
    drops = late = done = 0
    t_start = time.perf_counter()
    for i in range(n_samples):
        k0 = loop.k
        loop.run(per * DT, realtime=realtime)
        n = loop.k - k0
        c = np.array([r.compute_ms for r in loop.records[len(loop.records) - n :]]) if n else np.zeros(0)
        compute.extend(c)
        done += n
        samples.append(
            {
                "t": done * DT,
                "wall_s": time.perf_counter() - t_start,
                "rss_mb": rss_mb(),
                "p50": _pct(c, 50),
                "p99": _pct(c, 99),
                "overruns": int(np.count_nonzero(c > 40.0)),
            }
        )
        if not loop.running and loop.stopped_reason:
            if not (reset_on_drop and "drop" in loop.stopped_reason):
                break
            drops += 1
            late += loop.late_steps
            loop.reset(seed=seed + drops)
        if progress is not None and (i + 1) % max(1, n_samples // 20) == 0:
            s = samples[-1]
            progress(
                f"t {s['t']:.0f} s: rss {s['rss_mb']:.1f} MB, p50 {s['p50']:.2f} ms, p99 {s['p99']:.2f} ms, "
                f"drops {drops}"
            )
    late += loop.late_steps
    m = loop.metrics()
    loop.close()
    env.close()
    allc = np.frombuffer(compute, dtype=np.float64)
    rss = np.array([s["rss_mb"] for s in samples])
    p50 = np.array([s["p50"] for s in samples])
    tenth = max(1, len(samples) // 10)
    full = next((j for j, s in enumerate(samples) if max_records and s["t"] / DT >= max_records + 500), None)
    out = {
        "source": source,
        "policy": policy,
        "realtime": bool(realtime),
        "seconds_requested": float(seconds),
        "steps": int(done),
        "seconds": done * DT,
        "loop_ms_p50": _pct(allc, 50),
        "loop_ms_p99": _pct(allc, 99),
        "loop_ms_max": float(allc.max()) if allc.size else math.nan,
        "overruns": int(np.count_nonzero(allc > 40.0)),
        "late_steps": int(late),
        "drops": int(drops),
        "dropped": bool(drops or m.get("dropped")),
        "stopped_reason": m.get("stopped_reason"),
        "hold_events": m.get("hold_events"),
        "mse_last_window": m.get("mse"),
        "samples": samples,
        "sample_s": per * DT,
        "max_records": max_records,
        "rss_mb_start": float(rss[0]),
        "rss_mb_end": float(rss[-1]),
        "rss_mb_max": float(rss.max()),
        "rss_growth_mb": float(rss[-1] - rss[0]),
        "rss_growth_after_window_mb": float(rss[-1] - rss[full]) if full is not None else None,
        "p50_first": float(np.median(p50[:tenth])),
        "p50_last": float(np.median(p50[-tenth:])),
        "p50_drift": float(np.median(p50[-tenth:]) / np.median(p50[:tenth])),
        "wall_s": time.perf_counter() - t_start,
    }
    try:
        out["loadavg_end"] = os.getloadavg()
    except OSError:  # pragma: no cover
        pass
    return out
