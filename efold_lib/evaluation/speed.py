"""How fast a policy can turn the block: large steps, and the block's own angular speed while it turns.

The goal jumps by ``amplitude`` rad at step ``onset`` and is held; the block's z angle is recorded each control
step (0.04 s). A trial's *sustained* speed is the mean of its 10 fastest steps (rad/step), its *peak* the fastest
one; the 5 % settling step is the first step after which the error stays within 5 % of the amplitude. This is the
speed that training goals of an anticipating policy may ask for: goals faster than the hand can turn the block
teach nothing but lag.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from efold_lib.common import DT, SPEED_SEED
from efold_lib.evaluation.rollouts import rollout
from efold_lib.evaluation.trials import resolve_policy
from efold_lib.goals import GivenRate, Step

FASTEST: int = 10
"""Steps averaged for a trial's sustained speed."""

STEP_RATES: tuple[str, ...] = ("difference", "zero")
"""How a step's goal rate reaches a policy with ``goal_rate``: ``difference``, the env's causal estimate (the jump
reads ``amplitude / 0.04 s`` for one step); ``zero``, measured as a gyro on a block at rest before and after it
(:class:`efold_lib.goal_trajectories.GivenRate`). Policies without the rate input see the same either way."""


def turn_speed(angle: np.ndarray, onset: int, amplitude: float, fastest: int = FASTEST) -> dict[str, Any]:
    """Sustained and peak speed (rad/step, in the step's direction) and the 5 % settling step of one trial's block
    angle record ``angle`` (rad, continuous, one value per step) for a step of ``amplitude`` rad at ``onset``."""
    if not np.isfinite(amplitude) or amplitude == 0:
        raise ValueError(f"amplitude must be a finite non-zero angle in rad, got {amplitude!r}")
    a = np.asarray(angle, dtype=float)
    if a.ndim != 1 or a.size <= onset + fastest or not np.all(np.isfinite(a)):
        raise ValueError("angle must be a finite 1-d record longer than onset + fastest steps")
    v = np.diff(a[onset:]) * np.sign(amplitude)  # towards the goal is positive
    top = np.sort(v)[-fastest:]
    err = np.abs(a - amplitude)  # the goal is the absolute angle `amplitude`; the block starts at 0 rad
    band = 0.05 * abs(amplitude)
    outside = np.nonzero(err[onset:] > band)[0]
    if outside.size == 0:
        settle: int | None = 0
    elif outside[-1] + 1 < err.size - onset:
        settle = int(outside[-1] + 1)
    else:
        settle = None  # still outside the band at the end of the record
    return {
        "sustained_rad_per_step": float(top.mean()),
        "peak_rad_per_step": float(top[-1]),
        "settling_steps": settle,
        **step_phases(a, onset, amplitude),
    }


def step_phases(angle: np.ndarray, onset: int, amplitude: float) -> dict[str, Any]:
    """Where a step's settling time goes, in steps from the onset, for a finite block angle record ``angle`` (rad)
    and a step of ``amplitude`` rad at ``onset`` from a block at 0 rad:

    ========================  ======================================================================================
    ``start_steps``           the first step at which the block has turned 5 % of the amplitude towards the goal
                              (the reaction), ``None`` if it never does
    ``reach_steps``           the first step inside the 5 % band around the goal (the end of the approach), ``None``
                              if it never gets there
    ``overshoot_pct``         the largest excursion past the goal, in % of the amplitude (0 without one)
    ========================  ======================================================================================

    With the settling step of :func:`turn_speed`, ``settling - reach`` is the stop: the steps from first reaching
    the band to staying in it."""
    a = np.asarray(angle, dtype=float)[onset:]
    toward = (a - a[0]) * np.sign(amplitude)
    band = 0.05 * abs(amplitude)
    started = np.nonzero(toward >= band)[0]
    reached = np.nonzero(np.abs(a - amplitude) <= band)[0]
    past = float(np.max((a - amplitude) * np.sign(amplitude)))
    return {
        "start_steps": int(started[0]) if started.size else None,
        "reach_steps": int(reached[0]) if reached.size else None,
        "overshoot_pct": 100.0 * max(past, 0.0) / abs(amplitude),
    }


