"""``python -m efold_lib evaluate | track | tables``: the evaluation's command line.

::

    evaluate --policy NAME_OR_PATH --protocol sinusoid|step|validation|standard|all
             [--trials N] [--seed S] [--workers W] [--json OUT|-]
    evaluate --rank POLICY ... [--protocol validation|standard] [--trials N] [--json OUT|-]
    evaluate --screen POLICY ... [--reference POLICY|none] [--sinusoid-trials N] [--step-trials N]
    track [GOALS.csv | --goals GOALS.csv] --policy NAME_OR_PATH [--initial-angle A]
          [--seed S] [--json OUT|-] [--plot OUT.png] [--trace]
    tables [--policies NAME ...] [--out DIR] [--trials N] [--workers W] [--from-json]
    anticipation [--policies SPEC ...] [--candidate SPEC] [--out DIR] [--table-trials N] [--step-trials N]

Bad input exits with status 2 and one line (:class:`efold_lib.cli.CliError`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from efold_lib.cli import CliError, emit_json, float_arg, int_arg, load_policy_arg, summary_stream
from efold_lib.common import SCREEN_SEED, SELECTION_SEED, machine_info
from efold_lib.evaluation.parallel import ENGINES
from efold_lib.evaluation.protocols import evaluate_policy, run_protocol, track_goals
from efold_lib.evaluation.reporting import TABLE_POLICIES, available_table_policies, write_results, write_tables
from efold_lib.evaluation.selection import (
    RANK_PROTOCOLS,
    RANK_TRIALS,
    SCREEN_SINUSOID_TRIALS,
    SCREEN_STEP_TRIALS,
    rank_policies,
    screen_policies,
)
from efold_lib.evaluation.speed import STEP_RATES
from efold_lib.evaluation.trials import DEFAULT_SEED, DEFAULT_TRIALS, PROTOCOLS
from efold_lib.paper import load_paper_tables
from efold_lib.paths import RESULTS_DIR

__all__ = ["add_cli_commands"]


def _cmd_evaluate(args: argparse.Namespace) -> int:
    if args.rank:
        return _cmd_rank(args)
    if args.screen:
        return _cmd_screen(args)
    if args.reference is not None:
        raise CliError("--reference goes with --screen")
    protocol = args.protocol or "all"
    if protocol not in (*PROTOCOLS, "all"):
        raise CliError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}, all")
    trials = int_arg(args.trials, "--trials", 1)
    seed = int_arg(args.seed, "--seed", 0) if args.seed is not None else DEFAULT_SEED
    workers = int_arg(args.workers, "--workers", 1)
    load_policy_arg(args.policy)  # a bad name or path fails here, before any worker starts
    progress = not args.no_progress
    if protocol == "all":
        data = evaluate_policy(
            args.policy,
            trials=trials,
            seed=seed,
            workers=workers,
            engine=args.engine,
            ray_address=args.ray_address,
            progress=progress,
        )
    else:
        data = run_protocol(
            args.policy,
            protocol,
            trials=trials,
            seed=seed,
            workers=workers,
            engine=args.engine,
            ray_address=args.ray_address,
            progress=progress,
        )
        data["trials_paper"] = DEFAULT_TRIALS[protocol]
        data["machine"] = machine_info()
    emit_json(data, args.json)
    return 0


def _cmd_rank(args: argparse.Namespace) -> int:
    protocol = args.protocol or "validation"
    if protocol not in RANK_PROTOCOLS:
        raise CliError(f"--rank ranks on validation or standard, got {protocol!r}")
    trials = int_arg(args.trials, "--trials", 1) if args.trials is not None else RANK_TRIALS
    seed = int_arg(args.seed, "--seed", 0) if args.seed is not None else SELECTION_SEED
    workers = int_arg(args.workers, "--workers", 1)
    for spec in args.rank:
        load_policy_arg(spec)  # every candidate loads before the first trial runs
    ranking = rank_policies(
        args.rank,
        protocol=protocol,
        trials=trials,
        seed=seed,
        workers=workers,
        engine=args.engine,
        ray_address=args.ray_address,
        progress=not args.no_progress,
    )
    emit_json({"ranking": ranking, "machine": machine_info()}, args.json)
    return 0


def _cmd_screen(args: argparse.Namespace) -> int:
    if args.protocol is not None or args.trials is not None:
        raise CliError("--screen runs its own sinusoid and step trials; use --sinusoid-trials / --step-trials")
    seed = int_arg(args.seed, "--seed", 0) if args.seed is not None else SCREEN_SEED
    workers = int_arg(args.workers, "--workers", 1)
    sin_n = int_arg(args.sinusoid_trials, "--sinusoid-trials", 1)
    step_n = int_arg(args.step_trials, "--step-trials", 1)
    reference = None if args.reference in ("none", "") else (args.reference or "efold-authors")
    if reference:
        load_policy_arg(reference)
    from efold_lib.evaluation.anticipation import LeadPolicy

    # the comparison's specs (best+autolead, ...) as their objects, named by the spec; names and paths as given, so
    # a screen's labels stay the paths that --rank and ship-selected read
    candidates = [p if isinstance(p, LeadPolicy) else s for s, p in _policy_specs(args.screen).items()]
    data = screen_policies(
        candidates,
        reference=reference,
        sinusoid_trials=sin_n,
        step_trials=step_n,
        seed=seed,
        workers=workers,
        progress=not args.no_progress,
    )
    data["machine"] = machine_info()
    emit_json(data, args.json)
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from efold_lib.goals import load_csv

    files = [f for f in (args.goals_file, args.goals) if f is not None]
    if not files:
        raise CliError("track needs a goal CSV (GOALS.csv or --goals FILE)")
    if len(files) == 2 and files[0] != files[1]:
        raise CliError("give the goal CSV once (either GOALS.csv or --goals)")
    path = files[0]
    try:
        rec = load_csv(path)
    except OSError as exc:
        raise CliError(f"cannot read goals {path}: {exc.strerror or exc}".splitlines()[0]) from None
    except ValueError as exc:  # load_csv's messages name the file and the line
        raise CliError((str(exc) or f"cannot read goals {path}").splitlines()[0]) from None
    initial = float_arg(args.initial_angle, "--initial-angle")
    seed = int_arg(args.seed, "--seed", 0)
    policy = load_policy_arg(args.policy)
    data, r = track_goals(policy, rec.samples, initial_angle=initial, seed=seed, trace=args.trace)
    data["policy"] = args.policy
    data["goals_file"] = str(path)
    if args.plot:
        from efold_lib import plots

        ax = plots.plot_tracking(r, title=f"{args.policy} on {Path(path).name}")
        try:
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
            ax.figure.savefig(args.plot, dpi=120, bbox_inches="tight")
        except (OSError, ValueError) as exc:
            raise CliError(f"cannot write plot {args.plot}: {exc}".splitlines()[0]) from None
        finally:
            import matplotlib.pyplot as plt

            plt.close(ax.figure)
        data["plot"] = str(args.plot)
    emit_json(data, args.json)
    return 0


def _cmd_tables(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.from_json:
        try:
            path = write_tables(out, policies=args.policies)
        except (ValueError, OSError) as exc:
            raise CliError(str(exc).splitlines()[0]) from None
        print(path)
        return 0
    names = args.policies or available_table_policies()
    for name in names:
        load_policy_arg(name)
    try:
        load_paper_tables()  # a broken paper file fails here, before the trials run, not after
    except ValueError as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    trials = int_arg(args.trials, "--trials", 1)
    seed = int_arg(args.seed, "--seed", 0)
    workers = int_arg(args.workers, "--workers", 1)
    paths = write_results(
        names,
        out,
        trials=trials,
        seed=seed,
        workers=workers,
        engine=args.engine,
        ray_address=args.ray_address,
        progress=not args.no_progress,
    )
    for p in paths.values():
        print(p)
    return 0


def _policy_specs(specs: list[str]) -> dict[str, object]:
    """The comparison's policy specs (``NAME``, ``NAME+leadS``, ``NAME+autolead``, ``...+errK``, ``...+leashR``) as
    policy objects, label -> policy; a spec that does not load is a :class:`CliError` with its first line."""
    from efold_lib.evaluation.anticipation import policy_from_spec

    out: dict[str, object] = {}
    for spec in specs:
        try:
            out[spec] = policy_from_spec(spec)
        except (ValueError, OSError, TypeError) as exc:
            raise CliError(f"policy {spec!r}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return out


def _cmd_anticipation(args: argparse.Namespace) -> int:
    from efold_lib.common import atomic_write, write_json
    from efold_lib.evaluation.anticipation import compare, report_markdown, targets

    _policy_specs(args.policies)
    if args.candidate not in args.policies:
        raise CliError(f"--candidate {args.candidate!r} must be one of --policies")
    for ref in ("efold-authors", "best"):
        if ref not in args.policies:
            raise CliError(f"--policies must include {ref!r} (the targets compare against it)")
    counts = {
        k: int_arg(getattr(args, k), "--" + k.replace("_", "-"), 1)
        for k in ("table_trials", "step_trials", "speed_trials", "motion_trials")
    }
    result = compare(list(args.policies), progress=not args.no_progress, **counts)
    result["targets"] = {"candidate": args.candidate, **targets(result, args.candidate, "efold-authors", "best")}
    result["machine"] = machine_info()
    result["command"] = (
        f"python -m efold_lib anticipation --policies {' '.join(args.policies)} --candidate {args.candidate} "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in counts.items())
    )
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(result, out / "anticipation.json")
        atomic_write(out / "anticipation.md", report_markdown(result))
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}") from None
    print(out / "anticipation.json")
    return 0


def _kept_specs(tops: list[str] | None) -> dict[str, object]:
    """Every kept epoch of each run folder's ``top/`` in ``tops``, labelled ``"<run> epoch N"``."""
    from efold_lib.training.diagnostics import kept_epochs

    specs: dict[str, object] = {}
    for top in tops or []:
        try:
            specs.update({f"{Path(top).parent.name} {k}": v for k, v in kept_epochs(top).items()})
        except ValueError as exc:
            raise CliError(str(exc)) from None
    return specs


