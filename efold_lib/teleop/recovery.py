"""Hard moments of teleoperation as training starts and as a test: the block tipped on the palm.

Stalls (:mod:`efold_lib.teleop.stalls`) come, in six of the seven measured, with the block tipped more than
:data:`~efold_lib.metrics.TIPPED_DEG` for about a second or more. Upstream's episodes start from a settled, flat
block, so a policy rarely practises getting a tipped block back. This module

* **collects** such moments: :func:`collect_states` runs stand-in operator sessions through a simulated sensor
  (the Table IV setup, :func:`efold_lib.teleop.measure.table_iv`) and keeps the simulator state at steps of
  *tipped spells* (consecutive steps with the tilt above ``tipped_deg``) that last at least ``min_spell_s``,
  every ``every``-th step from each spell's start, with the goal sent then (a :class:`~efold_lib.sim_state.StateBank`,
  ``python -m efold_lib recovery-states``). Training starts a share of its episodes from such a bank
  (``TrainConfig.recovery_fraction``).
* **tests** a policy from them: :func:`recovery_test` starts one trial per state of a bank collected on other
  operators, holds the goal recorded with it, and runs ``steps`` control steps. A trial *recovers* when the block
  comes within ``threshold`` rad of the goal before it drops; it *stalls* when :func:`efold_lib.metrics.stall_mask`
  finds a stall in it. :func:`recovery_compare` pairs two policies' trials state by state
  (``python -m efold_lib recovery-test``).

Operator seeds: the bank a recipe trains on and the bank it is tested on come from operators apart from each
other and from Table IV's (0-19 and 100-199): :data:`TRAIN_OPERATORS` and :data:`TEST_OPERATORS`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import DT, SUCCESS_THRESHOLDS, atomic_write, machine_info, machine_label, write_json
from efold_lib.metrics import TIPPED_DEG, stall_mask, true_runs, wilson_interval
from efold_lib.paths import RESULTS_DIR
from efold_lib.rotations import wrap_angle
from efold_lib.sim_state import BANK_ARRAYS, StateBank

__all__ = [
    "RECOVERY_DIR",
    "TEST_OPERATORS",
    "TRAIN_OPERATORS",
    "collect_states",
    "pair_markdown",
    "pair_rows",
    "recovery_compare",
    "recovery_markdown",
    "recovery_test",
    "write_pairs",
    "write_recovery",
]

TRAIN_OPERATORS: tuple[int, int] = (1000, 1100)
"""Operator seeds ``[start, stop)`` of the bank that training starts from (apart from Table IV's 0-199)."""
TEST_OPERATORS: tuple[int, int] = (2000, 2050)
"""Operator seeds ``[start, stop)`` of the bank that :func:`recovery_test` is run on."""
RECOVERY_DIR = RESULTS_DIR / "recovery"
"""Where the recovery tests' results live."""


def collect_states(
    policy: str | Any = "best",
    sensors: Sequence[str] = ("imu", "camera"),
    operators: Sequence[int] = range(*TRAIN_OPERATORS),
    seconds: float = 30.0,
    auto_lead: bool = True,
    tipped_deg: float = TIPPED_DEG,
    min_spell_s: float = 0.4,
    every: int = 2,
    progress: Callable[[str], None] | None = None,
) -> StateBank:
    """The states at the tipped spells of stand-in operator sessions (see the module docstring).

    Each session is Table IV's: operator and sensor seed ``op``, ``policy`` behind the safety layer (with the
    self-tuning lead when ``auto_lead``), ``seconds`` of control time, fast mode."""
    from efold_lib.env import make_env
    from efold_lib.teleop.loop import TeleopLoop
    from efold_lib.teleop.measure import _load_policy
    from efold_lib.teleop.operator import StandInOperator
    from efold_lib.teleop.safety import SafetyLayer
    from efold_lib.teleop.sources import make_source

    if not (math.isfinite(tipped_deg) and 0 < tipped_deg < 90 and math.isfinite(min_spell_s) and min_spell_s >= 0):
        raise ValueError(f"need 0 < tipped_deg < 90 and min_spell_s >= 0, got {tipped_deg!r}, {min_spell_s!r}")
    if isinstance(every, bool) or int(every) < 1:
        raise ValueError(f"every must be an integer >= 1, got {every!r}")
    pol, pol_name = _load_policy(policy)
    env = make_env(reward="dense", max_steps=None, goal_rate=True)
    limit = math.radians(tipped_deg)
    min_steps = max(1, int(round(min_spell_s / DT)))
    parts: dict[str, list[Any]] = {k: [] for k in BANK_ARRAYS}
    sessions = 0
    try:
        for sensor in sensors:
            for op in operators:
                seen: list[tuple[Any, ...]] = []  # (tilt, qpos, qvel, goal, angle) of every step, tipped or not

                def view(rec: Any, loop: Any, seen: list[tuple[Any, ...]] = seen) -> None:
                    tilted = math.isfinite(rec.tilt) and rec.tilt > limit
                    d = loop.env.data
                    seen.append(
                        (
                            rec.tilt,
                            d.qpos.copy() if tilted else None,
                            d.qvel.copy() if tilted else None,
                            rec.goal,
                            rec.angle,
                        )
                    )

                src = make_source(sensor, StandInOperator(seed=int(op)), seed=int(op))
                loop = TeleopLoop(pol, src, env=env, seed=int(op), safety=SafetyLayer(auto_lead=auto_lead), view=view)
                loop.run(seconds, realtime=False)
                sessions += 1
                tilt = np.array([s[0] for s in seen], dtype=float)
                kept = 0
                for start, end in true_runs(np.nan_to_num(tilt) > limit):
                    if end - start < min_steps:
                        continue
                    for k in range(start, end, int(every)):
                        t, qpos, qvel, goal, angle = seen[k]
                        for key, v in zip(BANK_ARRAYS, (qpos, qvel, goal, angle, t, int(op))):
                            parts[key].append(v)
                        kept += 1
                if progress is not None:
                    progress(f"{sensor} operator {op}: {len(seen)} steps, {kept} states kept")
    finally:
        env.close()
    meta = {
        "what": "simulator states at tipped spells of stand-in operator sessions (efold_lib.teleop.recovery)",
        "policy": pol_name,
        "sensors": list(sensors),
        "operators": [int(o) for o in operators],
        "seconds": float(seconds),
        "auto_lead": bool(auto_lead),
        "tipped_deg": float(tipped_deg),
        "min_spell_s": float(min_spell_s),
        "every": int(every),
        "sessions": sessions,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
    }
    if not parts["qpos"]:
        return StateBank.empty(env.model.nq, env.model.nv, meta)
    return StateBank(*(np.array(parts[k], dtype=np.int64 if k == "operator" else float) for k in BANK_ARRAYS), meta)


def recovery_test(
    policy: str | Any,
    bank: StateBank,
    steps: int = 100,
    threshold: float = SUCCESS_THRESHOLDS[0],
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """One trial per state of ``bank``: start there, hold the goal recorded with it (wrapped to (-pi, pi]) for
    ``steps`` control steps. Returns ``{"policy", "trials": [...], "summary": {...}}``; each trial has ``seed`` (the
    state's index), ``operator``, ``recovered``, ``failed`` (1 - recovered), ``steps_to_goal`` (NaN when not
    recovered), ``dropped``, ``stalled``, ``start_error`` (rad) and ``start_tilt_deg``."""
    from efold_lib.env import make_env
    from efold_lib.teleop.measure import _load_policy

    if isinstance(steps, bool) or int(steps) < 2:
        raise ValueError(f"steps must be an integer >= 2, got {steps!r}")
    if not (math.isfinite(threshold) and 0 < threshold < math.pi):
        raise ValueError(f"threshold must be in (0, pi) rad, got {threshold!r}")
    pol, name = _load_policy(policy)
    env = make_env(reward="dense", max_steps=None, goal_rate=True)
    trials = []
    try:
        for i in range(len(bank)):
            goal = float(wrap_angle(bank.goal[i]))
            env.reset(seed=i, options={"initial_state": bank.state(i), "goal_angle": goal})
            obs = env.set_goal(goal, rate=0.0)
            if hasattr(pol, "reset"):
                pol.reset()
            start_error = abs(float(wrap_angle(env.block_angle - goal)))
            angles, dropped = [], False
            for _ in range(int(steps)):
                obs, _, _, _, info = env.step(np.asarray(pol.act(obs), dtype=np.float64))
                angles.append(float(info["angle"]))
                if info["dropped"] or info["diverged"]:
                    dropped = True
                    break
            a = np.array(angles)
            near = np.flatnonzero(np.abs(wrap_angle(a - goal)) < threshold)
            recovered = bool(near.size) and not (dropped and near[0] == a.size - 1)
            trials.append(
                {
                    "seed": i,
                    "operator": int(bank.operator[i]),
                    "recovered": recovered,
                    "failed": float(not recovered),
                    "steps_to_goal": float(near[0] + 1) if recovered else math.nan,
                    "dropped": dropped,
                    "stalled": bool(a.size and stall_mask(a, np.full_like(a, goal)).any()),
                    "start_error": start_error,
                    "start_tilt_deg": math.degrees(float(bank.tilt[i])),
                }
            )
            if progress is not None and (i + 1) % 50 == 0:
                progress(f"{name}: {i + 1}/{len(bank)} trials")
    finally:
        env.close()
    return {"policy": name, "trials": trials, "summary": _summary(trials)}


def _summary(trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
    n = len(trials)
    k = sum(t["recovered"] for t in trials)
    lo, hi = wilson_interval(k, n)
    times = np.array([t["steps_to_goal"] for t in trials if t["recovered"]], dtype=float)
    return {
        "trials": n,
        "recovered": k,
        "recovered_share": k / n if n else math.nan,
        "recovered_ci": [lo, hi],
        "steps_to_goal_median": float(np.median(times)) if times.size else math.nan,
        "dropped": sum(t["dropped"] for t in trials),
        "stalled": sum(t["stalled"] for t in trials),
    }


def recovery_compare(reference: dict[str, Any], other: dict[str, Any]) -> dict[str, Any] | None:
    """``other``'s trials against ``reference``'s, state by state (:func:`efold_lib.teleop.measure.paired_change`):
    the change of the failed share (negative is better) with its 95 % bootstrap interval, and the states only one
    of the two recovers."""
    from efold_lib.teleop.measure import paired_change

    change = paired_change(reference["trials"], other["trials"], key="failed")
    if change is None:
        return None
    ref = {t["seed"]: t["recovered"] for t in reference["trials"]}
    only_other = sum(t["recovered"] and not ref.get(t["seed"], True) for t in other["trials"])
    only_ref = sum(ref.get(t["seed"], False) and not t["recovered"] for t in other["trials"])
    return {
        "reference": reference["policy"],
        "policy": other["policy"],
        "failed_change": change["mean_change"],
        "ci": change["ci"],
        "only_policy": only_other,
        "only_reference": only_ref,
    }


def recovery_markdown(results: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of :func:`recovery_test` results; each after the first is also paired with the first."""
    if not results:
        return ""
    lines = [
        "| policy | trials | recovered (95 %) | median steps to goal | dropped | stalled | failed share vs "
        f"`{Path(results[0]['policy']).name}` (95 %) | only it / only the reference |",
        "|---|---:|---|---:|---:|---:|---|---|",
    ]
    for r in results:
        s = r["summary"]
        c = recovery_compare(results[0], r) if r is not results[0] else None
        versus = "-" if c is None else f"{c['failed_change']:+.3f} ({c['ci'][0]:+.3f} to {c['ci'][1]:+.3f})"
        only = "-" if c is None else f"{c['only_policy']} / {c['only_reference']}"
        lines.append(
            f"| `{Path(r['policy']).name}` | {s['trials']} | {s['recovered_share']:.3f} ({s['recovered_ci'][0]:.3f}-"
            f"{s['recovered_ci'][1]:.3f}) | {s['steps_to_goal_median']:.0f} | {s['dropped']} | {s['stalled']} | "
            f"{versus} | {only} |"
        )
    return "\n".join(lines) + "\n"


def write_recovery(
    results: Sequence[dict[str, Any]], out: str | os.PathLike[str], bank_path: str, bank_meta: dict[str, Any]
) -> Path:
    """Write the results to ``out`` (JSON) and the table beside it (``.md``); returns the JSON path."""
    data = {
        "what": "recovery test: one trial per bank state, the recorded goal held (efold_lib.teleop.recovery)",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "bank": {"path": bank_path, **{k: v for k, v in bank_meta.items() if k != "machine"}},
        "results": list(results),
    }
    out = Path(out)
    write_json(data, out)
    head = (
        f"Written by `python -m efold_lib recovery-test --states {bank_path}` on {machine_label(data['machine'])}, "
        f"{data['created']}: one trial per state of the bank, the goal recorded with it held for the trial.\n\n"
    )
    atomic_write(out.with_suffix(".md"), head + recovery_markdown(results))
    return out


def pair_rows(paths: Sequence[str | os.PathLike[str]], pairs: Sequence[tuple[str, str]]) -> list[dict[str, Any]]:
    """For each Table IV result file of ``paths`` and each ``(policy, control)`` of ``pairs`` whose cells it holds:
    the per-operator change of ``mse_operator`` from the control to the policy
    (:func:`efold_lib.teleop.measure.paired_change`), both means, the sessions with a stall and the failures."""
    from efold_lib.teleop.measure import paired_change

    rows = []
    for path in paths:
        res = json.loads(Path(path).read_text())
        for sensor in res["config"]["sensors"]:
            for policy, control in pairs:
                a, b = res["cells"].get(f"{sensor}/{control}"), res["cells"].get(f"{sensor}/{policy}")
                if a is None or b is None:
                    continue
                change = paired_change(a["tests"], b["tests"]) or {}
                rows.append(
                    {
                        "file": Path(path).name,
                        "sensor": sensor,
                        "operators": f"{res['config']['seed']}-{res['config']['seed'] + res['config']['tests'] - 1}",
                        "policy": policy,
                        "control": control,
                        "mse_policy": b["mse_operator"]["mean"],
                        "mse_control": a["mse_operator"]["mean"],
                        "change": change.get("mean_change", math.nan),
                        "ci": change.get("ci", [math.nan, math.nan]),
                        "better": change.get("better", 0),
                        "worse": change.get("worse", 0),
                        "stalled": [sum(bool(t.get("stalls")) for t in c["tests"]) for c in (b, a)],
                        "failures": [c["failures"] for c in (b, a)],
                    }
                )
    return rows


def pair_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """:func:`pair_rows` as a Markdown table (a policy given as a path is shown by its folder's name)."""
    lines = [
        "| sensor, operators | policy | control | MSE vs operator: policy / control (rad²) | paired change (95 %) "
        "| better / worse | sessions with a stall | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['sensor']}, {r['operators']} | `{Path(r['policy']).name}` | `{Path(r['control']).name}` | "
            f"{r['mse_policy']:.4f} / "
            f"{r['mse_control']:.4f} | {r['change']:+.4f} ({r['ci'][0]:+.4f} to {r['ci'][1]:+.4f}) | "
            f"{r['better']} / {r['worse']} | {r['stalled'][0]} / {r['stalled'][1]} | {r['failures'][0]} / "
            f"{r['failures'][1]} |"
        )
    return "\n".join(lines) + "\n"


def write_pairs(
    paths: Sequence[str | os.PathLike[str]], pairs: Sequence[tuple[str, str]], out: str | os.PathLike[str]
) -> Path:
    """Render :func:`pair_rows` of ``paths`` into ``out`` (Markdown), with the files it was rendered from."""
    names = ", ".join(f"`{Path(p).name}`" for p in paths)
    head = (
        "# Table IV sessions, policy against its control, paired by operator\n\n"
        f"From {names}; MSE against the operator's true angle (rad²); interval: 95 % bootstrap of the mean paired "
        "change; a stall as in `efold_lib.metrics.stall_mask`; failures are drops and blocks turned over.\n\n"
    )
    return atomic_write(out, head + pair_markdown(pair_rows(paths, pairs)))
