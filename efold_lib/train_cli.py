"""``python -m efold_lib train``: the training command, its flags generated from :class:`efold_lib.train.TrainConfig`.

Every field of the config is a flag (``learning_rate`` -> ``--learning-rate``) whose help is the field's docstring
and whose default is the recipe's (or the config's without a recipe), so each default and help text is stated
once, in the dataclass. A flag given on the command line overrides that one field in every stage of a recipe, and
the override is recorded (``TrainConfig.overrides``, the run's name, the sidecar).

Two ways to say what to train:

* ``train --recipe NAME --seed S [S ...]``: a recipe file (:mod:`efold_lib.recipes`), run by
  :func:`efold_lib.staged.train_recipe` in ``runs/<recipe>-seed<S>``;
* ``train --out DIR --reward R [R ...] --seed S ...`` without a recipe: the config's defaults plus the flags
  given, in ``DIR/<algo>-<reward>-seed<S>`` (the runs before recipes).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import json
import sys
import typing
from pathlib import Path
from typing import Any

from efold_lib.cli import CliError, finite_float, int_at_least, positive_float
from efold_lib.training.runlock import RunLockedError

CHOICES: dict[str, tuple[str, ...]] = {
    "reward": ("dense", "sparse"),
    "algo": ("ddpg", "tqc", "sac"),
    "target_clip": ("recipe", "reward_range"),
    "goal_stats": ("her", "desired"),
    "precision": ("fp32", "bf16", "bf16critic"),
}
SPECIAL = ("seed", "reward", "recipe", "overrides")
"""Fields with a flag of their own below (several seeds and rewards per call) or none (bookkeeping)."""
ALIASES: dict[str, tuple[str, ...]] = {"n_envs": ("--envs",), "cycles_per_epoch": ("--cycles",)}
"""Older spellings still accepted."""


def field_docs() -> dict[str, str]:
    """The docstring under each field of :class:`~efold_lib.train.TrainConfig`, first sentence-ish, one line."""
    from efold_lib.train import TrainConfig

    tree = ast.parse(inspect.getsource(TrainConfig))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _on_off(text: str) -> bool:
    if text in ("on", "true", "yes", "1"):
        return True
    if text in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.replace("x", ",").split(",") if x.strip())
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected layer sizes like 256,256,256, got {text!r}")
    return sizes


def _flag_type(f: dataclasses.Field, hints: dict[str, Any]) -> dict[str, Any]:
    t = hints[f.name]
    if f.name in CHOICES:
        return {"choices": CHOICES[f.name]}
    if t is bool:
        return {"type": _on_off, "metavar": "on|off"}
    if t is int:
        return {"type": int_at_least(0)}
    if t is float:
        return {"type": finite_float}
    if f.name == "hidden":
        return {"type": _hidden, "metavar": "N,N,..."}
    return {"type": str}


def add_train(sub: argparse._SubParsersAction) -> None:
    from efold_lib.train import TrainConfig

    p = sub.add_parser("train", help="train a recipe (or DDPG+HER / TQC / SAC by hand); resumable; several seeds")
    p.add_argument("--recipe", default=None, help="a recipe file of efold_lib/recipes (train --list-recipes)")
    p.add_argument("--list-recipes", action="store_true", help="print the recipes and exit")
    p.add_argument("--seed", type=int_at_least(0), nargs="+", default=[0], help="one or more seeds, one run each")
    p.add_argument(
        "--reward",
        choices=CHOICES["reward"],
        nargs="+",
        default=None,
        help="one or more rewards (without a recipe; default dense; every reward x seed is one run)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="runs folder (default runs/ with a recipe; required without one)"
    )
    p.add_argument(
        "--goals",
        choices=["human", "upstream", "mixed"],
        default=None,
        help="shorthand: human-like goals (human_goals on), upstream's held goal (off), or a mix "
        "(--human-fraction, default 0.5)",
    )
    p.add_argument("--no-keep-buffer", action="store_true", help="the same as --keep-buffer off")
    p.add_argument("--workers", type=int_at_least(1), default=1, help="runs trained side by side (default 1: in turn)")
    p.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="local process pool (default) or Ray tasks (pip install ray; docs/scaling.md)",
    )
    p.add_argument("--ray-address", default=None, help="join this Ray cluster ('auto', 'ray://HEAD:10001')")
    p.add_argument(
        "--max-minutes", type=positive_float, default=None, help="stop cleanly after the epoch that crosses this budget"
    )
    p.add_argument("--ship", metavar="NAME", default=None, help="copy the best policy to data/policies/NAME when done")
    p.add_argument(
        "--snapshot",
        action="store_true",
        help="with --recipe: copy each run's checkpoint, curve and top epochs into data/ and exit",
    )
    p.add_argument("--no-progress", action="store_true")
    g = p.add_argument_group("settings (each overrides one TrainConfig field; default: the recipe's)")
    docs, hints = field_docs(), typing.get_type_hints(TrainConfig)
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        if f.name in SPECIAL:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        g.add_argument(
            flag,
            *ALIASES.get(f.name, ()),
            dest=f.name,
            default=None,
            **_flag_type(f, hints),
            help=f"{docs.get(f.name, '')} (without a recipe: {shown})".replace("%", "%%"),
        )
    p.set_defaults(func=cmd_train)


def overrides_from(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields given on the command line (the ``--goals`` shorthand included)."""
    from efold_lib.train import TrainConfig

    out = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if f.name not in SPECIAL and getattr(args, f.name, None) is not None
    }
    if args.no_keep_buffer:
        out["keep_buffer"] = False
    if args.goals is not None:
        out["human_goals"] = args.goals != "upstream"
        if args.goals == "mixed":
            out.setdefault("human_fraction", 0.5)
        elif "human_fraction" in out:
            raise CliError("--human-fraction needs --goals mixed")
        if args.goals == "upstream" and "human_max_speed" in out:
            raise CliError("--human-max-speed needs --goals human or mixed (upstream's goal does not move)")
    if args.recipe is None and "human_fraction" in out and args.goals != "mixed":
        raise CliError("--human-fraction needs --goals mixed")
    if "val_trials" in out and "val_standard_episodes" not in out:
        out["val_standard_episodes"] = out["val_trials"]
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from efold_lib import recipes
    from efold_lib.train import TrainConfig, run_name, ship, sweep

    if args.list_recipes:
        print(recipes.describe())
        return 0
    overrides = overrides_from(args)
    if args.recipe is not None:
        if args.reward is not None:
            raise CliError("--reward comes from the recipe; override it with a recipe of its own")
        try:
            rec = recipes.load_recipe(args.recipe)
            configs = [recipes.config(rec, s, 1, overrides) for s in args.seed]
            for c in configs:
                c.validate()
        except ValueError as exc:
            raise CliError(str(exc)) from None
        return _run_recipe(args, rec, overrides, configs)
    if args.out is None:
        raise CliError("--out is required without --recipe")
    if args.snapshot:
        raise CliError("--snapshot needs --recipe")
    configs = []
    for reward in args.reward or ["dense"]:
        for seed in args.seed:
            try:
                cfg = TrainConfig(**{**overrides, "reward": reward, "seed": seed})
                cfg.validate()
            except (TypeError, ValueError) as exc:
                raise CliError(str(exc)) from None
            configs.append(cfg)
    if args.workers == 1 and args.engine == "local" and not args.no_progress and len(configs) == 1:
        from efold_lib.train import train

        cfg = configs[0]
        run_dir = args.out / run_name(cfg)
        try:
            r = train(cfg, run_dir, progress=True, max_minutes=args.max_minutes)
        except RunLockedError as exc:
            raise CliError(str(exc)) from None
        results = [
            {
                "reward": cfg.reward,
                "seed": cfg.seed,
                "run_dir": str(run_dir),
                "epochs": r.epochs,
                "env_steps": r.env_steps,
                "last": r.last,
                "best": r.best,
            }
        ]
    else:
        try:
            results = sweep(
                configs,
                args.out,
                workers=args.workers,
                engine=args.engine,
                max_minutes=args.max_minutes,
                ray_address=args.ray_address,
                progress=lambda r: print(f"done: {r['run_dir']} epoch {r['epochs']}", file=sys.stderr),
            )
        except RuntimeError as exc:
            if "needs Ray" in str(exc):
                raise CliError(str(exc)) from None
            raise
    if args.ship:
        for r in results:
            name = args.ship if len(results) == 1 else f"{args.ship}-{r['reward']}-seed{r['seed']}"
            ship(r["run_dir"], name)
    print(json.dumps(results, indent=2))
    return 0