def _cmd_rate_input(args: argparse.Namespace) -> int:
    from efold_lib.common import atomic_write, write_json
    from efold_lib.training.diagnostics import rate_input_markdown, rate_input_rows

    specs: dict[str, object] = {p: p for p in args.policies} | _kept_specs(args.kept)
    from efold_lib.training.checkpoints import CheckpointError, policy_from_checkpoint

    for ckpt in args.checkpoint or []:
        try:
            pol, state = policy_from_checkpoint(ckpt)
        except (CheckpointError, OSError) as exc:
            raise CliError(f"checkpoint {ckpt}: {exc}") from None
        specs[f"{Path(ckpt).parent.name} epoch {state['epoch']} (checkpoint)"] = pol
    try:
        rows = rate_input_rows(specs)
    except (ValueError, OSError, TypeError) as exc:
        raise CliError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    command = "python -m efold_lib rate-input --policies " + " ".join(args.policies)
    command += "".join(f" --kept {k}" for k in args.kept or [])
    command += "".join(f" --checkpoint {k}" for k in args.checkpoint or [])
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json({"command": command, "machine": machine_info(), "rows": rows}, out / "rate_input.json")
        atomic_write(out / "rate_input.md", rate_input_markdown(rows, command))
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}") from None
    print(out / "rate_input.md")
    return 0