def block_speed(
    policy: Any,
    amplitudes: tuple[float, ...] = (2.0, 3.0),
    trials: int = 10,
    steps: int = 180,
    onset: int = 10,
    seed: int = SPEED_SEED,
    step_rate: str = "difference",
) -> dict[str, Any]:
    """:func:`turn_speed` over ``trials`` seeded trials per amplitude (trial ``i`` uses ``seed + i``, from a block at
    0 rad), the step's rate given as ``step_rate`` (:data:`STEP_RATES`). Returns per amplitude the trials and their
    summary: mean sustained and peak speed (rad/step and rad/s), the largest sustained speed, the settled trials and
    their mean settling steps, whether every trial settled and then the worst one's settling step (else ``None``),
    the drops, and the settled trials' mean :func:`step_phases` (``start_steps_mean``, ``reach_steps_mean``,
    ``overshoot_pct_mean``) and stop (``stop_steps_mean``, settling minus reach; all ``None`` when none settled)."""
    if trials < 1 or steps <= onset + FASTEST:
        raise ValueError(f"need trials >= 1 and steps > onset + {FASTEST}, got {trials}, {steps}")
    if step_rate not in STEP_RATES:
        raise ValueError(f"step_rate must be one of {', '.join(STEP_RATES)}, got {step_rate!r}")
    pol = resolve_policy(policy)
    out: dict[str, Any] = {
        "seed": int(seed),
        "trials": int(trials),
        "steps": int(steps),
        "onset": int(onset),
        "dt_s": DT,
        "step_rate": step_rate,
        "amplitudes": {},
    }
    for amp in amplitudes:
        rows = []
        goal = Step(onset, float(amp)) if step_rate == "difference" else GivenRate(Step(onset, float(amp)), 0.0)
        for i in range(trials):
            r = rollout(pol, goal, steps, reward="sparse", seed=int(seed) + i, initial_angle=0.0)
            row = {"seed": int(seed) + i, "dropped": r.dropped or r.diverged or r.steps < steps}
            if not row["dropped"]:
                row.update(turn_speed(r.angle, onset, float(amp)))
            rows.append(row)
        ok = [x for x in rows if not x["dropped"]]
        settled = [x["settling_steps"] for x in ok if x["settling_steps"] is not None]
        all_settled = len(settled) == len(rows)  # a dropped block has not settled
        sus = np.array([x["sustained_rad_per_step"] for x in ok]) if ok else np.array([np.nan])
        peak = np.array([x["peak_rad_per_step"] for x in ok]) if ok else np.array([np.nan])
        done = [x for x in ok if x["settling_steps"] is not None]
        phases = {
            f"{k}_mean": float(np.mean([x[k] for x in done])) if done else None
            for k in ("start_steps", "reach_steps", "overshoot_pct")
        }
        phases["stop_steps_mean"] = (
            float(np.mean([x["settling_steps"] - x["reach_steps"] for x in done])) if done else None
        )
        out["amplitudes"][f"{amp:g}"] = {
            **phases,  # over the settled trials: the reaction, the approach's end, the stop, the overshoot
            "sustained_rad_per_step_mean": float(sus.mean()),
            "sustained_rad_per_step_max": float(sus.max()),
            "peak_rad_per_step_mean": float(peak.mean()),
            "sustained_rad_per_s_mean": float(sus.mean() / DT),
            "settled": len(settled),
            "settling_steps_mean": float(np.mean(settled)) if settled else None,
            "all_settled": all_settled,
            "settling_steps_max": max(settled) if all_settled else None,
            "drops": len(rows) - len(ok),
            "rows": rows,
        }
    return out


def large_step_screen(
    specs: dict[str, Any], trials: int = 10, seed: int = SPEED_SEED, step_rate: str = "difference"
) -> dict[str, Any]:
    """:func:`block_speed` (2 and 3 rad) for each policy of ``specs`` (label -> policy name, path or policy), on the
    same seeded trials, the steps' rate given as ``step_rate``. A JSON-ready dict; the labels keep their order."""
    if not specs:
        raise ValueError("large_step_screen needs at least one policy")
    out: dict[str, Any] = {"trials": int(trials), "seed": int(seed), "dt_s": DT, "step_rate": step_rate, "policies": {}}
    for label, spec in specs.items():
        res = block_speed(spec, trials=trials, seed=seed, step_rate=step_rate)
        out["record_steps"] = res["steps"] - res["onset"]
        out["policies"][label] = res["amplitudes"]
    return out


