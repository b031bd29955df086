"""Stalls in teleoperation sessions: how often the block is held still far from its goal, and what that costs.

A *stall* (:func:`efold_lib.metrics.stall_mask`) is a span of at least 1 s in which the goal sent is more than
1 rad from the block while the block turns less than 0.25 rad: the hand holds the block instead of turning it
after a fast swing. Every session of :func:`efold_lib.teleop.measure.table_iv` records ``stalls``, ``stall_s`` and
``mse_operator_stalled`` (the part of its MSE against the operator that the stalled steps contribute).

:func:`stall_rows` summarises the cells of such result files: the share of sessions with a stall, with its
Wilson 95 % interval, the stalled seconds, the mean MSE against the operator with and without the stalled
sessions, and the share of the squared error inside stalls. :func:`remedy_rows` pairs each file measured with a
remedy on the goal sent (the goal leash or the stall release, :class:`~efold_lib.teleop.safety.SafetyConfig`) with
the file of the same operators and lead without one: the per-operator change of the MSE against the operator, its
bootstrap interval, the failures and the sessions in which the remedy acted. :func:`write_stall_summary` renders
every file of a folder (``data/results/stalls/``) into one Markdown file with both tables. :func:`tilt_rows` asks
whether the stalled sessions are those in which the block tipped up on the palm (``tilt_stall_max_deg`` against the
unstalled sessions' ``tilt_max_deg``); :func:`write_tilt_summary` renders ``data/results/stalls-tilt/``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import DT, atomic_write
from efold_lib.metrics import (
    STALL_GAP,
    STALL_MIN_STEPS,
    STALL_STILL,
    TIPPED_DEG,
    wilson_interval,
)
from efold_lib.paths import RESULTS_DIR
from efold_lib.teleop.measure import paired_change, safety_settings, seed_pairs

STALLS_DIR = RESULTS_DIR / "stalls"
"""Where the stall measurements live (``teleop-table ... --out data/results/stalls/<name>.json``)."""
TILT_DIR = RESULTS_DIR / "stalls-tilt"
"""The same sessions measured again with the block's tilt recorded."""
TIPPED_DIR = RESULTS_DIR / "stalls-tipped"
"""The same sessions again, with how long the block stayed tipped (``tipped_longest_s``)."""

__all__ = [
    "STALLS_DIR",
    "lead_label",
    "TILT_DIR",
    "TIPPED_DIR",
    "remedy_markdown",
    "remedy_rows",
    "stall_markdown",
    "stall_rows",
    "tilt_markdown",
    "tilt_rows",
    "write_tilt_summary",
    "write_stall_summary",
]


def lead_label(config: dict[str, Any]) -> str:
    """The command prediction of a result file's config (``auto``, ``0.16 s`` or ``0`` for none), then its remedy
    on the goal sent, if any (``, leash 1.5 rad``, ``, release 0.8 rad``)."""
    st = safety_settings(config)
    label = "auto" if st["auto_lead"] else (f"{st['lead_s']:g} s" if st["lead_s"] else "0")
    return label + "".join(f", {name} {st[key]:g} rad" for key, name in _REMEDIES if st[key])


_REMEDIES = (("leash", "leash"), ("stall_release", "release"))
"""The safety layer's remedies on the goal sent: (setting, label)."""


def _has_remedy(config: dict[str, Any]) -> bool:
    return any(safety_settings(config)[key] for key, _ in _REMEDIES)


def _protocol(config: dict[str, Any]) -> tuple[Any, ...]:
    """What must match for two files' sessions to pair: operators, length, sensors and the lead."""
    st = safety_settings(config)
    return (
        int(config["seed"]),
        int(config["tests"]),
        float(config.get("seconds", 0.0)),
        tuple(config.get("sensors", ())),
        st["lead_s"],
        st["auto_lead"],
    )


