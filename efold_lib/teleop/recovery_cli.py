"""``recovery-states`` and ``recovery-test``: the tipped-block state banks and the recovery test from them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from efold_lib.teleop.recovery import RECOVERY_DIR, TEST_OPERATORS, TRAIN_OPERATORS


def add_cli_commands(sub: argparse._SubParsersAction) -> None:
    from efold_lib.cli import int_at_least, nonneg_float, positive_float

    p = sub.add_parser(
        "recovery-states",
        help="collect the simulator states at tipped spells of stand-in operator sessions into a state bank (.npz)",
    )
    p.add_argument("--policy", default="best", help="the policy behind the safety layer in the sessions")
    p.add_argument("--sensors", nargs="+", choices=("imu", "camera", "script"), default=["imu", "camera"])
    p.add_argument(
        "--operators",
        nargs=2,
        type=int_at_least(0),
        metavar=("START", "STOP"),
        default=list(TRAIN_OPERATORS),
        help=f"operator seeds [START, STOP) (default {TRAIN_OPERATORS[0]} {TRAIN_OPERATORS[1]}, the training bank's; "
        f"the test bank's are {TEST_OPERATORS[0]} {TEST_OPERATORS[1]})",
    )
    p.add_argument("--seconds", type=positive_float, default=30.0, help="control time per session (s)")
    p.add_argument("--no-auto-lead", dest="auto_lead", action="store_false", help="without the self-tuning lead")
    p.add_argument("--tipped-deg", type=positive_float, default=None, help="tilt above which a step is tipped (deg)")
    p.add_argument("--min-spell", type=nonneg_float, default=0.4, help="shortest tipped spell kept (s)")
    p.add_argument("--every", type=int_at_least(1), default=2, help="keep every N-th step of a kept spell")
    p.add_argument("--out", type=Path, required=True, help="the bank file to write (.npz)")
    p.set_defaults(func=_cmd_states)

    p = sub.add_parser("recovery-test", help="start one trial per state of a bank and hold its goal: who recovers")
    p.add_argument("--states", type=Path, required=True, help="a state bank written by recovery-states")
    p.add_argument("--policies", nargs="+", default=["best", "efold-authors"], help="the first is the reference")
    p.add_argument("--steps", type=int_at_least(2), default=100, help="control steps per trial")
    p.add_argument("--out", type=Path, default=None, help=f"result JSON (default {RECOVERY_DIR}/<bank name>.json)")
    p.set_defaults(func=_cmd_test)


def _cmd_states(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError
    from efold_lib.metrics import TIPPED_DEG
    from efold_lib.policies import PolicyLoadError
    from efold_lib.sim_state import save_bank
    from efold_lib.teleop.recovery import collect_states

    start, stop = args.operators
    if stop <= start:
        raise CliError(f"--operators needs START < STOP, got {start} {stop}")
    if args.out.suffix != ".npz":
        raise CliError(f"--out must be a .npz file, got {args.out}")
    try:
        bank = collect_states(
            args.policy,
            sensors=args.sensors,
            operators=range(start, stop),
            seconds=args.seconds,
            auto_lead=args.auto_lead,
            tipped_deg=TIPPED_DEG if args.tipped_deg is None else args.tipped_deg,
            min_spell_s=args.min_spell,
            every=args.every,
            progress=lambda s: print(s, file=sys.stderr, flush=True),
        )
    except (PolicyLoadError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    save_bank(bank, args.out)
    print(f"written: {args.out} ({len(bank)} states from {bank.meta['sessions']} sessions)")
    return 0


def _cmd_test(args: argparse.Namespace) -> int:
    from efold_lib.cli import CliError
    from efold_lib.env import make_env
    from efold_lib.policies import PolicyLoadError
    from efold_lib.sim_state import StateBankError, load_bank
    from efold_lib.teleop.recovery import recovery_markdown, recovery_test, write_recovery

    env = make_env()
    nq, nv = env.model.nq, env.model.nv
    env.close()
    try:
        bank = load_bank(args.states, nq, nv)
    except StateBankError as exc:
        raise CliError(str(exc)) from None
    if len(bank) == 0:
        raise CliError(f"{args.states} holds no states")
    results = []
    for name in args.policies:
        try:
            results.append(recovery_test(name, bank, steps=args.steps))
        except PolicyLoadError as exc:
            raise CliError(str(exc).splitlines()[0]) from None
    out = args.out or RECOVERY_DIR / f"{args.states.stem}.json"
    write_recovery(results, out, str(args.states), bank.meta)
    print(recovery_markdown(results), end="")
    print(f"written: {out}")
    return 0
