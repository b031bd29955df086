"""Tables of the shipped training curves: last and best validation, a window of epochs, the spread over seeds."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from efold_lib.paths import TRAINING_DIR


def _read_curves(directory: str | Path | None) -> dict[str, list[dict[str, str]]]:
    root = Path(directory) if directory is not None else TRAINING_DIR
    out = {}
    for path in sorted(root.glob("*.csv")):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            out[path.stem] = rows
    return out


def hours_to_reach(rows: list[dict[str, str]], level: float) -> float | None:
    """Wall-clock hours at the first validation whose success@0.1 is at least ``level`` (``None``: never)."""
    for r in rows:
        if float(r["success_01"]) >= level:
            return float(r["wall_clock_s"]) / 3600.0
    return None


REACH_LEVELS = (0.25, 0.5, 0.75)


def training_table(directory: str | Path | None = None) -> str:
    """A markdown table of the shipped training curves: last and best validation per run, steps, hours, throughput,
    and the wall-clock hours at which success@0.1 first reached each of :data:`REACH_LEVELS`."""
    reach_head = " | ".join(f"h to {lv:g}" for lv in REACH_LEVELS)
    lines = [
        "| run | epochs | env steps | hours | env steps/s | success@0.1 last (best) | success@0.05 last | drops last "
        f"| standard success last (best) | {reach_head} |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * len(REACH_LEVELS),
    ]
    for stem, rows in _read_curves(directory).items():
        last = rows[-1]
        best = max(float(r["success_01"]) for r in rows)
        best_std = max(float(r["standard_success"]) for r in rows)
        rate = float(last["env_steps"]) / max(float(last["wall_clock_s"]), 1e-9)
        reach = " | ".join("-" if (h := hours_to_reach(rows, lv)) is None else f"{h:.2f}" for lv in REACH_LEVELS)
        lines.append(
            f"| {stem} | {last['epoch']} | {int(float(last['env_steps'])):,} "
            f"| {float(last['wall_clock_s']) / 3600:.2f} "
            f"| {rate:.0f} | {float(last['success_01']):.2f} ({best:.2f}) | {float(last['success_005']):.2f} "
            f"| {last['drops']} | {float(last['standard_success']):.2f} ({best_std:.2f}) | {reach} |"
        )
    return "\n".join(lines)


def window_table(first: int, last: int, runs: list[str] | None = None, directory: str | Path | None = None) -> str:
    """Curves compared over one window of epochs ``first..last`` (both included): the validations in it, their mean
    success@0.1 (min-max) and success@0.05, the drops summed over them, and the wall-clock seconds per epoch between
    the window's first and last validation. The use: a fork against its control over the same epochs. ``runs``
    names the curves (file stems in ``data/training/``; default: all that have a validation in the window)."""
    curves = _read_curves(directory)
    lines = [
        f"| run | validations in epochs {first}-{last} | success@0.1 mean (min-max) | success@0.05 mean | drops | "
        "s per epoch |",
        "|---|---|---|---|---|---|",
    ]
    for stem in runs if runs is not None else sorted(curves):
        if stem not in curves:
            raise KeyError(f"no training curve {stem!r}")
        rows = [r for r in curves[stem] if first <= int(float(r["epoch"])) <= last]
        if not rows:
            if runs is not None:
                raise ValueError(f"{stem} has no validation in epochs {first}-{last}")
            continue
        s = np.array([float(r["success_01"]) for r in rows])
        s5 = np.mean([float(r["success_005"]) for r in rows])
        drops = sum(int(float(r["drops"])) for r in rows)
        e0, e1 = int(float(rows[0]["epoch"])), int(float(rows[-1]["epoch"]))
        per_epoch = (
            (float(rows[-1]["wall_clock_s"]) - float(rows[0]["wall_clock_s"])) / (e1 - e0) if e1 > e0 else math.nan
        )
        lines.append(
            f"| {stem} | {len(rows)} | {s.mean():.2f} ({s.min():.2f}-{s.max():.2f}) | {s5:.2f} | {drops} "
            f"| {per_epoch:.0f} |"
        )
    return "\n".join(lines)


def seed_table(epoch: int, directory: str | Path | None = None) -> str:
    """The spread over seeds at a common budget: curves whose names differ only in ``_seed<S>`` (a recipe run's
    ``-seed<S>``) form one variant, and
    each variant's runs that reached ``epoch`` are compared at their validation at that epoch.

    Columns: seeds compared, success@0.1 at ``epoch`` (mean, min-max), the best success@0.1 up to ``epoch`` (mean,
    min-max), standard success at ``epoch`` (mean), drops at ``epoch`` (sum) and wall-clock hours to get there (mean).
    Runs shorter than ``epoch`` are named in the last column and left out of the numbers; so is a fork whose row at
    ``epoch`` is its parent's (a fork's curve starts with the rows it inherited), which is counted once, under the
    first variant in name order that holds it.
    """
    groups: dict[str, dict[int, list[dict[str, str]]]] = {}
    for stem, rows in _read_curves(directory).items():
        m = re.fullmatch(r"(.+)[_-]seed(\d+)(.*)", stem)  # ddpg_sparse_seed0_lr3e-04; a recipe's paper-sparse-seed0
        if m:
            groups.setdefault(m.group(1) + m.group(3), {})[int(m.group(2))] = rows
    lines = [
        f"| variant | seeds at epoch {epoch} | success@0.1 at {epoch}, mean (min-max) | best up to {epoch}, mean "
        f"(min-max) | standard at {epoch}, mean | drops at {epoch} | hours to {epoch}, mean | left out |",
        "|---|---|---|---|---|---|---|---|",
    ]
    owner: dict[tuple[str, ...], str] = {}  # a row at ``epoch`` -> the first variant that reported it
    for variant, seeds in sorted(groups.items()):
        at, upto, short = {}, {}, []
        for seed, rows in sorted(seeds.items()):
            row = next((r for r in rows if int(float(r["epoch"])) == epoch), None)
            if row is None:
                short.append(f"seed {seed} ({rows[-1]['epoch']})")
                continue
            key = tuple(row.get(k, "") for k in ("env_steps", "wall_clock_s", "success_01", "success_005", "drops"))
            if key in owner:
                short.append(f"seed {seed} (a fork: its row is {owner[key]}'s)")
                continue
            owner[key] = variant
            at[seed] = row
            upto[seed] = max(float(r["success_01"]) for r in rows if int(float(r["epoch"])) <= epoch)
        if not at:
            continue
        s = np.array([float(r["success_01"]) for r in at.values()])
        b = np.array(list(upto.values()))
        std = np.mean([float(r["standard_success"]) for r in at.values()])
        drops = sum(int(float(r["drops"])) for r in at.values())
        hours = np.mean([float(r["wall_clock_s"]) / 3600.0 for r in at.values()])
        lines.append(
            f"| {variant} | {', '.join(map(str, at))} | {s.mean():.2f} ({s.min():.2f}-{s.max():.2f}) "
            f"| {b.mean():.2f} ({b.min():.2f}-{b.max():.2f}) | {std:.2f} | {drops} | {hours:.2f} "
            f"| {', '.join(short) or '-'} |"
        )
    return "\n".join(lines)


def spread_check(
    candidate: str, seeds: list[str], first: int, last: int, directory: str | Path | None = None
) -> dict[str, object]:
    """Whether the curve ``candidate`` lies inside the spread of the curves ``seeds`` (file stems in
    ``data/training/``) at the same epochs: for each of its validated epochs in ``first..last`` that every seed also
    validated, the seeds' min and max success@0.1 there. Returns ``{"epochs", "inside", "below", "above",
    "chance_inside", "mean_candidate", "mean_seeds", "rows"}``; ``rows`` is one ``(epoch, value, seeds_min,
    seeds_max)`` per epoch. ``chance_inside`` is the share of epochs one more seed of the *same* path would have
    inside the min-max of ``n`` seeds, ``(n - 1) / (n + 1)`` (exchangeable draws), and ``1 / (n + 1)`` below and
    above each: the yardstick for "inside the spread" (with 3 seeds, half the epochs).
    Raises ``KeyError`` for a missing curve and ``ValueError`` when no epoch is shared."""
    curves = _read_curves(directory)
    for stem in [candidate, *seeds]:
        if stem not in curves:
            raise KeyError(f"no training curve {stem!r}")
    if not seeds:
        raise ValueError("spread_check needs at least one seed curve")

    def by_epoch(stem: str) -> dict[int, float]:
        return {
            int(float(r["epoch"])): float(r["success_01"])
            for r in curves[stem]
            if first <= int(float(r["epoch"])) <= last and r.get("success_01", "") != ""
        }

    cand, others = by_epoch(candidate), [by_epoch(s) for s in seeds]
    shared = sorted(e for e in cand if all(e in o for o in others))
    if not shared:
        raise ValueError(f"{candidate} and {', '.join(seeds)} share no validated epoch in {first}-{last}")
    rows = [(e, cand[e], min(o[e] for o in others), max(o[e] for o in others)) for e in shared]
    return {
        "epochs": len(rows),
        "inside": sum(lo <= v <= hi for _, v, lo, hi in rows),
        "below": sum(v < lo for _, v, lo, _ in rows),
        "above": sum(v > hi for _, v, _, hi in rows),
        "chance_inside": (len(seeds) - 1) / (len(seeds) + 1),
        "mean_candidate": float(np.mean([v for _, v, _, _ in rows])),
        "mean_seeds": float(np.mean([np.mean([o[e] for o in others]) for e in shared])),
        "rows": rows,
    }