def stall_rows(result: dict[str, Any], source: str = "") -> list[dict[str, Any]]:
    """One row per cell of a :func:`~efold_lib.teleop.measure.table_iv` result. Raises ``ValueError`` for a file
    whose sessions predate the stall fields."""
    cfg = result["config"]
    rows = []
    for key, cell in result["cells"].items():
        tests = cell["tests"]
        if any("stalls" not in t or "mse_operator_stalled" not in t for t in tests):
            raise ValueError(f"{source or 'the result'}: cell {key} has sessions without stall fields")
        stalled = np.array([int(t["stalls"]) > 0 for t in tests])
        mse = np.array([float(t["mse_operator"]) for t in tests])
        in_stalls = np.array([float(t["mse_operator_stalled"]) for t in tests])
        low, high = wilson_interval(int(stalled.sum()), len(tests))
        sensor, policy = key.split("/", 1)
        rows.append(
            {
                "source": source,
                "sensor": sensor,
                "policy": policy,
                "lead": lead_label(cfg),
                "operators": f"{cfg['seed']}-{cfg['seed'] + cfg['tests'] - 1}",
                "sessions": len(tests),
                "stalled_sessions": int(stalled.sum()),
                "stalled_share_ci95": [low, high],
                "stalls": int(sum(int(t["stalls"]) for t in tests)),
                "stall_s": float(sum(float(t["stall_s"]) for t in tests)),
                "mse_operator_mean": float(mse.mean()),
                "mse_operator_mean_unstalled": float(mse[~stalled].mean()) if (~stalled).any() else float("nan"),
                "squared_error_share_in_stalls": float(in_stalls.sum() / mse.sum()) if mse.sum() > 0 else 0.0,
                "worst_mse_operator": float(mse.max()),
                "worst_session_stalled": bool(stalled[int(mse.argmax())]),
            }
        )
    return rows