def _cmd_large_steps(args: argparse.Namespace) -> int:
    from efold_lib.common import atomic_write
    from efold_lib.evaluation.speed import large_step_markdown, large_step_phase_markdown, large_step_screen

    trials = int_arg(args.trials, "--trials", 1)
    specs: dict[str, object] = _policy_specs(args.policies or []) | _kept_specs(args.kept)
    if not specs:
        raise CliError("give --policies and/or --kept")
    data = large_step_screen(specs, trials=trials, step_rate=args.step_rate)
    data["command"] = (
        "python -m efold_lib large-steps"
        + (" --policies " + " ".join(args.policies) if args.policies else "")
        + "".join(f" --kept {k}" for k in args.kept or [])
        + f" --trials {trials} --step-rate {args.step_rate}"
    )
    data["machine"] = machine_info()
    emit_json(data, args.json)
    tables = large_step_markdown(data) + "\nWhere the settling time goes (settled trials' means, steps):\n\n"
    tables += large_step_phase_markdown(data)
    if args.markdown:
        try:
            atomic_write(args.markdown, tables)
        except OSError as exc:
            raise CliError(f"cannot write {args.markdown}: {exc.strerror or exc}") from None
    print(tables, end="", file=summary_stream(args.json))
    return 0


def _cmd_lag_shape(args: argparse.Namespace) -> int:
    from efold_lib.common import TEST_SEED, atomic_write
    from efold_lib.evaluation.anticipation import lag_shape, lag_shape_markdown

    trials = int_arg(args.trials, "--trials", 1)
    specs = _policy_specs(args.policies)
    data = {
        "what": "Table II's MSE split into lag and shape: the MSE left after shifting the goal by the trial's delay",
        "trials": trials,
        "seed": TEST_SEED,
        "policies": {label: lag_shape(pol, trials=trials) for label, pol in specs.items()},
        "command": f"python -m efold_lib lag-shape --policies {' '.join(args.policies)} --trials {trials}",
        "machine": machine_info(),
    }
    emit_json(data, args.json)
    table = lag_shape_markdown(data)
    if args.markdown:
        try:
            atomic_write(args.markdown, f"`{data['command']}`\n\n" + table)
        except OSError as exc:
            raise CliError(f"cannot write {args.markdown}: {exc.strerror or exc}") from None
    print(table, end="", file=summary_stream(args.json))
    return 0


