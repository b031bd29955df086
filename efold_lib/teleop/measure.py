"""Headless teleoperation sessions and the paper's Table IV (telemanipulation part).

* :func:`run_session` -- one session: a source (by name), a policy (by name), ``seconds`` of
  control, real time or as fast as possible; returns the loop's metrics.
* :func:`table_iv` -- ``tests`` sessions of the stand-in operator for every
  {sensor} x {policy}: MSE, saturation, drop rate, latency and loop timing, mean and standard
  deviation over the tests, written as JSON (default ``data/results/table4_telemanipulation.json``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import atomic_write, machine_info, machine_label, write_json
from efold_lib.metrics import bootstrap_mean_ci
from efold_lib.paper import load_paper_tables
from efold_lib.paths import RESULTS_DIR
from efold_lib.teleop.loop import MonotonicClock, TeleopLoop
from efold_lib.teleop.operator import StandInOperator
from efold_lib.teleop.runlog import RunLog
from efold_lib.teleop.safety import SafetyConfig, SafetyLayer
from efold_lib.teleop.sources import make_source

__all__ = [
    "TABLE_IV_DEFAULT",
    "TABLE_IV_MD",
    "paired_change",
    "run_session",
    "safety_settings",
    "seed_pairs",
    "table_iv",
    "table_iv_markdown",
    "table_iv_path",
    "write_json",
    "write_table_iv_markdown",
]

TABLE_IV_DEFAULT = RESULTS_DIR / "table4_telemanipulation.json"


TABLE_IV_MD = RESULTS_DIR / "table4_telemanipulation.md"
_PAPER = load_paper_tables()
PAPER_BEST_HUMAN_ONLINE_MSE: float | None = _PAPER.table4.get("dense+camera", {}).get("mse")
"""The paper's best human-online tracking MSE (dense policy + camera) in its Table IV, from
``../shared/paper/efold-tables.json`` (``None`` when that file is absent)."""


def table_iv_path(lead_s: float = 0.0, leash: float = 0.0, auto_lead: bool = False, stall_release: float = 0.0) -> Path:
    """Where :func:`table_iv` writes by default: ``table4_telemanipulation.json``, or with a command prediction,
    a goal leash and/or a stall release ``table4_telemanipulation_lead<S>[_leash<R>][_release<R>].json``
    (``_lead0.16``, ``_lead0.16_leash1.5``; the self-tuning lead: ``_leadauto``)."""
    if not lead_s and not leash and not auto_lead and not stall_release:
        return TABLE_IV_DEFAULT
    lead = "_leadauto" if auto_lead else (f"_lead{float(lead_s):g}" if lead_s else "")
    tail = lead + (f"_leash{float(leash):g}" if leash else "")
    tail += f"_release{float(stall_release):g}" if stall_release else ""
    return RESULTS_DIR / f"table4_telemanipulation{tail}.json"


TABLE_METRICS = (
    "mse",
    "mse_operator",
    "saturation_pct",
    "latency_steps",
    "latency_s",
    "loop_ms_p50",
    "loop_ms_p99",
    "overruns",
    "hold_events",
)


def _load_policy(policy: Any) -> tuple[Any, str]:
    if isinstance(policy, str):
        from efold_lib.policies import load_policy

        return load_policy(policy), policy
    return policy, str(getattr(policy, "name", None) or type(policy).__name__)


def run_session(
    source: str | Any = "script",
    policy: str | Any = "efold-authors",
    seconds: float = 20.0,
    seed: int = 0,
    realtime: bool = False,
    csv: str | os.PathLike[str] | None = None,
    log: str | os.PathLike[str] | None = None,
    env: Any = None,
    safety: SafetyLayer | None = None,
    operator: Any = None,
    device: Any = None,
    clock: Any = None,
    max_records: int | None = None,
    **source_kw: Any,
) -> dict[str, Any]:
    """One headless session; returns the metrics dict of :meth:`TeleopLoop.metrics` plus ``policy`` and ``seed``.

    ``source``: a source kind (``script``, ``imu``, ``camera``, ``csv``, ``webcam``, ``imu-stream``) or a source
    object. ``operator``: default a :class:`StandInOperator` seeded ``seed``. ``log``: append the run to this file.
    """
    pol, pol_name = _load_policy(policy)
    if isinstance(source, str):
        if operator is None and source in ("script", "imu", "camera"):
            operator = StandInOperator(seed=seed)
        src = make_source(source, operator, seed=seed, csv=csv, device=device, **source_kw)
    else:
        src = source
    run_log = None
    if log is not None:
        run_log = RunLog(
            log, meta={"source": src.name, "policy": pol_name, "seed": seed, "seconds": seconds, "realtime": realtime}
        )
    loop = TeleopLoop(
        pol,
        src,
        env=env,
        safety=safety,
        clock=clock or MonotonicClock(),
        log=run_log,
        seed=seed,
        max_records=max_records,
    )
    try:
        m = loop.run(seconds, realtime=realtime)
    finally:
        loop.close()
        if hasattr(src, "close"):
            src.close()
    m.update({"policy": pol_name, "seed": int(seed), "realtime": bool(realtime)})
    if run_log is not None:
        m["log"] = str(run_log.path)
        m["log_run"] = run_log.run_id
    return m


def _mean_std(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0, "n": int(a.size)}


def table_iv(
    tests: int = 5,
    seconds: float = 30.0,
    sensors: Sequence[str] = ("imu", "camera"),
    policies: Sequence[str] = ("dense", "sparse", "efold-authors"),
    seed: int = 0,
    out: str | os.PathLike[str] | None = TABLE_IV_DEFAULT,
    progress: Callable[[str], None] | None = None,
    keep_traces: bool = False,
    skip_missing: bool = True,
    lead_s: float = 0.0,
    leash: float = 0.0,
    merge: bool = False,
    auto_lead: bool = False,
    stall_release: float = 0.0,
) -> dict[str, Any]:
    """The paper's Table IV (telemanipulation part) measured with the stand-in operator.

    For every sensor and policy, ``tests`` sessions of ``seconds`` s (fast mode); test ``i`` uses operator and
    sensor seed ``seed + i`` (so every cell sees the same operators). Returns (and writes to ``out`` unless
    ``None``) ``{"cells": {"<sensor>/<policy>": {"mse": {mean, std, n}, ..., "drop_rate", "drops", "tests": [...]}},
    "config": ..., "machine": ...}``. ``keep_traces`` adds each test's goal/angle/true-angle/tilt arrays (for plots).
    ``skip_missing``: a policy that does not load (``dense``/``sparse`` before they are trained) is listed under
    ``"missing_policies"`` with the reason instead of failing the table. ``lead_s``: the safety layer's command
    prediction (:attr:`SafetyConfig.lead_s`; 0, the default, is off); with a lead the goal sent runs ahead of the
    operator, so ``mse_operator`` (block vs the operator's true angle) is the number to compare. ``leash``: the
    goal leash (:attr:`SafetyConfig.leash`, rad; 0 is off). ``auto_lead``: the self-tuning lead
    (:attr:`SafetyConfig.auto_lead`; each test records its final estimate as ``auto_lead_s``). ``stall_release``:
    the goal held near the block after a stall (:attr:`SafetyConfig.stall_release`, rad; 0 is off). ``merge``:
    re-measure only ``policies`` in an existing
    ``out`` made with the same tests, seconds, seed, sensors, lead, leash and release; its other cells are kept, and
    ``"remeasured"`` records when each re-run policy was measured (a mismatched file is an error, never mixed in).
    """
    settings = {"lead_s": lead_s, "leash": leash, "auto_lead": auto_lead, "stall_release": stall_release}
    SafetyConfig(**settings)  # a bad setting fails here, before any policy loads
    previous = _mergeable(out, tests, seconds, seed, sensors, **settings) if merge else None
    from efold_lib.env import make_env
    from efold_lib.policies import PolicyLoadError

    loaded: dict[str, Any] = {}
    missing: dict[str, str] = {}
    for name in policies:
        try:
            loaded[name] = _load_policy(name)[0]
        except PolicyLoadError as exc:
            if not skip_missing:
                raise
            missing[name] = str(exc).splitlines()[0]

    env = make_env(reward="dense", max_steps=None, goal_rate=True)
    cells: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    t_start = time.perf_counter()
    try:
        for pol_name, pol in loaded.items():
            for sensor in sensors:
                key = f"{sensor}/{pol_name}"
                runs = []
                for i in range(int(tests)):
                    op = StandInOperator(seed=seed + i)
                    src = make_source(sensor, op, seed=seed + i)
                    safety = SafetyLayer(**settings)
                    loop = TeleopLoop(pol, src, env=env, seed=seed + i, safety=safety)
                    m = loop.run(seconds, realtime=False)
                    m.update({"policy": pol_name, "seed": seed + i})
                    if safety.lag is not None:
                        m["auto_lead_s"] = safety.lag.lag_s
                    runs.append(m)
                    if keep_traces:
                        a = loop.arrays()
                        traces.setdefault(key, []).append(
                            {k: a[k] for k in ("t", "goal", "angle", "true_angle", "tilt")}
                        )
                    if progress is not None:
                        progress(
                            f"{key} test {i + 1}/{tests}: mse {m['mse']:.4f} rad^2, dropped {m['dropped']}, "
                            f"tipped {m.get('tipped', False)}"
                        )
                cell = {name: _mean_std([r.get(name) for r in runs]) for name in TABLE_METRICS}
                drops = sum(bool(r["dropped"]) for r in runs)
                tips = sum(bool(r.get("tipped")) for r in runs)
                cell.update(
                    {
                        "drops": drops,
                        "drop_rate": drops / max(1, len(runs)),
                        "tips": tips,
                        "failures": drops + tips,
                        "tests": runs,
                    }
                )
                cells[key] = cell
    finally:
        env.close()
    this_machine = machine_info()
    result: dict[str, Any] = {
        "what": "EFOLD Table IV, telemanipulation part: stand-in operator through simulated sensors",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "config": {
            "tests": int(tests),
            "seconds": float(seconds),
            "sensors": list(sensors),
            "policies": list(policies),
            "seed": int(seed),
            "mode": "fast (no real-time pacing)",
            "lead_s": float(lead_s),
            "leash": float(leash),
            "auto_lead": bool(auto_lead),
            "stall_release": float(stall_release),
            "units": {
                "mse": "rad^2 (block vs goal sent)",
                "mse_operator": "rad^2 (block vs operator's true angle)",
                "saturation_pct": "% of actuator-steps with |a| >= 0.99",
                "latency_steps": "steps of phase lag (positive = block behind goal)",
                "latency_s": "s",
                "loop_ms_p50": "ms compute per step",
                "loop_ms_p99": "ms",
            },
        },
        "machine": this_machine,
        "wall_s": time.perf_counter() - t_start,
        "missing_policies": missing,
        "cells": cells,
    }
    if previous is not None:
        redone = set(loaded) | set(missing)
        kept = {k: v for k, v in previous["cells"].items() if k.split("/", 1)[1] not in redone}
        result["cells"] = {**kept, **cells}
        order = [p for p in previous["config"]["policies"] if p not in redone] + list(policies)
        result["config"]["policies"] = order
        result["created"] = previous["created"]
        result["wall_s"] = previous.get("wall_s", math.nan)
        result["machine"] = previous.get("machine", result["machine"])  # the first run's; each re-run's is its own
        result["remeasured"] = {
            **previous.get("remeasured", {}),
            **{
                name: {
                    "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                    "wall_s": time.perf_counter() - t_start,
                    "machine": this_machine,
                }
                for name in loaded
            },
        }
        result["missing_policies"] = {
            **{k: v for k, v in previous.get("missing_policies", {}).items() if k not in redone},
            **missing,
        }
    if out is not None:
        write_json(result, out)
        result["path"] = str(out)
    if keep_traces:
        result["traces"] = traces
    return result


def _finite(values: Sequence[Any]) -> np.ndarray:
    """The finite numbers among ``values`` (``None`` and NaN left out: a test that has no value)."""
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return a[np.isfinite(a)]


def _stats(values: Sequence[Any]) -> tuple[float, float, float]:
    a = _finite(values)
    if not a.size:
        return math.nan, math.nan, math.nan
    return float(a.mean()), float(np.median(a)), float(a.max())


def table_iv_markdown(results: Sequence[dict[str, Any]]) -> str:
    """Table IV (telemanipulation part) as Markdown from one or more :func:`table_iv` results (one per setting of
    the lead and the leash)."""
    lines = ["# Table IV (telemanipulation part): stand-in operator through the simulated sensors", ""]
    for res in results:
        cfg = res["config"]
        st = safety_settings(res["config"])
        lead, leash, auto, release = st["lead_s"], st["leash"], st["auto_lead"], st["stall_release"]
        lines.append(
            f"* lead {_lead_label(res)}, leash {leash:g} rad: generated by `python -m efold_lib teleop-table "
            f"--tests {cfg['tests']} --seconds {cfg['seconds']:g}"
            + (f" --lead {lead:g}" if lead else "")
            + (" --auto-lead" if auto else "")
            + (f" --leash {leash:g}" if leash else "")
            + (f" --stall-release {release:g}" if release else "")
            + f" --policies {' '.join(cfg['policies'])}` on {machine_label(res['machine'])}, {res['created']}, "
            f"{res.get('wall_s', math.nan):.0f} s; "
            f"operator and sensor seeds {cfg['seed']}..{cfg['seed'] + cfg['tests'] - 1}, the same in every row."
            + "".join(
                f" Rows of `{name}` re-measured {r['created']}"
                + (f" on {machine_label(r['machine'])}" if r.get("machine") else "")
                + f" (`--merge --policies {name}`)."
                for name, r in res.get("remeasured", {}).items()
            )
        )
    lines += [
        "",
        "MSE in rad^2 of the wrapped angle error per test, then mean / median / worst over the tests; *vs "
        "operator* compares the robot's block with the operator's true angle (what a lead must be judged by), "
        "*vs goal* with the goal the loop sent. Lag: behind the operator, from the phase at the dominant "
        "frequency. Loop: compute per 40 ms step (sensor + safety + policy + 20 physics substeps), mean over "
        "the tests of each test's p50 and p99, fast mode. A test ends early when the block drops or turns over on "
        "the palm (*tipped*: tilted over 60 degrees for 0.2 s); its MSE covers the steps before.",
        "",
        "*95 % CI*: percentile bootstrap of the mean over the tests (metrics.bootstrap_mean_ci). Leash: the goal "
        "sent stays this close to the block (SafetyConfig.leash; 0: off); *release R*: after a stall it is held "
        "within R rad of the block (SafetyConfig.stall_release). Lead *auto*: the self-tuning lead "
        "(SafetyConfig.auto_lead), with the mean over the tests of its final estimate (s) in brackets.",
        "",
        "| sensor | policy | lead (s) | leash (rad) | tests | MSE vs operator mean / median / worst | "
        "95 % CI of the mean | MSE vs goal (mean) | saturation % | drops | tipped | lag (s) | "
        "loop p50 / p99 (ms) |",
        "|---|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for res in results:
        leash_cell = _leash_cell(res)
        for key, cell in res["cells"].items():
            sensor, policy = key.split("/", 1)
            tests = cell["tests"]
            lead_cell = _lead_label(res, tests)
            op = _stats([t.get("mse_operator") for t in tests])
            goal_mean = _stats([t.get("mse") for t in tests])[0]
            sat = _stats([t.get("saturation_pct") for t in tests])[0]
            lag = _stats([t.get("latency_operator_s") for t in tests])[0]
            p50 = _stats([t.get("loop_ms_p50") for t in tests])[0]
            p99 = _stats([t.get("loop_ms_p99") for t in tests])[0]
            tips = cell.get("tips", "n/a")  # tables from before the loop stopped on a turned-over block: not counted
            lo, hi = bootstrap_mean_ci(_finite([t.get("mse_operator") for t in tests]))
            lines.append(
                f"| {sensor} | {policy} | {lead_cell} | {leash_cell} | {len(tests)} | "
                f"{op[0]:.4f} / {op[1]:.4f} / {op[2]:.3f} | {lo:.4f} - {hi:.4f} | {goal_mean:.4f} | "
                f"{sat:.2f} | {cell['drops']} | {tips} | {lag:.3f} | {p50:.2f} / {p99:.2f} |"
            )
    lines += _lead_effect_lines(results)
    lines += [
        "",
        f"The paper's best human-online MSE (dense policy + camera, a person operating): "
        f"{PAPER_BEST_HUMAN_ONLINE_MSE:g} (its Table IV)."
        if PAPER_BEST_HUMAN_ONLINE_MSE is not None
        else f"No paper number: {_PAPER.missing}.",
    ]
    return "\n".join(lines) + "\n"


class MergeError(ValueError):
    """``table_iv(merge=True)`` cannot merge into ``out``: it was measured with other settings."""


def _mergeable(
    out: str | os.PathLike[str] | None,
    tests: int,
    seconds: float,
    seed: int,
    sensors: Sequence[str],
    lead_s: float,
    leash: float,
    auto_lead: bool = False,
    stall_release: float = 0.0,
) -> dict[str, Any]:
    """The existing result in ``out`` that :func:`table_iv` may merge re-measured cells into."""
    if out is None or not Path(out).exists():
        raise FileNotFoundError(f"nothing to merge into: {out} does not exist (run the whole table first)")
    prev = json.loads(Path(out).read_text(encoding="utf-8"))
    cfg = prev.get("config", {})
    want = {
        "tests": int(tests),
        "seconds": float(seconds),
        "seed": int(seed),
        "sensors": list(sensors),
        "lead_s": float(lead_s),
        "leash": float(leash),
        "auto_lead": bool(auto_lead),
        "stall_release": float(stall_release),
    }
    have = {**{k: cfg.get(k) for k in want}, **safety_settings(cfg)}
    if have != want:
        diff = ", ".join(f"{k} {have[k]!r} (asked {want[k]!r})" for k in want if have[k] != want[k])
        raise MergeError(f"cannot merge into {out}: it was measured with {diff}")
    return prev


def safety_settings(config: dict[str, Any]) -> dict[str, Any]:
    """The safety-layer settings a :func:`table_iv` result was measured with, from its ``config``: ``lead_s``,
    ``leash``, ``auto_lead`` and ``stall_release`` (0 / off for a setting the result predates). A result with all of
    them off is the plain table."""
    return {
        "lead_s": float(config.get("lead_s") or 0.0),
        "leash": float(config.get("leash") or 0.0),
        "auto_lead": bool(config.get("auto_lead") or False),
        "stall_release": float(config.get("stall_release") or 0.0),
    }


def seed_pairs(
    reference: Sequence[dict[str, Any]], tests: Sequence[dict[str, Any]]
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """The sessions of ``tests`` with the session of the same operator ``seed`` in ``reference``:
    ``(reference session, session)`` in the order of ``tests``; a seed missing from ``reference`` is left out."""
    before = {t.get("seed"): t for t in reference}
    return [(before[t.get("seed")], t) for t in tests if t.get("seed") in before]


def paired_change(
    reference: Sequence[dict[str, Any]], tests: Sequence[dict[str, Any]], key: str = "mse_operator"
) -> dict[str, Any] | None:
    """The per-operator change of ``key`` from ``reference`` to ``tests`` (:func:`seed_pairs`; pairs with a missing
    or non-finite value left out): ``{tests, mean_change, ci, better, worse}`` (``ci``: 95 % bootstrap interval of
    the mean change; ``better`` / ``worse``: the seeds whose value fell / rose). ``None`` with fewer than 2 pairs."""
    pairs = [(a.get(key), b.get(key)) for a, b in seed_pairs(reference, tests)]
    pairs = [(a, b) for a, b in pairs if _finite([a, b]).size == 2]
    if len(pairs) < 2:
        return None
    d = np.array([float(b) - float(a) for a, b in pairs])
    return {
        "tests": len(pairs),
        "mean_change": float(d.mean()),
        "ci": bootstrap_mean_ci(d),
        "better": int((d < 0).sum()),
        "worse": int((d > 0).sum()),
    }


def _leash_cell(res: dict[str, Any]) -> str:
    """The leash column of the tables: the leash (rad), and the stall release when there is one."""
    st = safety_settings(res["config"])
    return f"{st['leash']:g}" + (f", release {st['stall_release']:g}" if st["stall_release"] else "")


def _lead_label(res: dict[str, Any], tests: Sequence[dict[str, Any]] | None = None) -> str:
    """The lead of a result as the tables print it: ``0.16 s``-style seconds, or ``auto`` (with the tests' mean
    final estimate in brackets when ``tests`` are given)."""
    st = safety_settings(res["config"])
    lead, auto = st["lead_s"], st["auto_lead"]
    if not auto:
        return f"{lead:g}" if tests is not None else f"{lead:g} s"
    est = _finite([t.get("auto_lead_s") for t in tests or []])
    return f"auto ({est.mean():.2f})" if est.size else "auto"


def lead_effect(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Paired effect of the command prediction and the goal leash: for every cell of a result with a lead or a
    leash that also appears in a result with neither, with the same operator seeds, the per-seed change of the MSE
    against the operator (with minus without, rad^2): ``{sensor, policy, lead_s, leash, tests, mean_change, ci,
    better, worse}``. ``better``/``worse`` count the seeds whose MSE fell/rose."""
    base = [r for r in results if not any(safety_settings(r["config"]).values())]
    rows: list[dict[str, Any]] = []
    for res in results:
        st = safety_settings(res["config"])
        if not any(st.values()):
            continue
        for key, cell in res["cells"].items():
            ref = next((b["cells"][key] for b in base if key in b["cells"]), None)
            change = None if ref is None else paired_change(ref["tests"], cell["tests"])
            if change is None:
                continue
            sensor, policy = key.split("/", 1)
            rows.append(
                {
                    "sensor": sensor,
                    "policy": policy,
                    **st,
                    "leash_cell": _leash_cell(res),
                    "lead": _lead_label(res, cell["tests"]),
                    **change,
                }
            )
    return rows


def _lead_effect_lines(results: Sequence[dict[str, Any]]) -> list[str]:
    rows = lead_effect(results)
    if not rows:
        return []
    lines = [
        "",
        "Effect of the lead and the leash, paired by operator seed (MSE vs operator with minus without, "
        "rad^2; 95 % CI by bootstrap; an interval that excludes 0 is a change the tests resolve):",
        "",
        "| sensor | policy | lead (s) | leash (rad) | tests | mean change | 95 % CI | seeds better / worse |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['sensor']} | {r['policy']} | {r['lead']} | {r['leash_cell']} | {r['tests']} | "
            f"{r['mean_change']:+.4f} | {r['ci'][0]:+.4f} to {r['ci'][1]:+.4f} | "
            f"{r['better']} / {r['worse']} |"
        )
    return lines


def write_table_iv_markdown(
    out: str | os.PathLike[str] = TABLE_IV_MD, paths: Sequence[str | os.PathLike[str]] | None = None
) -> Path:
    """Render every Table IV JSON (default: ``table4_telemanipulation*.json`` in ``data/results``, no lead first)
    into one Markdown file, atomically; returns its path."""
    if paths is None:
        paths = sorted(RESULTS_DIR.glob("table4_telemanipulation*.json"), key=lambda p: (p != TABLE_IV_DEFAULT, p.name))
    results = [json.loads(Path(p).read_text(encoding="utf-8")) for p in paths]
    if not results:
        raise FileNotFoundError(f"no Table IV JSON to render (looked in {RESULTS_DIR})")
    return atomic_write(out, table_iv_markdown(results))