def stall_markdown(rows: list[dict[str, Any]], command: str = "") -> str:
    """The rows as a Markdown table, with the definition and the command that made it."""
    head = [
        "# Stalls in teleoperation sessions",
        "",
        f"A stall: at least {STALL_MIN_STEPS} steps ({STALL_MIN_STEPS * DT:g} s) in which the goal sent is more "
        f"than {STALL_GAP:g} rad from the block while the block spans less than {STALL_STILL:g} rad "
        "(`efold_lib.metrics.stall_mask`). MSE against the operator's true angle, rad². Interval: Wilson 95 %.",
        "",
    ]
    if command:
        head += [f"Rendered by `{command}` from the files named in the first column.", ""]
    lines = [
        "| file | sensor | policy | lead | operators | sessions with a stall | 95 % interval | stall s | "
        "MSE mean | MSE mean without stalled sessions | squared error in stalls | worst session (stalled?) |",
        "|---|---|---|---|---|---:|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lo, hi = r["stalled_share_ci95"]
        lines.append(
            f"| {r['source']} | {r['sensor']} | {r['policy']} | {r['lead']} | {r['operators']} | "
            f"{r['stalled_sessions']} / {r['sessions']} | {100 * lo:.0f}-{100 * hi:.0f} % | {r['stall_s']:.1f} | "
            f"{r['mse_operator_mean']:.4f} | {r['mse_operator_mean_unstalled']:.4f} | "
            f"{100 * r['squared_error_share_in_stalls']:.0f} % | {r['worst_mse_operator']:.3f} "
            f"({'yes' if r['worst_session_stalled'] else 'no'}) |"
        )
    return "\n".join(head + lines) + "\n"


def remedy_rows(results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Paired effect of a remedy on the goal sent. ``results`` maps a file name to a
    :func:`~efold_lib.teleop.measure.table_iv` result; every result with a leash or a stall release is paired, cell
    by cell and operator seed by seed, with the result of the same protocol (:func:`_protocol`) and no remedy.
    Per cell: ``mean_change`` of ``mse_operator`` (with minus without, rad²) and its bootstrap ``ci``, the seeds
    ``better`` / ``worse``, the ``failures`` (drops and tips) with and without, and ``acted`` (sessions in which the
    remedy held the goal back at least once), from :func:`~efold_lib.teleop.measure.paired_change`. A remedy file
    without a reference, and a cell with fewer than 2 paired sessions, are skipped."""
    refs = {_protocol(r["config"]): (name, r) for name, r in results.items() if not _has_remedy(r["config"])}
    rows = []
    for name, res in results.items():
        cfg = res["config"]
        if not _has_remedy(cfg) or _protocol(cfg) not in refs:
            continue
        ref_name, ref = refs[_protocol(cfg)]
        for key, cell in res["cells"].items():
            if key not in ref["cells"]:
                continue
            change = paired_change(ref["cells"][key]["tests"], cell["tests"])
            if change is None:
                continue
            pairs = seed_pairs(ref["cells"][key]["tests"], cell["tests"])
            fail = [sum(bool(t.get("dropped")) + bool(t.get("tipped")) for t in side) for side in zip(*pairs)]
            acted = sum(int(t.get("leashed_steps", 0)) > 0 or int(t.get("stall_releases", 0)) > 0 for _, t in pairs)
            sensor, policy = key.split("/", 1)
            rows.append(
                {
                    "source": name,
                    "reference": ref_name,
                    "sensor": sensor,
                    "policy": policy,
                    "setting": lead_label(cfg),
                    "sessions": change["tests"],
                    "mean_change": change["mean_change"],
                    "ci": list(change["ci"]),
                    "better": change["better"],
                    "worse": change["worse"],
                    "failures": fail[1],
                    "failures_reference": fail[0],
                    "acted": int(acted),
                    "stall_releases": int(sum(int(t.get("stall_releases", 0)) for _, t in pairs)),
                }
            )
    return rows


def remedy_markdown(rows: list[dict[str, Any]]) -> str:
    """The rows of :func:`remedy_rows` as a Markdown table."""
    lines = [
        "## Remedies on the goal sent, paired with the same operators without one",
        "",
        "Change of the MSE against the operator (with minus without, rad²; 95 % percentile bootstrap of the mean). "
        "*Acted*: sessions in which the leash or the release held the goal back at least once. Failures: drops "
        "and tips.",
        "",
        "| file | reference | sensor | policy | setting | sessions | mean change | 95 % interval | "
        "better / worse | failures (reference) | acted | releases |",
        "|---|---|---|---|---|---:|---:|---|---|---|---:|---:|",
    ]
    for r in rows:
        lo, hi = r["ci"]
        lines.append(
            f"| {r['source']} | {r['reference']} | {r['sensor']} | {r['policy']} | {r['setting']} | "
            f"{r['sessions']} | {r['mean_change']:+.4f} | {lo:+.4f} to {hi:+.4f} | {r['better']} / {r['worse']} | "
            f"{r['failures']} ({r['failures_reference']}) | {r['acted']} | {r['stall_releases']} |"
        )
    return "\n".join(lines) + "\n"


def write_stall_summary(folder: str | os.PathLike[str] = STALLS_DIR, out: str | os.PathLike[str] | None = None) -> Path:
    """Render every ``*.json`` in ``folder`` into ``folder/stalls.md`` (or ``out``): the stalls of every file, then
    the paired effect of each remedy (:func:`remedy_rows`) when the folder has one; returns the path."""
    folder = Path(folder)
    files = sorted(folder.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no stall measurements (*.json) in {folder}")
    results = {f.name: json.loads(f.read_text(encoding="utf-8")) for f in files}
    rows = [row for name, res in results.items() for row in stall_rows(res, name)]
    path = Path(out) if out is not None else folder / "stalls.md"
    cmd = 'python -c "from efold_lib.teleop.stalls import write_stall_summary as w; w()"'
    text = stall_markdown(rows, cmd)
    remedies = remedy_rows(results)
    if remedies:
        text += "\n" + remedy_markdown(remedies)
    atomic_write(path, text)
    return path


def tilt_rows(
    result: dict[str, Any], source: str = "", reference: dict[str, Any] | None = None
) -> list[dict[str, Any]]:
    """Per cell: the largest tilt (degrees) inside each stalled session's stalls, the unstalled sessions' largest
    tilt (median and 95th percentile), and ``tipped_stalls``: every stalled session's tilt inside its stalls is above
    that 95th percentile. With ``reference`` (the same sessions measured before), ``max_mse_difference``: the largest
    change of ``mse_operator`` over the sessions paired by seed (0 when the runs repeat). Raises ``ValueError`` for
    sessions without the tilt fields."""
    rows = []
    for key, cell in result["cells"].items():
        tests = cell["tests"]
        if any("tilt_max_deg" not in t for t in tests):
            raise ValueError(f"{source or 'the result'}: cell {key} has sessions without the tilt fields")
        stalled = [t for t in tests if int(t["stalls"]) > 0]
        calm = np.array([float(t["tilt_max_deg"]) for t in tests if int(t["stalls"]) == 0])
        p95 = float(np.percentile(calm, 95)) if calm.size else float("nan")
        inside = [float(t["tilt_stall_max_deg"]) for t in stalled]
        diff = float("nan")
        if reference is not None and key in reference.get("cells", {}):
            before = {t["seed"]: float(t["mse_operator"]) for t in reference["cells"][key]["tests"]}
            d = [abs(float(t["mse_operator"]) - before[t["seed"]]) for t in tests if t.get("seed") in before]
            diff = max(d) if d else float("nan")
        sensor, policy = key.split("/", 1)
        row = {
            "source": source,
            "sensor": sensor,
            "policy": policy,
            "sessions": len(tests),
            "stalled": [{"seed": int(t["seed"]), "tilt_in_stall_deg": v} for t, v in zip(stalled, inside)],
            "unstalled_tilt_median_deg": float(np.median(calm)) if calm.size else float("nan"),
            "unstalled_tilt_p95_deg": p95,
            "tipped_stalls": bool(inside) and all(v > p95 for v in inside),
            "max_mse_difference": diff,
        }
        if all("tipped_longest_s" in t for t in tests):  # how long the block stayed tipped (plan K's files)
            spells = np.array([float(t["tipped_longest_s"]) for t in tests if int(t["stalls"]) == 0])
            p95_s = float(np.percentile(spells, 95)) if spells.size else float("nan")
            for entry, t in zip(row["stalled"], stalled):
                entry["tipped_s"] = float(t["tipped_stall_longest_s"])
            row["unstalled_tipped_median_s"] = float(np.median(spells)) if spells.size else float("nan")
            row["unstalled_tipped_p95_s"] = p95_s
            row["long_tipped_stalls"] = bool(stalled) and all(e["tipped_s"] > p95_s for e in row["stalled"])
        rows.append(row)
    return rows


def tilt_markdown(rows: list[dict[str, Any]], command: str = "") -> str:
    """The rows of :func:`tilt_rows` as a Markdown table."""
    lines = [
        "# Stalls and the block's tilt",
        "",
        "Tilt: the angle (degrees) between the block's z axis and the palm's normal (the env's `info['tilt']`), "
        "largest inside a session's stalls, or over a whole session without a stall. *Tipped*: every stalled "
        "session's tilt inside its stalls is above the 95th percentile of the unstalled sessions' largest tilt. "
        "*Repeats*: the largest change of a session's MSE against the operator from the same session measured "
        "before (rad²; 0 means the runs repeat).",
        "",
    ]
    if command:
        lines += [f"Rendered by `{command}`.", ""]
    lines += [
        "| file | sensor | policy | sessions | stalled sessions: operator (tilt in the stall) | "
        "unstalled: largest tilt median / 95th pct | tipped | repeats |",
        "|---|---|---|---:|---|---|---|---:|",
    ]
    for r in rows:
        stalls = _stalled_cell(r, "tilt_in_stall_deg", ".0f")
        lines.append(
            f"| {r['source']} | {r['sensor']} | {r['policy']} | {r['sessions']} | {stalls} | "
            f"{r['unstalled_tilt_median_deg']:.1f} / {r['unstalled_tilt_p95_deg']:.1f} | "
            f"{'yes' if r['tipped_stalls'] else 'no'} | {r['max_mse_difference']:.1e} |"
        )
    spells = [r for r in rows if "long_tipped_stalls" in r]
    if spells:
        lines += [
            "",
            f"How long the block stayed tipped (tilted over {TIPPED_DEG:g} degrees, `metrics.TIPPED_DEG`): the "
            "longest such spell that overlaps each stall, against the longest spell of each session without a stall "
            "(s). *Long*: every stall's spell is above the 95th percentile of the unstalled sessions'.",
            "",
            "| file | sensor | policy | stalled sessions: operator (tipped spell, s) | "
            "unstalled: longest tipped spell median / 95th pct (s) | long |",
            "|---|---|---|---|---|---|",
        ]
        for r in spells:
            stalls = _stalled_cell(r, "tipped_s", ".2f")
            lines.append(
                f"| {r['source']} | {r['sensor']} | {r['policy']} | {stalls} | "
                f"{r['unstalled_tipped_median_s']:.2f} / {r['unstalled_tipped_p95_s']:.2f} | "
                f"{'yes' if r['long_tipped_stalls'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def _stalled_cell(row: dict[str, Any], key: str, fmt: str) -> str:
    """The stalled sessions of a :func:`tilt_rows` row as ``operator (value)``, ``none`` without one."""
    return ", ".join(f"{x['seed']} ({x[key]:{fmt}})" for x in row["stalled"]) or "none"


def write_tilt_summary(
    folder: str | os.PathLike[str] = TILT_DIR, reference: str | os.PathLike[str] = STALLS_DIR
) -> Path:
    """Render every ``*.json`` in ``folder`` into ``folder/tilt.md``, each checked against the file of the same
    name in ``reference`` when there is one; returns the path."""
    folder, reference = Path(folder), Path(reference)
    files = sorted(folder.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no tilt measurements (*.json) in {folder}")
    rows = []
    for f in files:
        ref = reference / f.name
        before = json.loads(ref.read_text(encoding="utf-8")) if ref.exists() else None
        rows += tilt_rows(json.loads(f.read_text(encoding="utf-8")), f.name, before)
    cmd = 'python -c "from efold_lib.teleop.stalls import write_tilt_summary as w; w()"'
    return atomic_write(folder / "tilt.md", tilt_markdown(rows, cmd))
