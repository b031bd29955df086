"""Picking a policy without touching the tables' seeds: rank a run's kept epochs, screen candidates against a gate.

* :func:`rank_policies` -- every candidate on the same selection set of validation or standard trials
  (seeds from :data:`~efold_lib.common.SELECTION_SEED`), ranked by success.
* :func:`screen_policies` -- short sinusoid and step runs (seeds from :data:`~efold_lib.common.SCREEN_SEED`)
  against a :class:`ScreenGate` declared before the run.

Both seed ranges are apart from training's validation and the test protocols, so a policy picked here is
still scored on unseen trials by the tables.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from efold_lib.common import SCREEN_SEED, SELECTION_SEED, json_safe
from efold_lib.evaluation.parallel import check_positive_int
from efold_lib.evaluation.protocols import run_protocol, sinusoid_protocol, step_protocol
from efold_lib.evaluation.trials import PolicySpec, policy_label

__all__ = [
    "RANK_PROTOCOLS",
    "RANK_TRIALS",
    "SCREEN_SEED",
    "SELECTION_SEED",
    "ScreenGate",
    "rank_policies",
    "screen_failures",
    "screen_policies",
    "shortlist",
]

RANK_PROTOCOLS: tuple[str, ...] = ("validation", "standard")
"""The protocols :func:`rank_policies` ranks on."""
RANK_TRIALS = 150
"""Trials of a ranking by default: three times training's 50-trial validation."""
SCREEN_SINUSOID_TRIALS = 10
"""Trials per sinusoid condition of a screen by default."""
SCREEN_STEP_TRIALS = 50
"""Step trials of a screen by default."""


def _trainer_metadata(policy: PolicySpec) -> dict[str, Any]:
    """What the trainer wrote about a policy (epoch, validation, ...): the sidecar's ``metadata``; ``{}`` if none."""
    from efold_lib.policies import load_policy

    pol = load_policy(policy) if isinstance(policy, (str, os.PathLike)) else policy
    meta = getattr(pol, "metadata", {}) or {}
    return meta.get("metadata", meta)  # a shipped policy: the sidecar, whose "metadata" the trainer wrote


