"""``python -m efold_lib SUBCOMMAND``: the command-line face of the library.

Subcommands call the same functions as the notebooks. A bad argument or an
unreadable file exits with status 2 and one line on stderr, not a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO


class CliError(Exception):
    """A user error: reported as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (exit status 2), not the usage block."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"error: {self.prog}: {message} (see --help)\n")


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum`` (a clear message otherwise)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


def finite_float(text: str) -> float:
    """An argparse type: a finite number (a clear message otherwise)."""
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (a clear message otherwise)."""
    try:
        value = finite_float(text)
    except argparse.ArgumentTypeError:
        value = 0.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    """An argparse type: a finite number >= 0 (a clear message otherwise)."""
    try:
        value = finite_float(text)
    except argparse.ArgumentTypeError:
        value = -1.0
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


_positive_int = int_at_least(1)
_nonneg_int = int_at_least(0)


def int_arg(text: str | None, name: str, minimum: int) -> int | None:
    """An option's text as an integer >= ``minimum`` (``None`` stays ``None``); :class:`CliError` naming it otherwise."""
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise CliError(f"{name} must be an integer >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise CliError(f"{name} must be an integer >= {minimum}, got {text!r}")
    return value


def float_arg(text: str | None, name: str) -> float | None:
    """An option's text as a finite number (``None`` stays ``None``); :class:`CliError` naming it otherwise."""
    if text is None:
        return None
    try:
        return finite_float(text)
    except argparse.ArgumentTypeError:
        raise CliError(f"{name} must be a finite number, got {text!r}") from None


def load_policy_arg(spec: str) -> Any:
    """The policy named by an option (:func:`efold_lib.policies.load_policy`); :class:`CliError` if it won't load."""
    from efold_lib.policies import load_policy

    try:
        return load_policy(spec)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc).splitlines()[0] if str(exc) else f"cannot load policy {spec!r}") from None


def emit_json(data: Any, out: str | os.PathLike[str]) -> None:
    """Write ``data`` as JSON to ``out`` (``"-"``: stdout) for a ``--json`` option; :class:`CliError` if it can't."""
    from efold_lib.common import write_json

    try:
        write_json(data, out)
    except OSError as exc:
        raise CliError(f"cannot write {os.fspath(out)}: {exc.strerror or exc}") from None


def summary_stream(json_out: str | os.PathLike[str] | None) -> TextIO:
    """Where a command prints its human summary: stderr when ``--json -`` puts the JSON itself on stdout."""
    from efold_lib.common import STDOUT

    return sys.stderr if json_out is not None and os.fspath(json_out) == STDOUT else sys.stdout


