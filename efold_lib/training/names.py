"""One name per run: its folder, checkpoint folder, curve and policy (:func:`run_name`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from efold_lib.training.config import TrainConfig

OPERATIONAL: tuple[str, ...] = ("epochs", "threads", "compile", "async_validation", "keep_top", "keep_buffer")
"""Settings that change how a run is carried out, not what it learns: overriding them does not rename the run."""


def renaming_overrides(overrides: dict[str, Any]) -> list[str]:
    """The overridden settings that change what a run learns, so that :func:`run_name` names them (sorted)."""
    return sorted(k for k in overrides if k not in OPERATIONAL)


def run_name(cfg: TrainConfig | dict[str, Any]) -> str:
    """The one name of a run: its folder under ``runs/``, its checkpoint folder under ``data/checkpoints/``, its
    curve ``data/training/<name>.csv`` and the default name of its shipped policy.

    A recipe run is ``<recipe>-seed<S>``; command-line overrides of settings that change learning are named in it
    (``paper-sparse-precisionbf16-seed0``). A run from before recipes keeps its old names (``<algo>-<reward>-seed<S>``
    for the folder, :func:`curve_name` for the curve)."""
    d = cfg.to_json() if isinstance(cfg, TrainConfig) else cfg
    if not d.get("recipe"):
        return f"{d['algo']}-{d['reward']}-seed{d['seed']}"
    overrides = d.get("overrides", {})
    tail = "".join(f"-{k.replace('_', '')}{_name_value(overrides[k])}" for k in renaming_overrides(overrides))
    return f"{d['recipe']}{tail}-seed{d['seed']}"


def _name_value(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(map(str, v))
    if isinstance(v, str) and ("/" in v or v.endswith(".npz")):  # a file (a state bank): its stem, a name still
        return Path(v).stem
    return str(v)


def curve_file_name(cfg: TrainConfig | dict[str, Any]) -> str:
    """The curve's file stem in ``data/training/``: :func:`run_name` for a recipe run, :func:`curve_name` before."""
    d = cfg.to_json() if isinstance(cfg, TrainConfig) else cfg
    return run_name(d) if d.get("recipe") else curve_name(d)


def curve_name(cfg: dict[str, Any]) -> str:
    """The name of a run's curve in ``data/training/``: ``<algo>_<reward>_seed<S>``, plus ``_upstream_goals`` when it
    trained on upstream's held goals instead of the human-like ones, and ``_recipe_clip`` for a dense run with the
    recipe's critic clip (the first dense runs clipped to the dense reward's range; for sparse the two agree), and
    ``_lr<rate>`` when the learning rate is not the recipe's (``_lr3e-04``: a run, or a fork of one, at 3e-4), and
    ``_bs<N>`` when the minibatch is not the recipe's 256, and ``_al2<w>`` when the actor's action penalty is not 1,
    and ``_dscale<k>`` / ``_dbonus<r_b>`` for a dense run whose reward is not ``-d + 1``
    (``_dscale0.318_dbonus0``: ``-d/pi``, no bonus), and ``_her_gstats`` when the goal normaliser takes in HER's
    relabelled goals (:attr:`TrainConfig.goal_stats`; the runs before it did not), and
    ``_dropfail`` when a dropped block scores as a failure for every goal (:attr:`TrainConfig.drop_fails`), and
    ``_thr<theta>`` for a sparse run whose reward threshold is not 0.1 rad (``_thr0.05``), and ``_mixed_goals<F>``
    when only a fraction F of the episodes get human-like goals (:attr:`TrainConfig.human_fraction`), and
    ``_vmax<v>`` when those goals move faster or slower than the default 2 rad/s
    (:attr:`TrainConfig.human_max_speed`)."""
    tail = "" if cfg.get("human_goals", True) else "_upstream_goals"
    frac = float(cfg.get("human_fraction", 1.0))
    if cfg.get("human_goals", True) and frac < 1.0:
        tail += f"_mixed_goals{frac:g}"
    vmax = float(cfg.get("human_max_speed", TrainConfig.human_max_speed))
    if cfg.get("human_goals", True) and vmax != TrainConfig.human_max_speed:
        tail += f"_vmax{vmax:g}"
    if cfg["reward"] == "dense" and cfg.get("target_clip", "reward_range") == "recipe":
        tail += "_recipe_clip"
    lr = float(cfg.get("learning_rate", TrainConfig.learning_rate))
    if lr != TrainConfig.learning_rate:
        tail += f"_lr{lr:.0e}"
    batch = int(cfg.get("batch_size", TrainConfig.batch_size))
    if batch != TrainConfig.batch_size:
        tail += f"_bs{batch}"
    l2 = float(cfg.get("action_l2", TrainConfig.action_l2))
    if l2 != TrainConfig.action_l2:
        tail += f"_al2{l2:g}"
    if cfg["reward"] == "dense":
        scale = float(cfg.get("dense_scale", TrainConfig.dense_scale))
        bonus = float(cfg.get("dense_bonus", TrainConfig.dense_bonus))
        if scale != TrainConfig.dense_scale:
            tail += f"_dscale{scale:.3g}"
        if bonus != TrainConfig.dense_bonus:
            tail += f"_dbonus{bonus:g}"
    if cfg.get("goal_stats", "desired") == "her":
        tail += "_her_gstats"
    if cfg.get("drop_fails", False):
        tail += "_dropfail"
    thr = float(cfg.get("sparse_threshold", TrainConfig.sparse_threshold))
    if cfg["reward"] == "sparse" and thr != TrainConfig.sparse_threshold:
        tail += f"_thr{thr:g}"
    return f"{cfg['algo']}_{cfg['reward']}_seed{cfg['seed']}{tail}"