def _run_recipe(args: argparse.Namespace, rec: Any, overrides: dict[str, Any], configs: list[Any]) -> int:
    from efold_lib.staged import RUNS_DIR, snapshot_run, train_recipe
    from efold_lib.train import run_name, ship

    runs_root = args.out if args.out is not None else RUNS_DIR
    if args.snapshot:
        for c in configs:
            try:
                print(snapshot_run(run_name(c), runs_root))
            except FileNotFoundError as exc:
                raise CliError(str(exc)) from None
        return 0
    if args.workers != 1 or args.engine != "local":
        raise CliError("--recipe runs its seeds in turn; start one command per seed to use several cores")
    results = []
    for c in configs:
        try:
            r = train_recipe(
                rec, c.seed, overrides, runs_root=runs_root, progress=not args.no_progress, max_minutes=args.max_minutes
            )
        except RunLockedError as exc:
            raise CliError(str(exc)) from None
        run_dir = Path(runs_root) / run_name(c)
        results.append(
            {
                "recipe": rec.name,
                "seed": c.seed,
                "run_dir": str(run_dir),
                "epochs": None if r is None else r.epochs,
                "last": None if r is None else r.last,
            }
        )
        if args.ship:
            ship(run_dir, args.ship if len(configs) == 1 else f"{args.ship}-seed{c.seed}")
    print(json.dumps(results, indent=2))
    return 0