def _kept_arg(p: argparse.ArgumentParser) -> None:
    # "extend": --kept A B and --kept A --kept B both take A and B (the commands written in the results repeat it)
    p.add_argument(
        "--kept",
        nargs="+",
        action="extend",
        default=None,
        metavar="TOP_DIR",
        help="also every kept epoch of a run's top/",
    )


def _engine_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--engine",
        choices=list(ENGINES),
        default="local",
        help="spawned process pool (default) or Ray tasks (pip install ray; see docs/scaling.md)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --engine ray: join this cluster ('auto', 'ray://HEAD:10001'); default: local Ray",
    )


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``evaluate``, ``track`` and ``tables`` to ``python -m efold_lib`` (called by :mod:`efold_lib.cli`)."""
    p = sub.add_parser("evaluate", help="run a test protocol (sinusoid, step, validation, standard, all) -> JSON")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="policy name (efold-authors, dense, ...) or path")
    who.add_argument(
        "--rank",
        nargs="+",
        metavar="POLICY",
        help="rank several policies (e.g. a run's top/epoch_* folders) on one selection set of "
        f"validation (default) or standard trials; default seed {SELECTION_SEED}, {RANK_TRIALS} trials",
    )
    who.add_argument(
        "--screen",
        nargs="+",
        metavar="POLICY",
        help="screen several policies or comparison specs (NAME+autolead+err1, ...) against the targets' gate "
        "(sinusoid and step trials, seed "
        f"{SCREEN_SEED} by default, MSE and |latency| against --reference); see screen_policies",
    )
    p.add_argument(
        "--reference",
        default=None,
        help="with --screen: the policy to beat (default efold-authors; 'none': no comparison)",
    )
    p.add_argument(
        "--sinusoid-trials",
        default=str(SCREEN_SINUSOID_TRIALS),
        help=f"with --screen: trials per sinusoid condition (default {SCREEN_SINUSOID_TRIALS})",
    )
    p.add_argument(
        "--step-trials",
        default=str(SCREEN_STEP_TRIALS),
        help=f"with --screen: step trials (default {SCREEN_STEP_TRIALS})",
    )
    p.add_argument(
        "--protocol",
        default=None,
        help="sinusoid | step | validation | standard | all (default all; with --rank: validation)",
    )
    p.add_argument(
        "--trials",
        default=None,
        help="trials (per sinusoid condition); default the paper's: "
        + ", ".join(f"{k} {n}" for k, n in DEFAULT_TRIALS.items()),
    )
    p.add_argument("--seed", default=None, help=f"first environment seed (default {DEFAULT_SEED})")
    p.add_argument("--workers", default="1", help="worker processes (default 1)")
    _engine_args(p)
    p.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)

    t = sub.add_parser("track", help="track a goal CSV (one goal angle in rad per 0.04 s step) -> metrics JSON")
    t.add_argument("goals_file", nargs="?", default=None, metavar="GOALS.csv", help="goal CSV (see goals.load_csv)")
    t.add_argument("--goals", default=None, metavar="FILE", help="goal CSV (same as the positional argument)")
    t.add_argument("--policy", required=True, help="policy name or path")
    t.add_argument("--initial-angle", default=None, help="initial block angle in rad (default: the first goal)")
    t.add_argument("--seed", default="0", help="environment seed (default 0)")
    t.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    t.add_argument("--plot", default=None, metavar="OUT.png", help="also save a goal/angle plot")
    t.add_argument("--trace", action="store_true", help="include the per-step goal, angle and actions")
    t.set_defaults(func=_cmd_track)

    b = sub.add_parser(
        "tables", help="evaluate the table policies on every protocol; write data/results/*.json and tables.md"
    )
    b.add_argument("--policies", nargs="+", default=None, help=f"default: {' '.join(TABLE_POLICIES)} (those present)")
    b.add_argument("--out", default=str(RESULTS_DIR), help="results folder (default data/results)")
    b.add_argument("--trials", default=None, help="one trial count for every protocol (default: the paper's)")
    b.add_argument("--seed", default=str(DEFAULT_SEED), help=f"first environment seed (default {DEFAULT_SEED})")
    b.add_argument("--workers", default="1", help="worker processes (default 1)")
    _engine_args(b)
    b.add_argument("--from-json", action="store_true", help="only re-render tables.md from the JSONs in --out")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_tables)

    a = sub.add_parser(
        "anticipation",
        help="compare policies on Tables II-III, 2 and 3 rad steps and the motion suite; check the anticipation "
        "targets -> anticipation.json and .md",
    )
    a.add_argument(
        "--policies",
        nargs="+",
        default=["best", "best+lead0.24", "anticipate", "efold-authors"],
        help="policy names or paths; NAME+leadS puts NAME behind the lead predictor "
        "(default: best best+lead0.24 anticipate efold-authors)",
    )
    a.add_argument("--candidate", default="anticipate", help="the policy the targets are checked for")
    a.add_argument("--out", default=str(RESULTS_DIR), help="results folder (default data/results)")
    a.add_argument("--table-trials", default="20", help="trials per Table II condition (default 20)")
    a.add_argument("--step-trials", default="50", help="Table III trials (default 50)")
    a.add_argument("--speed-trials", default="10", help="trials per large step (default 10)")
    a.add_argument("--motion-trials", default="5", help="trials per motion (default 5)")
    a.add_argument("--no-progress", action="store_true", help="no progress bars")
    a.set_defaults(func=_cmd_anticipation)

    r = sub.add_parser(
        "rate-input",
        help="what goal-rate policies do with the rate: first-layer weights and the implied lead -> rate_input.md",
    )
    r.add_argument(
        "--policies",
        nargs="+",
        default=["anticipate", "best+lead0.1", "best+lead0.24"],
        help="policy names, paths or NAME+leadS (default: anticipate best+lead0.1 best+lead0.24)",
    )
    _kept_arg(r)
    r.add_argument(
        "--checkpoint",
        nargs="+",
        action="extend",
        default=None,
        metavar="CKPT",
        help="also a training checkpoint's actor",
    )
    r.add_argument("--out", default=str(RESULTS_DIR), help="results folder (default data/results)")
    r.set_defaults(func=_cmd_rate_input)

    s = sub.add_parser(
        "large-steps",
        help="2 and 3 rad steps (the anticipation comparison's seeds): settling and turn speed per policy -> JSON",
    )
    s.add_argument(
        "--policies",
        nargs="+",
        action="extend",
        default=None,
        help="policy names or paths, or the comparison's specs (NAME+leadS, NAME+autolead, ...+errK, ...+leashR)",
    )
    _kept_arg(s)
    s.add_argument("--trials", default="10", help="trials per amplitude (default 10, seeds 60000...)")
    s.add_argument(
        "--step-rate",
        choices=STEP_RATES,
        default="difference",
        help="the steps' goal rate: the env's estimate (default; the jump reads amplitude / 0.04 s) or 0, as a gyro",
    )
    s.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    s.add_argument("--markdown", default=None, help="also write the table here")
    s.set_defaults(func=_cmd_large_steps)

    g = sub.add_parser(
        "lag-shape",
        help="Table II's MSE split into lag and shape (the MSE left after aligning the goal by the delay) -> JSON",
    )
    g.add_argument("--policies", nargs="+", required=True, help="policy names or paths, or the comparison's specs")
    g.add_argument("--trials", default="20", help="trials per cell (default 20, the tables' seeds from 20000)")
    g.add_argument("--json", default="-", metavar="OUT", help="output file, '-' for stdout (default)")
    g.add_argument("--markdown", default=None, help="also write the table here")
    g.set_defaults(func=_cmd_lag_shape)