def censored_settling(screen: dict[str, Any], label: str) -> float:
    """The mean 5 % settling step over every trial of both amplitudes of ``label`` in a :func:`large_step_screen`,
    a trial that never settles (or drops the block) counted as the record's length after the onset (170 steps):
    one number per policy that a stall cannot leave out."""
    cap = screen.get("record_steps", 170)
    vals = [
        cap if r.get("settling_steps") is None else r["settling_steps"]
        for amp in screen["policies"][label].values()
        for r in amp["rows"]
    ]
    return float(np.mean(vals))


def kept_epoch_labels(labels: Any, run: str, first: int, last: int) -> dict[int, str]:
    """``epoch -> label`` for the labels ``"<run> epoch N"`` (``--kept`` folders) with ``first <= N <= last``, in
    epoch order; raises ``ValueError`` when there is none (a label with a suffix, such as ``"(checkpoint)"``, is not
    a kept epoch)."""
    epochs = {
        int(label.rsplit(" epoch ", 1)[1]): label
        for label in labels
        if label.startswith(f"{run} epoch ") and label.rsplit(" epoch ", 1)[1].isdigit()
    }
    span = {e: epochs[e] for e in sorted(epochs) if first <= e <= last}
    if not span:
        raise ValueError(f"no kept epoch of {run} in {first}-{last} in this screen")
    return span


def censored_settling_window(screen: dict[str, Any], run: str, first: int, last: int) -> dict[str, Any]:
    """:func:`censored_settling` averaged over the kept epochs ``first..last`` (both included) of ``run`` in a
    :func:`large_step_screen` of ``--kept`` folders (labels ``"<run> epoch N"``): the mean, and the epochs it spans.
    The number the large-step A/Bs of ``docs/experiments.md`` compare."""
    span = kept_epoch_labels(screen["policies"], run, first, last)
    return {"mean": float(np.mean([censored_settling(screen, label) for label in span.values()])), "epochs": list(span)}


def large_step_markdown(screen: dict[str, Any]) -> str:
    """One row per policy of :func:`large_step_screen`: per amplitude the settled trials, the mean and worst 5 %
    settling (steps; '-' when some trial did not settle) and the mean sustained speed (rad/s)."""
    amps = ("2", "3")
    head = "| policy | " + " | ".join(f"{a} rad: settled / mean / worst t_st / rad/s" for a in amps)
    head += f" | both, unsettled = {screen.get('record_steps', 170)} |"
    lines = [head, "|---|" + "---|" * len(amps) + "---:|"]
    for label, res in screen["policies"].items():
        cells = []
        for a in amps:
            r = res[a]
            n = len(r["rows"])
            mean = "-" if r["settling_steps_mean"] is None else f"{r['settling_steps_mean']:.1f}"
            worst = "-" if r["settling_steps_max"] is None else str(r["settling_steps_max"])
            drops = f" ({r['drops']} drops)" if r["drops"] else ""
            cells.append(f"{r['settled']}/{n} / {mean} / {worst} / {r['sustained_rad_per_s_mean']:.2f}{drops}")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {censored_settling(screen, label):.1f} |")
    return "\n".join(lines) + "\n"


def large_step_phase_markdown(screen: dict[str, Any]) -> str:
    """Where :func:`large_step_screen`'s settling time goes (:func:`step_phases`), one row per policy: per amplitude
    the settled trials' mean reaction (``start``), first entry into the band (``reach``), stop (settling minus
    reach) and overshoot (% of the amplitude); '-' where no trial settled."""
    amps = ("2", "3")
    head = "| policy | " + " | ".join(f"{a} rad: start / reach / stop / overshoot %" for a in amps) + " |"
    lines = [head, "|---|" + "---|" * len(amps)]
    for label, res in screen["policies"].items():
        cells = []
        for a in amps:
            r = res[a]
            keys = ("start_steps_mean", "reach_steps_mean", "stop_steps_mean", "overshoot_pct_mean")
            cells.append(" / ".join("-" if r.get(k) is None else f"{r[k]:.1f}" for k in keys))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
