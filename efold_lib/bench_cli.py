"""``python -m efold_lib bench`` and ``soak``: the command line of :mod:`efold_lib.bench`.

``--json OUT`` writes the results as JSON (``-``: to stdout, and the human summary goes to stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from efold_lib.cli import CliError, emit_json, summary_stream

__all__ = ["add_cli_commands"]


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` and ``soak`` to ``python -m efold_lib``."""
    from efold_lib.bench import MEASUREMENTS

    p = sub.add_parser("bench", help="measure physics, env, policy, training and teleop costs in one run")
    p.add_argument("--json", default=None, metavar="OUT", help="write the results to this JSON file ('-': stdout)")
    p.add_argument("--markdown", type=Path, default=None, help="also write the Markdown table to this file")
    p.add_argument("--quick", action="store_true", help="a fifth of the timing budget (for CI)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help=f"only these: {', '.join(MEASUREMENTS)}")
    p.set_defaults(func=_cmd_bench)

    q = sub.add_parser("soak", help="long real-time teleoperation run: memory and loop timing over time")
    q.add_argument("--seconds", type=float, default=1800.0, help="control time of the run in s (default 1800)")
    q.add_argument(
        "--source", choices=("script", "imu", "camera"), default="camera", help="operator source (default camera)"
    )
    q.add_argument("--policy", default="efold-authors", help="policy name or path (default efold-authors)")
    q.add_argument("--sample", type=float, default=5.0, help="seconds of control time between samples (default 5)")
    q.add_argument("--fast", action="store_true", help="no real-time pacing")
    q.add_argument("--stop-on-drop", action="store_true", help="end the run at a drop (default: count it, reset)")
    q.add_argument("--json", default=None, metavar="OUT", help="write the results to this JSON file ('-': stdout)")
    q.set_defaults(func=_cmd_soak)


def _cmd_bench(args: argparse.Namespace) -> int:
    from efold_lib.bench import MEASUREMENTS, bench_markdown, run_bench

    if args.only:
        bad = [n for n in args.only if n not in MEASUREMENTS]
        if bad:
            raise CliError(f"unknown measurement(s) {', '.join(bad)}; choose from {', '.join(MEASUREMENTS)}")
    res = run_bench(quick=args.quick, only=args.only, progress=lambda s: print(s, file=sys.stderr))
    if args.json is not None:
        emit_json(res, args.json)
    md = bench_markdown(res)
    if args.markdown is not None:
        try:
            args.markdown.write_text(md, encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.markdown}: {exc.strerror or exc}") from None
    print(md, file=summary_stream(args.json))
    return 0


def _cmd_soak(args: argparse.Namespace) -> int:
    from efold_lib.soak import soak

    if not (math.isfinite(args.seconds) and args.seconds > 0) or not (math.isfinite(args.sample) and args.sample > 0):
        raise CliError("--seconds and --sample must be positive numbers")
    res = soak(
        args.seconds,
        args.source,
        args.policy,
        realtime=not args.fast,
        sample_s=args.sample,
        reset_on_drop=not args.stop_on_drop,
        progress=lambda s: print(s, file=sys.stderr),
    )
    if args.json is not None:
        emit_json(res, args.json)
    keys = (
        "steps",
        "loop_ms_p50",
        "loop_ms_p99",
        "overruns",
        "late_steps",
        "drops",
        "rss_mb_start",
        "rss_mb_end",
        "rss_growth_mb",
        "rss_growth_after_window_mb",
        "p50_first",
        "p50_last",
        "p50_drift",
        "dropped",
    )
    print(json.dumps({k: res.get(k) for k in keys}), file=summary_stream(args.json))
    return 0
