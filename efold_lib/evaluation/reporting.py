"""Results on disk and the tables made from them: per-policy result JSONs, Tables II and III in markdown.

* :func:`write_results` -- evaluate each policy on every protocol and write ``<policy>.json`` (with the
  trial counts, seed and machine), then the tables;
* :func:`load_results` -- read them back;
* :func:`table_rows` / :func:`format_tables` / :func:`write_tables` -- Tables II (sinusoid) and III (step)
  and the success rates, as data, as markdown, and as ``tables.md`` + ``tables.json``.

The paper's rows come from :data:`efold_lib.paths.PAPER_TABLES_JSON` (``../shared/paper/efold-tables.json``,
the numbers as printed in the paper, read by :func:`load_paper_tables`). Without that file (a clean clone)
the tables are still written, without paper rows, and say why.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import DT, atomic_write, write_json
from efold_lib.evaluation.protocols import evaluate_policy
from efold_lib.evaluation.trials import DEFAULT_SEED, PROTOCOLS, SINUSOID_CONDITIONS, STEP_KEYS, TRACKING_KEYS
from efold_lib.paper import PaperTables, load_paper_tables
from efold_lib.paths import PAPER_TABLES_JSON, RESULTS_DIR

__all__ = [
    "TABLE_POLICIES",
    "PaperTables",
    "available_table_policies",
    "format_tables",
    "load_paper_tables",
    "load_results",
    "table_rows",
    "write_results",
    "write_tables",
]

TABLE_POLICIES: tuple[str, ...] = ("efold-authors", "dense", "sparse", "best", "mixed", "anticipate")
"""Policies of the shipped tables (``best`` and ``mixed`` when they exist)."""
PAPER_POLICIES: tuple[str, ...] = ("dense", "sparse")
"""The paper's two policies, in its tables' order."""


def paper_note(paper: PaperTables) -> str:
    """The tables' sentence about their paper rows: where the numbers come from, or why there are none."""
    if paper.missing:
        return f"No paper rows: {paper.missing}."
    return (
        f"Paper rows: the numbers as printed in the paper's Tables II and III (from {paper.source}"
        "), 200 tests per policy. Its MSE column says rad; its energy is its mean energy Ē; its t_p and t_st "
        "seem counted from the episode start (subtract 50 steps to compare with ours, counted from the onset). "
        "L (s) of a paper row is its L in steps × 0.04 s."
    )


def available_table_policies() -> list[str]:
    """The :data:`TABLE_POLICIES` that :func:`efold_lib.policies.available_policies` knows."""
    from efold_lib.policies import available_policies

    known = set(available_policies())
    return [p for p in TABLE_POLICIES if p in known]


def write_results(
    policies: Sequence[str] | None = None,
    out_dir: str | os.PathLike[str] = RESULTS_DIR,
    trials: int | Mapping[str, int] | None = None,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    protocols: Sequence[str] = PROTOCOLS,
) -> dict[str, Path]:
    """Evaluate each policy on every protocol, write ``OUT/<policy>.json``, then the tables of every per-policy JSON
    in ``OUT`` (:func:`write_tables`); returns the paths.

    ``policies`` defaults to :func:`available_table_policies`. The JSONs record the trial
    counts used (``trials``, next to the paper's ``paper_trials``), the seed and the machine.
    """
    from efold_lib.policies import policy_origin  # the policy stack (and SB3) only when policies are evaluated

    names = list(policies) if policies is not None else available_table_policies()
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    for name in names:
        res = evaluate_policy(
            name,
            protocols=protocols,
            trials=trials,
            seed=seed,
            workers=workers,
            engine=engine,
            ray_address=ray_address,
            progress=progress,
        )
        origin = policy_origin(name) if isinstance(name, str) else ""
        if origin:
            res["origin"] = origin
        path = out / f"{_safe_name(name)}.json"
        write_json(res, path)
        paths[name] = path
    paths["tables"] = write_tables(out)  # every per-policy JSON in the folder, not only this run's
    return paths


def _safe_name(name: str) -> str:
    stem = Path(name).name if ("/" in name or os.sep in name) else name
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem) or "policy"


def load_results(
    results_dir: str | os.PathLike[str] = RESULTS_DIR, policies: Sequence[str] | None = None
) -> dict[str, dict[str, Any]]:
    """The per-policy result JSONs in ``results_dir`` (written by :func:`write_results`), keyed by policy name.

    ``policies`` picks and orders them (missing ones are skipped); by default every
    ``*.json`` except ``tables.json``, in :data:`TABLE_POLICIES` order first.
    """
    d = Path(results_dir)
    found: dict[str, dict[str, Any]] = {}
    for path in sorted(d.glob("*.json")) if d.is_dir() else []:
        if path.name == "tables.json":
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable result JSON ({exc})") from None
        if isinstance(data, dict) and "protocols" in data:
            found[str(data.get("policy", path.stem))] = data
    if policies is not None:
        return {p: found[p] for p in policies if p in found}
    order = [p for p in TABLE_POLICIES if p in found] + sorted(p for p in found if p not in TABLE_POLICIES)
    return {p: found[p] for p in order}


