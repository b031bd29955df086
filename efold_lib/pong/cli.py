"""``python -m efold_lib pong`` (games headless) and ``python -m efold_lib pong-table`` (Table IV, Pong part)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from efold_lib.common import TABLE_IV_POLICIES


def _positive_float(text: str) -> float:
    from efold_lib.cli import positive_float

    return positive_float(text)


def _fraction(text: str) -> float:
    v = _positive_float(text)
    if v >= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return v


def _gain(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 1.0:  # also refuses NaN
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return v


def _feedback(args: argparse.Namespace) -> float:
    from efold_lib.pong.player import DEFAULT_FEEDBACK_GAIN

    return DEFAULT_FEEDBACK_GAIN if args.feedback_gain is None else args.feedback_gain


def _game_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ball-speed", type=_positive_float, default=None, help="field heights per second (default 0.4)")
    p.add_argument("--paddle-size", type=_fraction, default=None, help="paddle length in field heights (default 0.2)")
    p.add_argument(
        "--range",
        dest="range_rad",
        type=_positive_float,
        default=None,
        help="joystick: block angle (rad) that puts the paddle at a wall (default 1.0)",
    )
    p.add_argument("--deadband", type=float, default=None, help="joystick dead-band (rad, default 0.02)")
    p.add_argument(
        "--feedback-gain",
        type=_gain,
        default=None,
        help="stand-in player's correction by eye per look, in [0, 1] (default 0: open loop)",
    )


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    from efold_lib.cli import int_at_least

    p = sub.add_parser("pong", help="play Pong with the stand-in player: direct or telemanipulated control")
    p.add_argument("--control", choices=("direct", "telemanipulated"), default="telemanipulated")
    p.add_argument("--sensor", choices=("imu", "camera", "none"), default="camera")
    p.add_argument("--policy", default="efold-authors", help="policy name or path (telemanipulated play)")
    p.add_argument("--games", type=int_at_least(1), default=5)
    p.add_argument("--seed", type=int_at_least(0), default=0, help="game i uses seed + i (same seeds in both modes)")
    _game_args(p)
    p.add_argument(
        "--json",
        default=None,
        metavar="OUT",
        help="write {games: [...], totals: {...}} to this JSON file ('-': stdout)",
    )
    p.set_defaults(func=_cmd_pong)

    q = sub.add_parser("pong-table", help="Table IV (Pong part): direct vs telemanipulated, sensors x policies")
    q.add_argument("--games", type=int_at_least(1), default=5)
    q.add_argument("--sensors", nargs="+", choices=("imu", "camera", "none"), default=["imu", "camera"])
    q.add_argument(
        "--policies",
        nargs="+",
        default=list(TABLE_IV_POLICIES),
        help=f"policies (default: {' '.join(TABLE_IV_POLICIES)}; missing ones are skipped)",
    )
    q.add_argument("--seed", type=int_at_least(0), default=0)
    _game_args(q)
    q.add_argument("--out", type=Path, default=None, help="JSON file (default data/results/table4_pong.json)")
    q.set_defaults(func=_cmd_table)


def _config(args: argparse.Namespace) -> tuple[Any, Any]:
    from efold_lib.cli import CliError
    from efold_lib.pong.game import Joystick, PongConfig

    kw: dict[str, Any] = {}
    if args.ball_speed is not None:
        kw["ball_speed"] = args.ball_speed
    if args.paddle_size is not None:
        kw["paddle_size"] = args.paddle_size
    jkw: dict[str, Any] = {}
    if args.range_rad is not None:
        jkw["range_rad"] = args.range_rad
    if args.deadband is not None:
        jkw["deadband_rad"] = args.deadband
    try:
        cfg = PongConfig(**kw)
        js = Joystick(paddle_size=cfg.paddle_size, **jkw)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return cfg, js


def _load(policy: str) -> None:
    from efold_lib.cli import CliError
    from efold_lib.policies import PolicyLoadError, load_policy

    try:
        load_policy(policy)
    except (PolicyLoadError, FileNotFoundError, OSError, ValueError) as exc:
        raise CliError(f"cannot load policy {policy!r}: {str(exc).splitlines()[0] if str(exc) else exc}") from None


def _cmd_pong(args: argparse.Namespace) -> int:
    from efold_lib.cli import emit_json, summary_stream
    from efold_lib.pong.match import play_games

    cfg, js = _config(args)
    if args.control == "telemanipulated":
        _load(args.policy)
    res = play_games(
        args.control,
        args.sensor,
        args.policy,
        args.games,
        args.seed,
        cfg,
        js,
        progress=lambda s: print(s, file=sys.stderr),
        feedback_gain=_feedback(args),
    )
    res = {
        "control": args.control,
        "sensor": args.sensor,
        "policy": args.policy if args.control == "telemanipulated" else None,
        "seed": args.seed,
        "game": cfg.to_dict(),
        "feedback_gain": _feedback(args),
        **res,
    }
    if args.json is not None:
        emit_json(res, args.json)
    print(json.dumps(res["totals"]), file=summary_stream(args.json))
    return 0


def _cmd_table(args: argparse.Namespace) -> int:
    from efold_lib.pong.match import PONG_TABLE_DEFAULT, pong_markdown, pong_table

    cfg, js = _config(args)
    res = pong_table(
        args.games,
        args.sensors,
        args.policies,
        args.seed,
        args.out or PONG_TABLE_DEFAULT,
        cfg,
        js,
        progress=lambda s: print(s, file=sys.stderr),
        feedback_gain=_feedback(args),
    )
    print(pong_markdown(res))
    return 0