# ---------------------------------------------------------------------------- train
def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train DDPG+HER (or TQC/SAC) policies; resumable; several seeds in one call")
    p.add_argument("--reward", choices=["dense", "sparse"], nargs="+", default=["dense"],
                   help="one or more rewards (with several seeds: every reward x seed is one run)")
    p.add_argument("--algo", choices=["ddpg", "tqc", "sac"], default="ddpg")
    p.add_argument("--epochs", type=_positive_int, default=200, help="epochs of 50 cycles x 2 episodes (10,000 env steps)")
    p.add_argument("--seed", type=_nonneg_int, nargs="+", default=[0], help="one or more seeds, trained one after the other")
    p.add_argument("--out", type=Path, required=True, help="run folder; each seed trains in OUT/<algo>-<reward>-seed<S>")
    p.add_argument("--cycles", type=_positive_int, default=None, help="cycles per epoch (default 50)")
    p.add_argument("--eval-every", type=_positive_int, default=1, help="validate every N epochs (default 1, as the paper)")
    p.add_argument("--val-trials", type=_positive_int, default=None, help="validation trials (default 50)")
    p.add_argument("--learning-starts", type=_nonneg_int, default=None)
    p.add_argument("--learning-rate", type=positive_float, default=None,
                   help="Adam learning rate of actor and critic (default 1e-3, the recipe); a resume may lower it")
    p.add_argument("--batch-size", type=_positive_int, default=None,
                   help="minibatch of each gradient step (default 256, the recipe; upstream's MPI workers average "
                        "their gradients, so N workers act like a batch of 256*N); a resume may change it")
    p.add_argument("--action-l2", type=nonneg_float, default=None,
                   help="weight of the actor's mean(a^2) penalty (default 1, the recipe); larger: fewer saturated "
                        "commands, less energy, slower; a resume may change it")
    p.add_argument("--keep-top", type=_nonneg_int, default=None,
                   help="keep the policies of this many best-validated epochs in top/ (default 5; 0: none)")
    p.add_argument("--goals", choices=["human", "upstream", "mixed"], default="human",
                   help="training goals: human-like moving goals (the paper, default), upstream's one held goal, or "
                        "a mix of the two (--human-fraction)")
    p.add_argument("--human-fraction", type=positive_float, default=None,
                   help="with --goals mixed: the fraction of episodes with a human-like goal, in (0, 1] (default 0.5)")
    p.add_argument("--human-max-speed", type=positive_float, default=None,
                   help="top speed of the human-like goals in rad/s (default 2.0; the metrics' fastest sinusoid moves "
                        "at 2.5); not with --goals upstream")
    p.add_argument("--threads", type=_positive_int, default=1)
    p.add_argument("--envs", type=_positive_int, default=1,
                   help="environments per run, stepped in parallel processes (SubprocVecEnv); must divide 2")
    p.add_argument("--workers", type=_positive_int, default=1, help="runs trained side by side (default 1: in turn)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local process pool (default) or Ray tasks (pip install ray; see README 'Scaling out')")
    p.add_argument("--ray-address", default=None, help="join this Ray cluster ('auto', 'ray://HEAD:10001')")
    p.add_argument("--max-minutes", type=positive_float, default=None, help="stop cleanly after the epoch that crosses this budget")
    p.add_argument("--ship", metavar="NAME", default=None, help="copy the best policy to data/policies/NAME when done")
    p.add_argument("--target-clip", choices=["recipe", "reward_range"], default="recipe",
                   help="critic target clip: [-1/(1-gamma), 0] (the public HER recipe, default) or the reward's range")
    p.add_argument("--dense-scale", type=positive_float, default=None,
                   help="k of the dense reward -k*d + r_b (default 1; 0.3183 = 1/pi with --dense-bonus 0 keeps every "
                        "return inside the recipe's critic clip)")
    p.add_argument("--dense-bonus", type=finite_float, default=None,
                   help="r_b of the dense reward, paid under 0.05 rad (default 1)")
    p.add_argument("--goal-stats", choices=["her", "desired"], default="her",
                   help="goal normaliser statistics: the goals trained on, HER's relabelled ones included (default, "
                        "as the public recipe) or the desired goals only (the runs before this option)")
    p.add_argument("--drop-fails", choices=["on", "off"], default="on",
                   help="a dropped block scores as a failure for every goal, HER's relabelled ones included (default "
                        "on); off: upstream's reward, where a block on the floor achieves the goals relabelled from "
                        "its own pose (the runs before this option)")
    p.add_argument("--sparse-threshold", type=positive_float, default=None,
                   help="rotation error (rad) under which the sparse reward pays 0 (default 0.1, upstream's; the "
                        "validation records 0.1 and 0.05 whatever this is)")
    p.add_argument("--no-keep-buffer", action="store_true",
                   help="do not write the replay buffer at the end of a stage (about 1.3 kB per transition)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from efold_lib.train import TrainConfig, ship, sweep

    configs = []
    for reward in args.reward:
        for seed in args.seed:
            cfg = TrainConfig(reward=reward, algo=args.algo, seed=seed, epochs=args.epochs, eval_every=args.eval_every,
                              threads=args.threads, human_goals=args.goals != "upstream", n_envs=args.envs,
                              keep_buffer=not args.no_keep_buffer, target_clip=args.target_clip,
                              goal_stats=args.goal_stats, drop_fails=args.drop_fails == "on")
            if args.cycles is not None:
                cfg.cycles_per_epoch = args.cycles
            if args.val_trials is not None:
                cfg.val_trials = cfg.val_standard_episodes = args.val_trials
            if args.goals == "mixed":
                cfg.human_fraction = 0.5 if args.human_fraction is None else args.human_fraction
                if cfg.human_fraction > 1.0:
                    raise CliError(f"--human-fraction must be in (0, 1], got {cfg.human_fraction:g}")
            elif args.human_fraction is not None:
                raise CliError("--human-fraction needs --goals mixed")
            if args.human_max_speed is not None:
                if args.goals == "upstream":
                    raise CliError("--human-max-speed needs --goals human or mixed (upstream's goal does not move)")
                cfg.human_max_speed = args.human_max_speed
            if args.sparse_threshold is not None:
                cfg.sparse_threshold = args.sparse_threshold
            if args.learning_starts is not None:
                cfg.learning_starts = args.learning_starts
            if args.learning_rate is not None:
                cfg.learning_rate = args.learning_rate
            if args.batch_size is not None:
                cfg.batch_size = args.batch_size
            if args.action_l2 is not None:
                cfg.action_l2 = args.action_l2
            if args.keep_top is not None:
                cfg.keep_top = args.keep_top
            if args.dense_scale is not None:
                cfg.dense_scale = args.dense_scale
            if args.dense_bonus is not None:
                cfg.dense_bonus = args.dense_bonus
            try:
                cfg.validate()
            except ValueError as exc:
                raise CliError(str(exc)) from None
            configs.append(cfg)
    if args.workers == 1 and args.engine == "local" and not args.no_progress and len(configs) == 1:
        from efold_lib.train import train

        cfg = configs[0]
        run_dir = args.out / f"{cfg.algo}-{cfg.reward}-seed{cfg.seed}"
        r = train(cfg, run_dir, progress=True, max_minutes=args.max_minutes)
        results = [{"reward": cfg.reward, "seed": cfg.seed, "run_dir": str(run_dir), "epochs": r.epochs,
                    "env_steps": r.env_steps, "last": r.last, "best": r.best}]
    else:
        try:
            results = sweep(configs, args.out, workers=args.workers, engine=args.engine, max_minutes=args.max_minutes,
                            ray_address=args.ray_address,
                            progress=lambda r: print(f"done: {r['run_dir']} epoch {r['epochs']}", file=sys.stderr))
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


def _add_average(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("average", help="average the weights of several policies of one run (SWA) into a new policy")
    p.add_argument("policies", nargs="+", metavar="POLICY", help="policy directories or names, oldest first")
    p.add_argument("--out", type=Path, required=True, help="directory to write policy.safetensors + policy.json to")
    p.set_defaults(func=_cmd_average)


def _cmd_average(args: argparse.Namespace) -> int:
    from efold_lib.policies import (SAFETENSORS_NAME, PolicyLoadError, average_policies, file_sha256, load_policy,
                                    save_policy)

    loaded = []
    for name in args.policies:
        try:
            loaded.append(load_policy(name))
        except PolicyLoadError as exc:
            raise CliError(str(exc)) from None
    try:
        avg = average_policies(loaded, name=args.out.name)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    sources = []
    for name, pol in zip(args.policies, loaded):
        sidecar = getattr(pol, "metadata", {}) or {}
        meta = sidecar.get("metadata") or {}
        sources.append({"policy": str(name), "epoch": meta.get("epoch"), "sha256": sidecar.get("sha256")})
    last = dict((getattr(loaded[-1], "metadata", {}) or {}).get("metadata") or {})
    last.pop("validation", None)  # measured for the last source, not for the average
    meta = {**last, "name": args.out.name, "averaged_from": sources,
            "averaging": "uniform weight average (SWA); first layer in raw-input coordinates, the last source's "
                         "normaliser"}
    save_policy(avg, args.out, meta)
    sha = file_sha256(args.out / SAFETENSORS_NAME)
    print(json.dumps({"out": str(args.out), "averaged": len(loaded), "sha256": sha}, indent=2))
    return 0


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_train, _add_average]

COMMAND_MODULES = ("efold_lib.evaluation.cli", "efold_lib.sensors.cli", "efold_lib.teleop.cli", "efold_lib.pong.cli",
                   "efold_lib.bench_cli")
"""The CLI modules that add their own subcommands through ``add_cli_commands(subparsers)`` (skipped when absent).
Only CLI modules import this one; the library under them raises ``ValueError`` or its own error types."""


def build_parser() -> argparse.ArgumentParser:
    from importlib import import_module
    from importlib.util import find_spec

    parser = OneLineParser(prog="python -m efold_lib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    for name in COMMAND_MODULES:
        if find_spec(name) is not None:
            hook = getattr(import_module(name), "add_cli_commands", None)
            if hook is not None:
                hook(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a usage error (its one line is printed) or --help: return the status, do not exit
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