def _ship_median(args: argparse.Namespace) -> int:
    from efold_lib.recipes import RecipeError
    from efold_lib.training.median_seed import ship_median

    try:
        dest, choice = ship_median(args.recipe, args.name or args.recipe, allow_fewer=args.allow_fewer)
    except (ValueError, FileNotFoundError, RecipeError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps({"policy": str(dest), **choice.to_json()}, indent=2))
    return 0


def add_ship_median(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ship-median",
        help="ship the median seed of a recipe (by final validation) at its last epoch as a policy",
        description="Apply efold_lib.training.median_seed's rule to data/training/<recipe>-seed*.csv and write the "
        "chosen seed's last-epoch actor, from its committed checkpoint, to data/policies/<name>/.",
    )
    p.add_argument("--recipe", required=True, help="a recipe name (train --list-recipes)")
    p.add_argument("--name", default=None, help="the policy's name (default: the recipe's)")
    p.add_argument(
        "--allow-fewer",
        action="store_true",
        help="choose from fewer than 3 finished seeds; the policy is marked provisional",
    )
    p.set_defaults(func=_ship_median)


def _ship_selected(args: argparse.Namespace) -> int:
    from efold_lib.training.checkpoints import CheckpointError
    from efold_lib.training.select_run import ship_selected

    reference = None if args.reference == "none" else args.reference
    try:
        dest, sel = ship_selected(
            args.run,
            args.name,
            reference=reference,
            trials=args.trials,
            sinusoid_trials=args.sinusoid_trials,
            step_trials=args.step_trials,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError, CheckpointError) as exc:
        raise CliError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    print(json.dumps({"policy": str(dest), **sel.to_json()}, indent=2))
    return 0


def add_ship_selected(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ship-selected",
        help="ship a run's epoch picked by the selection rule (screen, shortlist 4, rank on selection trials)",
        description="Apply efold_lib.training.select_run's rule to the committed snapshot data/checkpoints/<run>/ "
        "(its kept epochs and its last epoch) and write rank 1 to data/policies/<name>/, with the screen and the "
        "ranking in data/results/selection/.",
    )
    p.add_argument("--run", required=True, help="a run with a committed snapshot, e.g. efold-best-seed2")
    p.add_argument("--name", required=True, help="the policy's name, e.g. best-seed2")
    p.add_argument(
        "--reference",
        default="efold-authors",
        help="the policy the screen compares against (default efold-authors; 'none': no comparison)",
    )
    p.add_argument("--trials", type=int_at_least(1), default=None, help="selection trials of the ranking (default 150)")
    p.add_argument("--sinusoid-trials", type=int_at_least(1), default=None, help="screen trials per sinusoid (10)")
    p.add_argument("--step-trials", type=int_at_least(1), default=None, help="screen step trials (default 50)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_ship_selected)


def _runs(args: argparse.Namespace) -> int:
    from efold_lib.cli import emit_json
    from efold_lib.staged import CHECKPOINTS_DIR, RUNS_DIR, run_statuses, status_markdown

    runs_root = args.out if args.out is not None else RUNS_DIR
    if args.names:
        missing = [n for n in args.names if not ((runs_root / n).is_dir() or (CHECKPOINTS_DIR / n).is_dir())]
        if missing:
            raise CliError(f"no run {missing[0]!r} in {runs_root} or {CHECKPOINTS_DIR}")
    statuses = run_statuses(args.names or None, runs_root)
    if args.json is not None:
        emit_json([s.to_json() for s in statuses], args.json)
    if args.json is None or str(args.json) != "-":
        print(status_markdown(statuses))
    return 0


def add_runs(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "runs",
        help="where every training run stands: epochs committed and here, replay buffer, trainer, next command",
        description="One row per run with a checkpoint in data/checkpoints/ or runs/: the epoch reached against its "
        "target, the committed and local checkpoints' epochs, whether a resume here keeps its replay buffer, the "
        "live trainer (its lock file), and the next command (snapshot, resume, or nothing).",
    )
    p.add_argument("names", nargs="*", metavar="RUN", help="run names (default: every run)")
    p.add_argument("--out", type=Path, default=None, help="the runs folder (default: runs/)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the statuses as JSON ('-': stdout only)")
    p.set_defaults(func=_runs)


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``train``, ``ship-median``, ``ship-selected`` and ``runs`` (called by
    :func:`efold_lib.cli.build_parser`)."""
    add_train(sub)
    add_ship_median(sub)
    add_ship_selected(sub)
    add_runs(sub)
