"""Which seed of a recipe stands for its method in Tables II-IV: the **median** seed, never the best.

The rule (fixed before any paper run finished, and the same for every recipe):

1. A seed counts when its curve ``data/training/<recipe>-seed<S>.csv`` has reached the recipe's last epoch.
2. Each counted seed's *final validation* is success@0.1 rad on the curve's last validated row.
3. Sort the seeds by final validation (ties: the lower seed first) and take the one in the middle; with an even
   count, the lower of the two middle ones.
4. The policy is that seed's actor **at its last epoch** (not its best epoch), exported from the committed
   checkpoint ``data/checkpoints/<recipe>-seed<S>/checkpoint.pt``: the one file that resumes the run.

The reproduction's floor is 3 seeds per method. :func:`median_seed` refuses fewer unless asked
(``allow_fewer``); a choice from fewer seeds is marked ``provisional`` in the policy's sidecar and in every table
that reads it.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from pathlib import Path
from typing import Any

from efold_lib.common import check_name, replace_dir
from efold_lib.paths import POLICIES_DIR, TRAINING_DIR
from efold_lib.recipes import Recipe, load_recipe

MIN_SEEDS: int = 3
"""The seeds a method needs before its median is final (the reproduction's floor; the paper ran 5)."""

RULE: str = (
    "median seed by final validation success@0.1 rad over the recipe's finished seeds (ties: lower seed; even "
    "count: lower middle), its actor at the last epoch, exported from the committed checkpoint"
)


@dataclasses.dataclass(frozen=True)
class MedianChoice:
    """The outcome of :func:`median_seed`."""

    recipe: str
    seed: int
    """The chosen seed."""
    finals: dict[int, float]
    """Final validation success@0.1 rad of every finished seed."""
    unfinished: dict[int, int]
    """Seeds whose curve exists but stops before the recipe's last epoch: seed -> last epoch reached."""
    epochs: int
    """The recipe's last epoch."""

    @property
    def provisional(self) -> bool:
        """Fewer than :data:`MIN_SEEDS` seeds finished: the median may change when the others do."""
        return len(self.finals) < MIN_SEEDS

    @property
    def run(self) -> str:
        from efold_lib.training.names import run_name

        return run_name({"recipe": self.recipe, "seed": self.seed, "overrides": {}})

    def to_json(self) -> dict[str, Any]:
        return {
            "rule": RULE,
            "recipe": self.recipe,
            "seed": self.seed,
            "run": self.run,
            "epochs": self.epochs,
            "final_validation": {str(s): round(v, 4) for s, v in sorted(self.finals.items())},
            "unfinished_seeds": {str(s): e for s, e in sorted(self.unfinished.items())},
            "provisional": self.provisional,
            "min_seeds": MIN_SEEDS,
        }


def _last_validated(path: Path) -> tuple[int, dict[str, str] | None]:
    """(last epoch in the curve, its last validated row or ``None``)."""
    last_epoch, final = 0, None
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            last_epoch = max(last_epoch, int(float(row["epoch"])))
            if row.get("success_01", "") != "":
                final = row
    return last_epoch, final


def seed_finals(
    recipe: str | Recipe, directory: str | Path = TRAINING_DIR
) -> tuple[dict[int, float], dict[int, int], int]:
    """(finished seed -> final validation, unfinished seed -> last epoch, the recipe's last epoch).

    Raises :class:`efold_lib.recipes.RecipeError` (a ``ValueError``) for an unknown recipe."""
    rec = load_recipe(recipe) if isinstance(recipe, str) else recipe
    recipe = rec.name
    epochs = int(rec.settings["epochs"])
    finals: dict[int, float] = {}
    unfinished: dict[int, int] = {}
    pattern = re.compile(rf"^{re.escape(recipe)}-seed(\d+)\.csv$")
    for path in sorted(Path(directory).glob(f"{recipe}-seed*.csv")):
        m = pattern.match(path.name)
        if m is None:  # another recipe whose name starts with this one's, or a tagged variant
            continue
        seed = int(m.group(1))
        last, final = _last_validated(path)
        if last >= epochs and final is not None:
            finals[seed] = float(final["success_01"])
        else:
            unfinished[seed] = last
    return finals, unfinished, epochs


def median_seed(
    recipe: str | Recipe, directory: str | Path = TRAINING_DIR, allow_fewer: bool = False, min_seeds: int = MIN_SEEDS
) -> MedianChoice:
    """Apply the module's rule to ``recipe``'s curves in ``directory``.

    Raises ``ValueError`` when no seed has finished, or fewer than ``min_seeds`` have and ``allow_fewer`` is off."""
    finals, unfinished, epochs = seed_finals(recipe, directory)
    name = recipe if isinstance(recipe, str) else recipe.name
    if not finals:
        raise ValueError(f"no seed of {name} has reached its epoch {epochs} (curves in {directory})")
    if len(finals) < min_seeds and not allow_fewer:
        raise ValueError(
            f"{len(finals)} of the {min_seeds} seeds of {name} have finished ({sorted(finals)}); "
            "allow fewer (--allow-fewer) for a provisional choice"
        )
    ranked = sorted(finals, key=lambda s: (finals[s], s))
    seed = ranked[(len(ranked) - 1) // 2]
    return MedianChoice(name, seed, finals, unfinished, epochs)


def ship_median(
    recipe: str | Recipe,
    name: str,
    training: str | Path = TRAINING_DIR,
    checkpoints: str | Path | None = None,
    policies: str | Path = POLICIES_DIR,
    allow_fewer: bool = False,
) -> tuple[Path, MedianChoice]:
    """Choose ``recipe``'s median seed and write its last-epoch actor to ``<policies>/<name>/``
    (:func:`efold_lib.common.replace_dir`). The sidecar holds the training metadata plus ``selection``
    (:meth:`MedianChoice.to_json`)."""
    from efold_lib.policies import save_policy
    from efold_lib.staged import CHECKPOINTS_DIR
    from efold_lib.training.checkpoints import policy_from_checkpoint
    from efold_lib.training.config import TrainConfig
    from efold_lib.training.loop import sidecar_meta

    check_name(name, "policy name")
    choice = median_seed(recipe, training, allow_fewer=allow_fewer)
    ckpt = Path(checkpoints or CHECKPOINTS_DIR) / choice.run / "checkpoint.pt"
    if not ckpt.exists():
        raise FileNotFoundError(f"{ckpt} not found: the median seed's checkpoint is not committed")
    policy, state = policy_from_checkpoint(ckpt)
    if int(state["epoch"]) != choice.epochs:
        raise ValueError(f"{ckpt} is at epoch {state['epoch']}, not the recipe's last epoch {choice.epochs}")
    cfg = TrainConfig.from_json(json.loads((ckpt.parent / "config.json").read_text()))
    _, row = _last_validated(Path(training) / f"{choice.run}.csv")
    meta = sidecar_meta(cfg, state, {k: float(v) if _is_number(v) else v for k, v in (row or {}).items()})
    meta["selection"] = choice.to_json()
    meta["name"] = name
    meta["ship_command"] = f"python -m efold_lib ship-median --recipe {choice.recipe} --name {name}" + (
        " --allow-fewer" if choice.provisional else ""
    )  # after `command` has trained every seed
    return replace_dir(Path(policies) / name, lambda tmp: save_policy(policy, tmp, meta)), choice


def _is_number(v: str) -> bool:
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return True