def _fmt(stat: Any, digits: int) -> str:
    if not isinstance(stat, Mapping) or stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _printed(value: float | None) -> str:
    """A paper number as printed (blank where the paper has none)."""
    return "" if value is None else f"{value:g}"


def _paper_label(policy: str) -> str:
    return f"paper ({policy})"


def table_rows(results: Mapping[str, Mapping[str, Any]], paper: PaperTables | None = None) -> dict[str, Any]:
    """Tables II, III and the success table as plain data (``{"table2": ..., "table3": ..., "success": ...}``).

    ``paper`` defaults to :func:`load_paper_tables` of the shared file; its rows come first in each condition.
    """
    paper = load_paper_tables() if paper is None else paper
    t2: list[dict[str, Any]] = []
    for a, w in SINUSOID_CONDITIONS:
        for src in PAPER_POLICIES:
            cell = paper.table2.get(src, {}).get((a, w))
            if cell is not None:
                t2.append(
                    {
                        "alpha": a,
                        "omega": w,
                        "source": _paper_label(src),
                        "paper": True,
                        **cell,
                        "latency_s": cell["latency_steps"] * DT,
                    }
                )
        for name, res in results.items():
            sin = res.get("protocols", {}).get("sinusoid")
            if not sin:
                continue
            c = next(
                (c for c in sin["conditions"] if math.isclose(c["alpha"], a) and math.isclose(c["omega"], w)), None
            )
            if c is None:
                continue
            t2.append(
                {
                    "alpha": a,
                    "omega": w,
                    "source": name,
                    "paper": False,
                    "trials": c["trials"],
                    "drops": c["drops"],
                    **{k: c[k] for k in TRACKING_KEYS},
                }
            )
    t3: list[dict[str, Any]] = []
    for src in PAPER_POLICIES:
        cell = paper.table3.get(src)
        if cell is not None:
            t3.append({"source": _paper_label(src), "paper": True, **cell})
    for name, res in results.items():
        st = res.get("protocols", {}).get("step")
        if st:
            t3.append(
                {
                    "source": name,
                    "paper": False,
                    "trials": st["trials"],
                    "drops": st["drops"],
                    "settled_fraction": st["settled_fraction"],
                    **{k: st[k] for k in STEP_KEYS},
                }
            )
    succ: list[dict[str, Any]] = []
    for name, res in results.items():
        row: dict[str, Any] = {"source": name}
        for p in ("validation", "standard"):
            r = res.get("protocols", {}).get(p)
            if r:
                row[p] = {k: r[k] for k in ("trials", "success_rate_0.1", "success_rate_0.05", "drops")}
        succ.append(row)
    return {"table2": t2, "table3": t3, "success": succ, "paper_source": paper.source, "paper_note": paper_note(paper)}


