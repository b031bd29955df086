"""``python -m efold_lib SUBCOMMAND``: the command-line face of the library.

Subcommands call the same functions as the notebooks. A bad argument or an
unreadable file exits with status 2 and one line on stderr, not a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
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
    from efold_lib.common import finite_or_none

    try:
        value = finite_or_none(float(text))
    except ValueError:
        value = None
    if value is None:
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
    """An option's text as an integer >= ``minimum`` (``None`` stays ``None``); else :class:`CliError` naming it."""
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


def _add_average(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("average", help="average the weights of several policies of one run (SWA) into a new policy")
    p.add_argument("policies", nargs="+", metavar="POLICY", help="policy directories or names, oldest first")
    p.add_argument("--out", type=Path, required=True, help="directory to write policy.safetensors + policy.json to")
    p.set_defaults(func=_cmd_average)


def _cmd_average(args: argparse.Namespace) -> int:
    from efold_lib.policies import (
        SAFETENSORS_NAME,
        PolicyLoadError,
        average_policies,
        file_sha256,
        load_policy,
        save_policy,
    )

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
    meta = {
        **last,
        "name": args.out.name,
        "checkpoint": "none: the average of the policies in averaged_from (each names its own run)",
        "averaged_from": sources,
        "averaging": "uniform weight average (SWA); first layer in raw-input coordinates, the last source's normaliser",
        "average_command": shlex.join(["python", "-m", "efold_lib", "average", "--out", str(args.out), *args.policies]),
    }
    save_policy(avg, args.out, meta)
    sha = file_sha256(args.out / SAFETENSORS_NAME)
    print(json.dumps({"out": str(args.out), "averaged": len(loaded), "sha256": sha}, indent=2))
    return 0


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_average]

COMMAND_MODULES = (
    "efold_lib.train_cli",
    "efold_lib.evaluation.cli",
    "efold_lib.sensors.cli",
    "efold_lib.teleop.cli",
    "efold_lib.teleop.recovery_cli",
    "efold_lib.pong.cli",
    "efold_lib.bench_cli",
)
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
