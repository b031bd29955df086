"""Human-online teleoperation: the 25 Hz loop operator -> sensor -> goal -> safety -> policy -> sim -> view.

Pieces (all importable from ``efold_lib.teleop``):

* :class:`StandInOperator` (:mod:`.operator`) -- a scripted, seeded, human-like operator: ~0.2 s
  reaction, minimum-jerk moves, tremor, occasional holds; chases a ``target`` when given one.
* Sources (:mod:`.sources`) -- :class:`SliderSource` (ipywidgets slider or any ``.value``),
  :class:`OperatorSource` (stand-in, direct), :class:`SensorSource` (simulated IMU / ArUco camera of
  :mod:`efold_lib.sensors` on top of an operator), :class:`DeviceSource` (webcam, IMU stream),
  :class:`CsvSource`; :func:`make_source` by name.
* :class:`SafetyLayer` (:mod:`.safety`) -- rejects bad commands, HOLDs on stale data, unwraps,
  rate-limits, bumpless source switching, latching emergency stop.
* :class:`TeleopLoop` (:mod:`.loop`) -- the loop with an injectable clock (:class:`FakeClock` in tests),
  per-step compute timing (p50/p99, overruns of the 40 ms budget), headless :meth:`TeleopLoop.run`
  and the asyncio :meth:`TeleopLoop.run_async`.
* :class:`RunLog` / :func:`load_run_log` (:mod:`.runlog`) -- append-only CSV/JSONL run logs, flushed at least
  every second, and their replay into arrays.
* :func:`run_session`, :func:`table_iv` (:mod:`.measure`) -- headless sessions and the paper's Table IV
  (telemanipulation part).
* :class:`TeleopApp` (:mod:`.ui`, needs ipywidgets) -- the JupyterLab app: slider operator, source
  dropdown, Start/Stop/E-stop/Reset, live view of the hand, strip chart, status line.

CLI: ``python -m efold_lib teleop --source script|imu|camera|csv|webcam|imu-stream --policy NAME
--seconds S [--csv FILE] [--log FILE] [--realtime|--fast] --json OUT`` and ``python -m efold_lib teleop-table``.
"""

from __future__ import annotations

from typing import Any

from efold_lib.teleop.loop import FakeClock, MonotonicClock, StepRecord, TeleopLoop, session_metrics
from efold_lib.teleop.measure import TABLE_IV_DEFAULT, run_session, table_iv, write_json
from efold_lib.teleop.operator import StandInOperator
from efold_lib.teleop.runlog import RunLog, load_run_log
from efold_lib.teleop.safety import SafetyConfig, SafetyLayer, SafetyOutput, validate_command
from efold_lib.teleop.sources import (
    SOURCE_KINDS,
    Command,
    CsvSource,
    DeviceSource,
    OperatorSource,
    SensorSource,
    SliderSource,
    SourceError,
    make_source,
)

__all__ = [
    "SOURCE_KINDS",
    "TABLE_IV_DEFAULT",
    "Command",
    "CsvSource",
    "DeviceSource",
    "FakeClock",
    "MonotonicClock",
    "OperatorSource",
    "RunLog",
    "SafetyConfig",
    "SafetyLayer",
    "SafetyOutput",
    "SensorSource",
    "SliderSource",
    "SourceError",
    "StandInOperator",
    "StepRecord",
    "TeleopLoop",
    "load_run_log",
    "make_source",
    "run_session",
    "session_metrics",
    "table_iv",
    "validate_command",
    "write_json",
]


def __getattr__(name: str) -> Any:
    if name in ("TeleopApp", "webcam_available"):  # ipywidgets only when asked for
        from efold_lib.teleop import ui

        return getattr(ui, name)
    raise AttributeError(f"module 'efold_lib.teleop' has no attribute {name!r}")
