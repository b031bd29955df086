"""Which epoch of a run ships: the selection rule, applied to the run's committed snapshot in one command.

The rule (the one every shipped run policy here was picked by; ``docs/training.md``):

1. **Candidates**: every kept epoch of the snapshot, ``data/checkpoints/<run>/top/epoch_NNNN`` (the run's best
   epochs by training validation, :attr:`TrainConfig.keep_top`), and the run's last epoch, exported from the
   snapshot's ``checkpoint.pt`` (a kept epoch may be the last; it then counts once).
2. **Screen** each against a reference policy on sinusoid and step trials whose seeds no table uses
   (:func:`efold_lib.evaluate.screen_policies`; the reference is the policy to beat).
3. **Shortlist** 4: those that pass, lowest mean sinusoid MSE first, filled up with the failing ones in the same
   order (:func:`efold_lib.evaluation.selection.shortlist`).
4. **Rank** the shortlist on 150 selection validation trials (:func:`efold_lib.evaluate.rank_policies`, seeds
   disjoint from training's validation and from the tables'); rank 1 ships.

Everything reads the committed snapshot, so anyone with the repo gets the same candidates, the same trials and the
same pick. The screen and the ranking are written to ``data/results/selection/`` and the pick's sidecar records
them with the one command that redoes the choice (``ship_command``) beside the one that retrains the run
(``command``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from efold_lib.common import check_name, replace_dir, write_json
from efold_lib.paths import POLICIES_DIR, RESULTS_DIR

RULE: str = (
    "screen the snapshot's kept epochs and its last epoch against the reference on sinusoid and step trials; "
    "shortlist the 4 that pass with the lowest mean sinusoid MSE (filled up with failing ones); rank them on 150 "
    "selection validation trials; ship rank 1"
)
SHORTLIST: int = 4
"""Candidates ranked on selection trials."""


@dataclasses.dataclass(frozen=True)
class Selection:
    """The outcome of :func:`select_run`."""

    run: str
    reference: str | None
    candidates: list[str]
    """Every screened candidate's label: the kept epochs' folders, and the checkpoint's last epoch."""
    passed: list[str]
    shortlist: list[str]
    ranking: list[dict[str, Any]]
    """:func:`efold_lib.evaluate.rank_policies` rows, rank 1 first."""

    @property
    def pick(self) -> str:
        return str(self.ranking[0]["policy"])

    @property
    def pick_epoch(self) -> int | None:
        e = self.ranking[0].get("epoch")
        return None if e is None else int(e)

    def to_json(self) -> dict[str, Any]:
        return {
            "rule": RULE,
            "run": self.run,
            "reference": self.reference,
            "candidates": self.candidates,
            "passed": self.passed,
            "shortlist": self.shortlist,
            "pick": self.pick,
            "pick_epoch": self.pick_epoch,
            "ranking": [
                {k: r.get(k) for k in ("rank", "policy", "epoch", "success_rate_0.1", "success_rate_0.05", "drops")}
                for r in self.ranking
            ],
        }


def _snapshot(run: str, checkpoints: Path | None) -> Path:
    from efold_lib.staged import CHECKPOINTS_DIR

    check_name(run, "run name")
    snap = Path(checkpoints or CHECKPOINTS_DIR) / run
    if not (snap / "checkpoint.pt").exists():
        raise FileNotFoundError(f"{snap / 'checkpoint.pt'} not found: snapshot the run first (snapshot_run)")
    return snap