def rank_policies(
    candidates: Sequence[PolicySpec],
    protocol: str = "validation",
    trials: int = RANK_TRIALS,
    seed: int = SELECTION_SEED,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Score every candidate on the same ``trials`` of ``protocol`` (``"validation"`` or ``"standard"``) and rank them.

    The use: pick a run's final policy among its kept epochs (``top/epoch_NNNN``, :attr:`TrainConfig.keep_top`) on a
    selection set larger than training's 50 trials and disjoint from the test seeds, instead of trusting the single
    highest training validation, which overstates the policy (the winner's curse). Ranked by success@0.1, then
    success@0.05, then fewer drops. Each row: ``{rank, policy, epoch, training_success_01, success_rate_0.1,
    success_rate_0.05, drops, trials}``; ``epoch`` and ``training_success_01`` come from the sidecar when present.
    """
    if protocol not in RANK_PROTOCOLS:
        raise ValueError(f"rank_policies ranks on validation or standard, got {protocol!r}")
    if not candidates:
        raise ValueError("no candidates to rank")
    rows = []
    for cand in candidates:
        meta = _trainer_metadata(cand)
        res = run_protocol(
            cand,
            protocol,
            trials=trials,
            seed=seed,
            workers=workers,
            engine=engine,
            ray_address=ray_address,
            progress=progress,
        )
        rows.append(
            {
                "policy": policy_label(cand),
                "epoch": meta.get("epoch"),
                "training_success_01": (meta.get("validation") or {}).get("success_01"),
                "success_rate_0.1": res["success_rate_0.1"],
                "success_rate_0.05": res["success_rate_0.05"],
                "drops": res["drops"],
                "trials": res["trials"],
                "protocol": protocol,
                "seed": int(seed),
            }
        )
    rows.sort(key=lambda r: (r["success_rate_0.1"], r["success_rate_0.05"], -r["drops"]), reverse=True)
    for i, r in enumerate(rows, 1):
        r["rank"] = i
    return rows


@dataclass
class ScreenGate:
    """What a candidate must show on the screen to qualify, on the screen's own seeds: the reproduction's targets
    (beat the reference's sinusoid MSE and latency, little saturation, a quick, clean step response, no drops)."""

    beat_reference_mse: bool = True
    """Sinusoid MSE below the reference policy's (measured in the same call, same seeds) in every condition."""
    beat_reference_latency: bool = True
    """Sinusoid |latency| below the reference policy's in every condition."""
    saturation_max_pct: float = 5.0
    """Sinusoid saturation (% of actuator-steps with |a| >= 0.99) at most this in every condition."""
    settle_max_steps: float = 15.0
    """Mean step settling time (steps from the onset) at most this."""
    overshoot_max_pct: float = 2.0
    """Mean |step overshoot| (%) at most this."""
    ess_max_pct: float = 1.0
    """Mean |steady-state error| (%) at most this."""
    max_drops: int = 0
    """Dropped blocks allowed over all screen trials (sinusoid and step)."""


def _screen_row(
    policy: PolicySpec, sinusoid_trials: int, step_trials: int, seed: int, workers: int, progress: bool
) -> dict[str, Any]:
    sin = sinusoid_protocol(policy, trials=sinusoid_trials, seed=seed, workers=workers, progress=progress)
    stp = step_protocol(policy, trials=step_trials, seed=seed, workers=workers, progress=progress)
    return {
        "policy": policy_label(policy),
        "sinusoid": [
            {
                "alpha": c.alpha,
                "omega": c.omega,
                "mse": c.mse["mean"],
                "latency_steps": c.latency_steps["mean"],
                "saturation_pct": c.saturation_pct["mean"],
                "drops": c.drops,
            }
            for c in sin.conditions
        ],
        "step": {
            "tst_steps": stp.tst_steps["mean"],
            "overshoot_pct": stp.overshoot_pct["mean"],
            "ess_pct": stp.ess_pct["mean"],
            "settled_fraction": stp.settled_fraction,
            "drops": stp.drops,
        },
    }


def screen_failures(row: dict[str, Any], ref: dict[str, Any] | None, gate: ScreenGate) -> list[str]:
    """The gate's conditions ``row`` misses, one short reason each (empty: it qualifies)."""
    out = []
    drops = sum(c["drops"] for c in row["sinusoid"]) + row["step"]["drops"]
    if drops > gate.max_drops:
        out.append(f"{drops} drops")
    for i, c in enumerate(row["sinusoid"]):
        cell = f"({c['alpha']:g}, {c['omega']:g})"
        if c["mse"] is None:
            out.append(f"no completed sinusoid trial at {cell}")
            continue
        if ref is not None:
            r = ref["sinusoid"][i]
            if gate.beat_reference_mse and r["mse"] is not None and not c["mse"] < r["mse"]:
                out.append(f"MSE {c['mse']:.4f} >= reference {r['mse']:.4f} at {cell}")
            if (
                gate.beat_reference_latency
                and r["latency_steps"] is not None
                and not abs(c["latency_steps"]) < abs(r["latency_steps"])
            ):
                out.append(f"|L| {abs(c['latency_steps']):.2f} >= reference {abs(r['latency_steps']):.2f} at {cell}")
        if c["saturation_pct"] > gate.saturation_max_pct:
            out.append(f"saturation {c['saturation_pct']:.2f} % > {gate.saturation_max_pct:g} % at {cell}")
    st = row["step"]
    if st["tst_steps"] is None or st["settled_fraction"] < 1.0:
        out.append(f"settled {st['settled_fraction']:.0%} of step trials")
    elif st["tst_steps"] > gate.settle_max_steps:
        out.append(f"t_st {st['tst_steps']:.1f} > {gate.settle_max_steps:g} steps")
    for name, key, limit in (
        ("|OS|", "overshoot_pct", gate.overshoot_max_pct),
        ("|e_ss|", "ess_pct", gate.ess_max_pct),
    ):
        value = math.nan if st[key] is None else abs(st[key])
        if not value <= limit:  # a missing value (no completed trial) fails too
            out.append(f"{name} {value:.2f} % > {limit:g} %")
    return out


def screen_policies(
    candidates: Sequence[PolicySpec],
    reference: PolicySpec | None = "efold-authors",
    sinusoid_trials: int = SCREEN_SINUSOID_TRIALS,
    step_trials: int = SCREEN_STEP_TRIALS,
    seed: int = SCREEN_SEED,
    gate: ScreenGate | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """A pre-declared gate for picking a policy: short sinusoid and step runs on seeds no table uses.

    Every candidate and the ``reference`` (``None``: no comparison) run ``sinusoid_trials`` trials per sinusoid
    condition and ``step_trials`` step trials from ``seed``; a candidate *passes* when it meets every limit of
    ``gate`` (:class:`ScreenGate`). The point is to fix the rule before looking: the tables' seeds
    (:data:`~efold_lib.common.TEST_SEED`) stay unseen, so the tables measure the pick rather than confirm it.
    Returns ``{"gate", "seed", "reference", "candidates": [{policy, epoch, sinusoid: [...], step: {...}, passed,
    failures}], "passed": [labels]}``.
    """
    if not candidates:
        raise ValueError("no candidates to screen")
    gate = ScreenGate() if gate is None else gate
    check_positive_int(sinusoid_trials, "sinusoid_trials")
    check_positive_int(step_trials, "step_trials")
    ref = None if reference is None else _screen_row(reference, sinusoid_trials, step_trials, seed, workers, progress)
    rows = []
    for cand in candidates:
        row = _screen_row(cand, sinusoid_trials, step_trials, seed, workers, progress)
        row["epoch"] = _trainer_metadata(cand).get("epoch")
        row["failures"] = screen_failures(row, ref, gate)
        row["passed"] = not row["failures"]
        rows.append(row)
    return json_safe(
        {
            "what": "screen: sinusoid and step trials on seeds no table uses, against a gate fixed before the run",
            "gate": asdict(gate),
            "seed": int(seed),
            "sinusoid_trials": int(sinusoid_trials),
            "step_trials": int(step_trials),
            "reference": ref,
            "candidates": rows,
            "passed": [r["policy"] for r in rows if r["passed"]],
        }
    )


def shortlist(screen: dict[str, Any], n: int = 4) -> list[str]:
    """The ``n`` candidates of a :func:`screen_policies` result to rank on selection trials: those that passed the
    gate, lowest mean sinusoid MSE first, then, if fewer than ``n`` passed, the failing ones in the same order.
    A candidate that dropped the block in a sinusoid trial (no MSE) comes last."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")

    def mean_mse(row: dict[str, Any]) -> float:
        vals = [c.get("mse") for c in row.get("sinusoid", [])]
        return float("inf") if not vals or any(v is None for v in vals) else float(sum(vals) / len(vals))

    rows = sorted(screen["candidates"], key=lambda r: (not r["passed"], mean_mse(r)))
    return [r["policy"] for r in rows[:n]]


def screen_markdown(screens: dict[str, dict[str, Any]]) -> str:
    """Screens of several runs (``{label: screen_policies result}``, e.g. one per seed) as one Markdown table: per
    candidate its epoch, the sinusoid latency L and MSE in each condition, the step settling time and the number of
    gate checks it failed; a first row per screen gives its reference. Candidates keep their screen's order."""
    if not screens:
        raise ValueError("no screens to tabulate")

    def cells(row: dict[str, Any], key: str, spec: str) -> str:
        return " / ".join("-" if c.get(key) is None else format(c[key], spec) for c in row.get("sinusoid", []))

    conds = None
    lines = []
    for label, screen in screens.items():
        rows = (
            [("reference " + str(screen["reference"]["policy"]), screen["reference"], "-")]
            if screen.get("reference")
            else []
        )
        rows += [(f"epoch {r.get('epoch')}", r, str(len(r.get("failures", [])))) for r in screen["candidates"]]
        for name, row, failed in rows:
            sin = row.get("sinusoid", [])
            conds = conds or " / ".join(f"({c['alpha']:g}, {c['omega']:g})" for c in sin)
            tst = row.get("step", {}).get("tst_steps")
            lines.append(
                f"| {label} | {name} | {cells(row, 'latency_steps', '+.2f')} | {cells(row, 'mse', '.4f')} | "
                f"{'-' if tst is None else f'{tst:.1f}'} | {failed} |"
            )
    head = [
        f"| run | policy | L (steps): {conds} | MSE (rad²), the same cells | step t_st (steps) | checks failed |",
        "|---|---|---|---|---:|---:|",
    ]
    return "\n".join(head + lines)
