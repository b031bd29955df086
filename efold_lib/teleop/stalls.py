"""Stalls in teleoperation sessions: how often the block is held still far from its goal, and what that costs.

A *stall* (:func:`efold_lib.metrics.stall_mask`) is a span of at least 1 s in which the goal sent is more than
1 rad from the block while the block turns less than 0.25 rad: the hand holds the block instead of turning it
after a fast swing. Every session of :func:`efold_lib.teleop.measure.table_iv` records ``stalls``, ``stall_s`` and
``mse_operator_stalled`` (the part of its MSE against the operator that the stalled steps contribute).

:func:`stall_rows` summarises the cells of such result files: the share of sessions with a stall, with its
Wilson 95 % interval, the stalled seconds, the mean MSE against the operator with and without the stalled
sessions, and the share of the squared error inside stalls. :func:`write_stall_summary` renders every file of a
folder (``data/results/stalls/``) into one Markdown table.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import DT, atomic_write
from efold_lib.metrics import STALL_GAP, STALL_MIN_STEPS, STALL_STILL, wilson_interval
from efold_lib.paths import RESULTS_DIR

STALLS_DIR = RESULTS_DIR / "stalls"
"""Where the stall measurements live (``teleop-table ... --out data/results/stalls/<name>.json``)."""

__all__ = ["STALLS_DIR", "lead_label", "stall_markdown", "stall_rows", "write_stall_summary"]


def lead_label(config: dict[str, Any]) -> str:
    """The command prediction of a result file's config: ``auto``, ``0.16 s`` or ``0`` (none)."""
    if config.get("auto_lead"):
        return "auto"
    lead = float(config.get("lead_s", 0.0))
    label = f"{lead:g} s" if lead else "0"
    return label + (f", leash {float(config['leash']):g} rad" if config.get("leash") else "")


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


def write_stall_summary(folder: str | os.PathLike[str] = STALLS_DIR, out: str | os.PathLike[str] | None = None) -> Path:
    """Render every ``*.json`` in ``folder`` into ``folder/stalls.md`` (or ``out``); returns the path."""
    folder = Path(folder)
    files = sorted(folder.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no stall measurements (*.json) in {folder}")
    rows = []
    for f in files:
        rows += stall_rows(json.loads(f.read_text(encoding="utf-8")), f.name)
    path = Path(out) if out is not None else folder / "stalls.md"
    cmd = 'python -c "from efold_lib.teleop.stalls import write_stall_summary as w; w()"'
    atomic_write(path, stall_markdown(rows, cmd))
    return path