def _label(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run_candidates(run: str, checkpoints: str | Path | None = None) -> list[Any]:
    """The rule's candidates for ``run`` (step 1 of the module's rule) as loaded policies, each named by where it
    comes from (``name``) and carrying its training metadata (``metadata``)."""
    from efold_lib.policies import load_policy_dir
    from efold_lib.training.checkpoints import policy_from_checkpoint
    from efold_lib.training.config import TrainConfig
    from efold_lib.training.loop import sidecar_meta

    snap = _snapshot(run, Path(checkpoints) if checkpoints else None)
    out: list[Any] = []
    epochs: set[int] = set()
    for d in sorted((snap / "top").glob("epoch_*")):
        pol = load_policy_dir(d, backend="numpy")
        pol.name = _label(d)
        out.append(pol)
        epochs.add(int(d.name.split("_")[-1]))
    last, state = policy_from_checkpoint(snap / "checkpoint.pt")
    if int(state["epoch"]) not in epochs:
        cfg = TrainConfig.from_json(json.loads((snap / "config.json").read_text()))
        last.name = f"{_label(snap / 'checkpoint.pt')} (epoch {state['epoch']})"
        last.metadata = {"metadata": sidecar_meta(cfg, state, {})}
        out.append(last)
    return out


def select_run(
    run: str,
    reference: str | None = "efold-authors",
    checkpoints: str | Path | None = None,
    n: int = SHORTLIST,
    trials: int | None = None,
    sinusoid_trials: int | None = None,
    step_trials: int | None = None,
    progress: bool = False,
) -> tuple[Selection, dict[str, Any], list[Any]]:
    """Apply the module's rule to ``run``'s snapshot: (the selection, the screen's result, the candidates).
    ``trials``, ``sinusoid_trials`` and ``step_trials`` (``None``: the rule's 150, 10 and 50) size the ranking and
    the screen."""
    from efold_lib.evaluation.selection import (
        RANK_TRIALS,
        SCREEN_SINUSOID_TRIALS,
        SCREEN_STEP_TRIALS,
        rank_policies,
        screen_policies,
        shortlist,
    )

    cands = run_candidates(run, checkpoints)
    screen = screen_policies(
        cands,
        reference=reference,
        sinusoid_trials=sinusoid_trials or SCREEN_SINUSOID_TRIALS,
        step_trials=step_trials or SCREEN_STEP_TRIALS,
        progress=progress,
    )
    short = shortlist(screen, n)
    by_name = {c.name: c for c in cands}
    ranking = rank_policies([by_name[s] for s in short], trials=trials or RANK_TRIALS, progress=progress)
    sel = Selection(
        run=run,
        reference=reference,
        candidates=[c.name for c in cands],
        passed=list(screen["passed"]),
        shortlist=short,
        ranking=ranking,
    )
    return sel, screen, cands


def ship_selected(
    run: str,
    name: str,
    reference: str | None = "efold-authors",
    checkpoints: str | Path | None = None,
    policies: str | Path = POLICIES_DIR,
    results: str | Path = RESULTS_DIR / "selection",
    trials: int | None = None,
    sinusoid_trials: int | None = None,
    step_trials: int | None = None,
    progress: bool = False,
) -> tuple[Path, Selection]:
    """:func:`select_run`, then write rank 1 to ``<policies>/<name>/`` (:func:`efold_lib.common.replace_dir`) and
    the screen and ranking to ``<results>/screen_<name>.json`` and ``rank_<name>.json``. The sidecar keeps the
    pick's training metadata and adds ``selection`` (:meth:`Selection.to_json`), ``name`` and ``ship_command``."""
    from efold_lib.common import machine_info
    from efold_lib.policies import save_policy

    check_name(name, "policy name")
    sel, screen, cands = select_run(
        run,
        reference,
        checkpoints,
        trials=trials,
        sinusoid_trials=sinusoid_trials,
        step_trials=step_trials,
        progress=progress,
    )
    results = Path(results)
    write_json({**screen, "machine": machine_info()}, results / f"screen_{name}.json")
    write_json({"ranking": sel.ranking, "machine": machine_info()}, results / f"rank_{name}.json")
    pick = next(c for c in cands if c.name == sel.pick)
    meta = dict((pick.metadata or {}).get("metadata") or {})
    meta["selection"] = sel.to_json()
    meta["name"] = name
    src = f"top/epoch_{sel.pick_epoch:04d}" if Path(sel.pick).parent.name == "top" else "checkpoint.pt"
    meta["checkpoint"] = (
        f"data/checkpoints/{run}/{src} (the policy exported at epoch {sel.pick_epoch}); the run resumes from "
        f"data/checkpoints/{run}/checkpoint.pt, its last epoch"
    )
    ref = "none" if reference is None else reference
    meta["ship_command"] = f"python -m efold_lib ship-selected --run {run} --name {name} --reference {ref}"
    for flag, v in (("--trials", trials), ("--sinusoid-trials", sinusoid_trials), ("--step-trials", step_trials)):
        if v:
            meta["ship_command"] += f" {flag} {int(v)}"
    return replace_dir(Path(policies) / name, lambda tmp: save_policy(pick, tmp, meta)), sel
