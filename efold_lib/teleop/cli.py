"""``python -m efold_lib teleop`` and ``python -m efold_lib teleop-table``: headless teleoperation."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from efold_lib.common import TABLE_IV_POLICIES

CLI_SOURCES = ("script", "imu", "camera", "csv", "webcam", "imu-stream")


def _positive_float(text: str) -> float:
    from efold_lib.cli import positive_float

    return positive_float(text)


def _nonneg_float(text: str) -> float:
    from efold_lib.cli import nonneg_float

    return nonneg_float(text)


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    from efold_lib.cli import int_at_least

    p = sub.add_parser("teleop", help="run the human-online teleoperation loop headless and write its measurements")
    p.add_argument(
        "--source",
        choices=CLI_SOURCES,
        default="script",
        help="operator source: the scripted stand-in (direct), simulated imu/camera on the stand-in, "
        "a goal csv, a real webcam with a printed marker, a real imu stream",
    )
    p.add_argument("--policy", default="efold-authors", help="policy name or path (efold-authors, dense, sparse, ...)")
    p.add_argument("--seconds", type=_positive_float, default=20.0, help="control time to run (s)")
    p.add_argument("--csv", type=Path, default=None, help="goal file for --source csv (step,goal_rad)")
    p.add_argument("--log", type=Path, default=None, help="append the run log to this .jsonl or .csv file")
    p.add_argument("--device", default=None, help="webcam index or imu-stream address (e.g. udp://0.0.0.0:5005)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--realtime",
        dest="realtime",
        action="store_true",
        default=True,
        help="pace the loop at 25 Hz in real time (default)",
    )
    pace.add_argument("--fast", dest="realtime", action="store_false", help="run as fast as possible (no sleeping)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the stand-in operator and sensors")
    p.add_argument("--max-rate", type=_positive_float, default=3.0, help="goal-rate limit (rad/s)")
    p.add_argument(
        "--lead",
        type=_nonneg_float,
        default=0.0,
        help="command prediction: the goal leads the operator's command by S seconds along its velocity "
        "(default 0: off; see SafetyConfig.lead_s)",
    )
    p.add_argument(
        "--auto-lead",
        action="store_true",
        help="the command prediction tunes itself: its lead is the hand's lag behind the goal, estimated online "
        "(starting from --lead; see SafetyConfig.auto_lead)",
    )
    p.add_argument(
        "--leash",
        type=_nonneg_float,
        default=0.0,
        help="goal leash: the goal sent stays within R rad of the block's angle (default 0: off; see "
        "SafetyConfig.leash)",
    )
    p.add_argument(
        "--stall-release",
        type=_nonneg_float,
        default=0.0,
        metavar="R",
        help="stall release: after a stall the goal sent is held within R rad of the block until it is that close "
        "again (default 0: off; see SafetyConfig.stall_release)",
    )
    p.add_argument(
        "--keep-seconds",
        type=_positive_float,
        default=600.0,
        help="metrics cover the newest S seconds of records (memory stays bounded; default 600)",
    )
    p.add_argument("--json", default=None, metavar="OUT", help="write the measurements to this JSON file ('-': stdout)")
    p.set_defaults(func=_cmd_teleop)

    q = sub.add_parser("teleop-table", help="Table IV (telemanipulation): stand-in x {imu, camera} x policies")
    q.add_argument("--tests", type=int_at_least(1), default=5)
    q.add_argument("--seconds", type=_positive_float, default=30.0)
    q.add_argument("--sensors", nargs="+", choices=("imu", "camera", "script"), default=["imu", "camera"])
    q.add_argument(
        "--policies",
        nargs="+",
        default=list(TABLE_IV_POLICIES),
        help=f"policies (default: {' '.join(TABLE_IV_POLICIES)}; missing ones are skipped)",
    )
    q.add_argument("--seed", type=int_at_least(0), default=0)
    q.add_argument(
        "--lead",
        type=_nonneg_float,
        default=0.0,
        help="command prediction lead (s) of the safety layer in every test (default 0: off)",
    )
    q.add_argument(
        "--auto-lead",
        action="store_true",
        help="the self-tuning lead in every test (SafetyConfig.auto_lead; starts from --lead)",
    )
    q.add_argument(
        "--leash",
        type=_nonneg_float,
        default=0.0,
        help="goal leash (rad) of the safety layer in every test (default 0: off)",
    )
    q.add_argument(
        "--stall-release",
        type=_nonneg_float,
        default=0.0,
        metavar="R",
        help="stall release (rad) of the safety layer in every test (default 0: off; SafetyConfig.stall_release)",
    )
    q.add_argument(
        "--out",
        type=Path,
        default=None,
        help="JSON file (default data/results/table4_telemanipulation.json, "
        "table4_telemanipulation_lead<S>[_leash<R>][_release<R>].json with --lead/--leash/--stall-release, "
        "_leadauto with --auto-lead)",
    )
    q.add_argument(
        "--merge",
        action="store_true",
        help="re-measure only --policies in the existing JSON (same tests, seconds, seed, sensors, lead, "
        "leash and release) and keep its other rows",
    )
    q.add_argument(
        "--markdown-only",
        action="store_true",
        help="run nothing: render data/results/table4_telemanipulation*.json into table4_telemanipulation.md",
    )
    q.set_defaults(func=_cmd_table)


def _cmd_teleop(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError, emit_json, summary_stream
    from efold_lib.policies import PolicyLoadError, load_policy
    from efold_lib.teleop.measure import run_session
    from efold_lib.teleop.safety import SafetyLayer
    from efold_lib.teleop.sources import SourceError

    if args.source == "csv" and args.csv is None:
        raise CliError("--source csv needs --csv FILE")
    if args.csv is not None and args.source != "csv":
        raise CliError(f"--csv is only used with --source csv (got --source {args.source})")
    try:
        policy = load_policy(args.policy)
    except (PolicyLoadError, OSError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    try:
        m = run_session(
            args.source,
            policy,
            seconds=args.seconds,
            seed=args.seed,
            realtime=args.realtime,
            csv=args.csv,
            log=args.log,
            device=args.device,
            safety=SafetyLayer(
                max_rate=args.max_rate,
                lead_s=args.lead,
                leash=args.leash,
                auto_lead=args.auto_lead,
                stall_release=args.stall_release,
            ),
            max_records=max(1, int(round(args.keep_seconds / 0.04))),
        )
    except SourceError as exc:
        raise CliError(str(exc)) from None
    except (OSError, ValueError) as exc:
        if args.log is not None and str(args.log) in str(exc):
            raise CliError(str(exc).splitlines()[0]) from None
        raise
    m["policy"] = args.policy
    if args.json is not None:
        emit_json(m, args.json)
    keys = (
        "source",
        "policy",
        "steps",
        "loop_ms_p50",
        "loop_ms_p99",
        "overruns",
        "mse",
        "saturation_pct",
        "latency_steps",
        "latency_s",
        "dropped",
        "tipped",
        "hold_events",
    )
    print(json.dumps({k: _round(m.get(k)) for k in keys}), file=summary_stream(args.json))
    if m.get("dropped"):
        print("the block was dropped: the loop stopped", file=sys.stderr)
    elif m.get("tipped"):
        print("the block turned over on the palm: the loop stopped", file=sys.stderr)
    if m.get("fresh_pct") == 0.0:
        print(f"warning: the {args.source} source delivered no data; the hand held still", file=sys.stderr)
    return 0


def _round(x: Any) -> Any:
    if isinstance(x, float):
        return round(x, 5) if math.isfinite(x) else None
    return x


def _cmd_table(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError
    from efold_lib.policies import PolicyLoadError
    from efold_lib.teleop.measure import TABLE_IV_DEFAULT, MergeError, table_iv, table_iv_path, write_table_iv_markdown

    if args.markdown_only:
        try:
            print(f"written: {write_table_iv_markdown()}")
        except (OSError, ValueError, KeyError) as exc:
            raise CliError(f"cannot render Table IV: {str(exc).splitlines()[0]}") from None
        return 0

    try:
        res = table_iv(
            tests=args.tests,
            seconds=args.seconds,
            sensors=args.sensors,
            policies=args.policies,
            seed=args.seed,
            out=args.out or table_iv_path(args.lead, args.leash, args.auto_lead, args.stall_release),
            lead_s=args.lead,
            leash=args.leash,
            auto_lead=args.auto_lead,
            stall_release=args.stall_release,
            merge=args.merge,
            progress=lambda s: print(s, file=sys.stderr, flush=True),
        )
    except (PolicyLoadError, FileNotFoundError, MergeError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    for key, cell in res["cells"].items():
        print(
            f"{key:24s} mse {cell['mse']['mean']:.4f} +- {cell['mse']['std']:.4f} rad^2  "
            f"vs operator {cell['mse_operator']['mean']:.4f}  "
            f"sat {cell['saturation_pct']['mean']:.2f} %  drops {cell['drops']}/{args.tests}  "
            f"tipped {cell['tips']}/{args.tests}  "
            f"lag {cell['latency_s']['mean']:.3f} s  p99 {cell['loop_ms_p99']['mean']:.2f} ms"
        )
    for name, why in res["missing_policies"].items():
        print(f"skipped policy {name}: {why}", file=sys.stderr)
    print(f"written: {res['path']}")
    if args.out is None or Path(args.out).resolve().parent == TABLE_IV_DEFAULT.parent.resolve():
        print(f"written: {write_table_iv_markdown()}")
    return 0