def format_tables(results: Mapping[str, Mapping[str, Any]], paper: PaperTables | None = None) -> str:
    """Markdown Tables II (sinusoid) and III (step) and the success rates; the paper's rows as printed there."""
    paper = load_paper_tables() if paper is None else paper
    rows = table_rows(results, paper)
    lines = [
        "## Table II: sinusoidal goal G = α·sin(ω·t), 400 steps, block from 0 rad",
        "",
        "Mean ± std over the completed trials. MSE: wrapped, rad². L: latency at the goal's dominant "
        "frequency, steps (negative = lag; × 0.04 s). Saturation: % of commands with |a| ≥ 0.99. "
        "Energy: Σ|a| per 100 steps.",
        "",
        "| α (rad) | ω (rad/step) | source | trials | MSE (rad²) | L (steps) | L (s) | saturation (%) "
        "| energy / 100 steps | drops |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows["table2"]:
        if r["paper"]:
            lines.append(
                f"| {r['alpha']:g} | {r['omega']:g} | {r['source']} | | {_printed(r['mse'])} | "
                f"{_printed(r['latency_steps'])} | {r['latency_s']:.3f} | {_printed(r['saturation_pct'])} | "
                f"{_printed(r['energy_per_100_steps'])} | |"
            )
        else:
            lines.append(
                f"| {r['alpha']:g} | {r['omega']:g} | {r['source']} | {r['trials']} | {_fmt(r['mse'], 4)} | "
                f"{_fmt(r['latency_steps'], 2)} | {_fmt(r['latency_s'], 3)} | "
                f"{_fmt(r['saturation_pct'], 2)} | {_fmt(r['energy_per_100_steps'], 0)} | {r['drops']} |"
            )
    lines += [
        "",
        "## Table III: step goal 0 → 1 rad at step 50, 300 steps",
        "",
        "t_p and t_st in steps counted from the step onset (the paper seems to count t_p from step 0). "
        "t_st: stays within 5 % of the goal, over the settled trials. OS = (φ_peak − 1) × 100 %; "
        "e_ss = (mean φ of the last 20 steps − 1) × 100 %.",
        "",
        "| source | trials | t_p (steps) | t_st (steps) | OS (%) | e_ss (%) | settled | drops |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows["table3"]:
        if r["paper"]:
            lines.append(
                f"| {r['source']} | | {_printed(r['tp_steps'])} | {_printed(r['tst_steps'])} | "
                f"{_printed(r['overshoot_pct'])} | {_printed(r['ess_pct'])} | | |"
            )
        else:
            lines.append(
                f"| {r['source']} | {r['trials']} | {_fmt(r['tp_steps'], 1)} | {_fmt(r['tst_steps'], 1)} | "
                f"{_fmt(r['overshoot_pct'], 2)} | {_fmt(r['ess_pct'], 2)} | "
                f"{r['settled_fraction']:.2f} | {r['drops']} |"
            )
    lines += [
        "",
        "## Success rates (validation: 3 sequential goals held 100 steps; standard: one goal, 100 steps)",
        "",
        "| source | validation trials | @0.1 rad | @0.05 rad | drops | standard episodes | @0.1 rad | "
        "@0.05 rad | drops |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows["success"]:
        cells = [r["source"]]
        for p in ("validation", "standard"):
            v = r.get(p)
            cells += (
                [str(v["trials"]), f"{v['success_rate_0.1']:.2f}", f"{v['success_rate_0.05']:.2f}", str(v["drops"])]
                if v
                else ["n/a"] * 4
            )
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", rows["paper_note"], ""]
    info = []
    for name, res in results.items():
        m = res.get("machine", {})
        counts, paper_counts = res.get("trials") or {}, res.get("paper_trials") or {}
        used = ", ".join(
            f"{p} {n}"
            + (" per condition" if p == "sinusoid" else "")
            + (f" (paper {paper_counts[p]})" if paper_counts.get(p) not in (None, n) else "")
            for p, n in counts.items()
        )
        info.append(
            f"* {name}: trials {used}{' -- reduced counts' if res.get('reduced_trials') else ''}; "
            f"seed {res.get('seed')}, workers {res.get('workers')}, {res.get('wall_s')} s on "
            f"{m.get('cpu_count')} CPUs ({m.get('platform')}), {m.get('utc')}"
            + (f"; policy: {res['origin']}" if res.get("origin") else "")
        )
    if info:
        lines += ["Measured here:", "", *info, ""]
    return "\n".join(lines)


def write_tables(
    results_dir: str | os.PathLike[str] = RESULTS_DIR,
    policies: Sequence[str] | None = None,
    paper: str | os.PathLike[str] | PaperTables = PAPER_TABLES_JSON,
) -> Path:
    """Render the result JSONs in ``results_dir`` into ``tables.md`` (and ``tables.json``); returns the markdown path.

    ``paper``: the paper's numbers (a :class:`PaperTables`, or the JSON file to read them from; absent: no paper
    rows, and the tables say so).
    """
    d = Path(results_dir)
    results = load_results(d, policies)
    tables = paper if isinstance(paper, PaperTables) else load_paper_tables(paper)
    md = atomic_write(d / "tables.md", "# Tables II and III, measured here\n\n" + format_tables(results, tables))
    write_json({"policies": list(results), **table_rows(results, tables)}, d / "tables.json")
    return md


def seed_spread(results: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Mean, min and max across several policies' results (the seeds of one recipe, e.g. ``best``,
    ``best-seed2``, ``best-seed3``): validation and standard success at 0.1 rad and the four Table II MSE cells.
    Reports the spread, never one seed's number. Raises ``ValueError`` for fewer than two results."""
    if len(results) < 2:
        raise ValueError(f"a spread needs at least two seeds' results, got {len(results)}")
    values: dict[str, list[float]] = {}
    for res in results.values():
        prot = res.get("protocols", {})
        for p in ("validation", "standard"):
            if prot.get(p):
                values.setdefault(f"{p} success@0.1", []).append(float(prot[p]["success_rate_0.1"]))
        for c in (prot.get("sinusoid") or {}).get("conditions", []):
            mse = (c.get("mse") or {}).get("mean")
            if mse is not None:
                values.setdefault(f"Table II MSE ({c['alpha']:g}, {c['omega']:g})", []).append(float(mse))
    return {
        k: {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v)), "seeds": len(v)}
        for k, v in values.items()
    }


def seed_spread_markdown(results: Mapping[str, Mapping[str, Any]]) -> str:
    """:func:`seed_spread` as a markdown table, naming the policies it spans."""
    spread = seed_spread(results)
    lines = [
        f"Across {len(results)} seeds ({', '.join(results)}):",
        "",
        "| measure | mean | min | max | seeds |",
        "|---|---:|---:|---:|---:|",
    ]
    for k, v in spread.items():
        digits = 2 if "success" in k else 4
        lines.append(f"| {k} | {v['mean']:.{digits}f} | {v['min']:.{digits}f} | {v['max']:.{digits}f} | {v['seeds']} |")
    return "\n".join(lines)
