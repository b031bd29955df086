"""Training recipes as files: one TOML file per recipe in this folder, as rl-baselines3-zoo keeps its hyperparameters.

A recipe file has a ``description``, a ``[settings]`` table that states every field of
:class:`efold_lib.train.TrainConfig` (except ``seed`` and ``recipe``, which a run gets from its command), each with
a comment saying why, and optional ``[[stage]]`` tables: ``from_epoch = N`` plus the settings that change from
epoch ``N`` on (a schedule by epoch, e.g. the learning rate 1e-3 -> 3e-4 -> 1e-4).

``python -m efold_lib train --recipe NAME --seed S`` trains it; ``train --list-recipes`` lists them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

RECIPES_DIR = Path(__file__).resolve().parent
NOT_IN_RECIPES = ("seed", "recipe", "overrides")
"""TrainConfig fields a recipe file does not set: the seed comes from the command, the other two are bookkeeping."""


class RecipeError(ValueError):
    """A recipe file is missing, unreadable, incomplete or names an unknown setting."""


@dataclass(frozen=True)
class Stage:
    from_epoch: int
    settings: dict[str, Any]


@dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    settings: dict[str, Any]
    stages: tuple[Stage, ...] = field(default=())
    path: Path | None = None

    def settings_at(self, epoch: int) -> dict[str, Any]:
        """The settings in force while training epoch ``epoch`` (1-based)."""
        out = dict(self.settings)
        for st in self.stages:
            if epoch >= st.from_epoch:
                out.update(st.settings)
        return out

    def boundaries(self) -> list[int]:
        """The last epoch of each stage, in order (the final one is ``epochs``)."""
        ends = [st.from_epoch - 1 for st in self.stages]
        return [e for e in ends if e >= 1] + [int(self.settings["epochs"])]


def _fields() -> dict[str, dataclasses.Field]:
    from efold_lib.train import TrainConfig

    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def available() -> list[str]:
    """The recipe names in this folder, sorted."""
    return sorted(p.stem for p in RECIPES_DIR.glob("*.toml"))


def load_recipe(name_or_path: str | Path) -> Recipe:
    """Read and check one recipe (a name in this folder, or a path to a ``.toml`` file).

    Raises :class:`RecipeError` when the file is missing or not TOML, when ``[settings]`` leaves out a field or names
    an unknown one, or when a stage is out of order or names an unknown setting."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = RECIPES_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise RecipeError(f"no recipe {str(name_or_path)!r}; available: {', '.join(available())}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RecipeError(f"recipe {path}: not readable TOML ({exc})") from None
    known = {n for n in _fields() if n not in NOT_IN_RECIPES}
    settings = data.get("settings")
    if not isinstance(settings, dict):
        raise RecipeError(f"recipe {path}: no [settings] table")
    unknown = sorted(set(settings) - known)
    missing = sorted(known - set(settings))
    if unknown or missing:
        raise RecipeError(
            f"recipe {path}: "
            + "; ".join(
                part
                for part in (
                    f"unknown settings {unknown}" if unknown else "",
                    f"settings left out {missing}" if missing else "",
                )
                if part
            )
        )
    stages, last = [], 1
    for i, raw in enumerate(data.get("stage", [])):
        raw = dict(raw)
        start = raw.pop("from_epoch", None)
        if not isinstance(start, int) or isinstance(start, bool) or start <= last:
            raise RecipeError(f"recipe {path}: stage {i + 1} needs from_epoch, an integer after {last}")
        bad = sorted(set(raw) - known - {"epochs"}) + (["epochs"] if "epochs" in raw else [])
        if bad or not raw:
            raise RecipeError(f"recipe {path}: stage {i + 1} " + (f"names {bad}" if bad else "changes nothing"))
        if start > int(settings["epochs"]):
            raise RecipeError(f"recipe {path}: stage {i + 1} starts after the last epoch ({settings['epochs']})")
        stages.append(Stage(start, raw))
        last = start
    recipe = Recipe(path.stem, str(data.get("description", "")), settings, tuple(stages), path)
    for epoch in [1] + [s.from_epoch for s in stages]:
        config(recipe, seed=0, epoch=epoch).validate()  # every stage is a valid config
    return recipe


def config(recipe: Recipe, seed: int, epoch: int = 1, overrides: dict[str, Any] | None = None) -> Any:
    """The :class:`~efold_lib.train.TrainConfig` of ``recipe`` for ``seed`` at ``epoch``, with ``overrides`` (field
    -> value, e.g. from the command line) applied over every stage and recorded in ``config.overrides``."""
    from efold_lib.train import TrainConfig

    kw = recipe.settings_at(epoch)
    overrides = dict(overrides or {})
    kw.update(overrides)
    if "hidden" in kw:
        kw["hidden"] = tuple(kw["hidden"])
    return TrainConfig(**kw, seed=int(seed), recipe=recipe.name, overrides=overrides)


def describe() -> str:
    """One line per recipe: name, epochs, stages and its description (``train --list-recipes``)."""
    lines = []
    for name in available():
        r = load_recipe(name)
        stages = ", ".join(f"{s.from_epoch}: " + " ".join(f"{k}={v}" for k, v in s.settings.items()) for s in r.stages)
        lines.append(
            f"{name}: {r.settings['epochs']} epochs, reward {r.settings['reward']}"
            + (f"; from epoch {stages}" if stages else "")
            + f" -- {r.description}"
        )
    return "\n".join(lines)
