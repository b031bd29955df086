"""Append-only run logs of teleoperation sessions, and their loader.

Every :class:`~efold_lib.teleop.loop.TeleopLoop` run can append to one log file. Two formats,
chosen by the file's suffix:

* ``.jsonl`` (default for other suffixes too): one JSON object per line. A run starts with
  ``{"type": "run", "run": ID, "started": ISO time, "meta": {...}}``; each control step is
  ``{"type": "step", "run": ID, "step", "t", "source", "raw", "goal", "angle", "true_angle",
  "saturation", "hold", "estop", "compute_ms", "events"}``; events outside a step (e-stop pressed
  while paused, reset) are ``{"type": "event", "run": ID, "t", "events"}``.
* ``.csv``: a header line :data:`CSV_COLUMNS`, then one row per step or event (``kind`` column
  ``step``/``event``); the start of a run is a comment line ``# run ID {json meta}``.

Columns: ``t`` control time (s), ``raw`` the command as received (a number, or the text of a
rejected non-number), ``goal`` the filtered goal sent to the policy (rad), ``angle`` the robot
block's angle after the step (rad, continuous), ``true_angle`` the operator block's true angle
when known (rad), ``saturation`` the fraction of the 20 actuator commands with ``|a| >= 0.99``,
``hold``/``estop`` 0/1, ``compute_ms`` the step's compute time, ``events`` ``;``-separated
(``hold: ...``, ``resume``, ``reject: ...``, ``switch: a -> b``, ``estop``, ``drop``, ...).

The file is flushed at least every ``flush_s`` seconds of wall time (default 1 s) and every
``flush_steps`` steps (default 25, one second of control time), and at once on any event, so a
crash loses at most a second. A torn last line (a crash mid-write) is skipped by the loader.
:func:`load_run_log` replays a log into arrays.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
import uuid
from collections.abc import Callable, Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.teleop.sources import finite_number as _num

__all__ = ["CSV_COLUMNS", "RunLog", "load_run_log"]

CSV_COLUMNS: tuple[str, ...] = (
    "run",
    "kind",
    "step",
    "t",
    "source",
    "raw",
    "goal",
    "angle",
    "true_angle",
    "saturation",
    "hold",
    "estop",
    "compute_ms",
    "events",
)
_NUMERIC = ("step", "t", "goal", "angle", "true_angle", "saturation", "hold", "estop", "compute_ms")


def _raw_field(raw: Any) -> Any:
    """A JSON/CSV-safe form of a raw command: a finite number stays a number, anything else becomes text."""
    if isinstance(raw, (int, float, np.integer, np.floating)) and not isinstance(raw, (bool, np.bool_)):
        v = float(raw)
        return v if math.isfinite(v) else repr(v)
    if isinstance(raw, str):
        return raw if not _looks_numeric(raw) else f"str:{raw}"
    return repr(raw)[:80]


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class RunLog:
    """Appends one teleoperation run to ``path`` (see the module docstring for the format).

    Args:
        path: log file (created with its folders; appended to when it exists).
        meta: JSON-able description of the run (source, policy, seed...).
        flush_s: flush when this much wall time passed since the last flush (s).
        flush_steps: flush after this many rows.
        clock: wall clock for ``flush_s`` (default ``time.monotonic``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        meta: dict[str, Any] | None = None,
        flush_s: float = 1.0,
        flush_steps: int = 25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.format = "csv" if self.path.suffix.lower() == ".csv" else "jsonl"
        self.flush_s = float(flush_s)
        self.flush_steps = int(flush_steps)
        self.clock = clock
        self.run_id = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:6]
        self.rows = 0
        self.flushes = 0
        self._pending = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new and self.format == "csv":
            with open(self.path, encoding="utf-8") as fh:
                header = fh.readline().strip()
            if header != ",".join(CSV_COLUMNS):
                raise ValueError(f"{self.path}: not a teleop CSV log (header {header[:60]!r}); use another file")
        self._fh = open(self.path, "a", encoding="utf-8", newline="")
        self._csv = csv.writer(self._fh) if self.format == "csv" else None
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        meta = _jsonable(dict(meta or {}))
        if self.format == "csv":
            if new:
                self._fh.write(",".join(CSV_COLUMNS) + "\n")
            self._fh.write(f"# run {self.run_id} " + json.dumps({"started": started, **meta}) + "\n")
        else:
            self._fh.write(json.dumps({"type": "run", "run": self.run_id, "started": started, "meta": meta}) + "\n")
        self._last_flush = self.clock()
        self.flush()

    # ------------------------------------------------------------------ writing
    def write_step(
        self,
        step: int,
        t: float,
        source: str,
        raw: Any,
        goal: float,
        angle: float,
        true_angle: float | None = None,
        saturation: float | None = None,
        hold: bool = False,
        estop: bool = False,
        compute_ms: float | None = None,
        events: Iterable[str] = (),
    ) -> None:
        """Append one control step."""
        ev = [str(e) for e in events]
        row = {
            "step": int(step),
            "t": _num(t),
            "source": str(source),
            "raw": _raw_field(raw),
            "goal": _num(goal),
            "angle": _num(angle),
            "true_angle": _num(true_angle),
            "saturation": _num(saturation),
            "hold": int(bool(hold)),
            "estop": int(bool(estop)),
            "compute_ms": _num(compute_ms),
            "events": ev,
        }
        self._write("step", row, urgent=bool(ev))

    def write_event(self, t: float | None, events: Iterable[str], source: str = "") -> None:
        """Append events that happened outside a control step (flushed at once)."""
        row = {
            "step": None,
            "t": _num(t),
            "source": source,
            "raw": None,
            "goal": None,
            "angle": None,
            "true_angle": None,
            "saturation": None,
            "hold": None,
            "estop": None,
            "compute_ms": None,
            "events": [str(e) for e in events],
        }
        self._write("event", row, urgent=True)

    def _write(self, kind: str, row: dict[str, Any], urgent: bool) -> None:
        if self._fh.closed:
            raise ValueError(f"{self.path}: the run log is closed")
        if self._csv is not None:
            vals = []
            for c in CSV_COLUMNS:
                if c == "run":
                    vals.append(self.run_id)
                elif c == "kind":
                    vals.append(kind)
                elif c == "events":
                    vals.append(";".join(e.replace(";", ",") for e in row["events"]))
                else:
                    v = row[c]
                    vals.append("" if v is None else (repr(v) if isinstance(v, float) else v))
            self._csv.writerow(vals)
        else:
            self._fh.write(json.dumps({"type": kind, "run": self.run_id, **row}) + "\n")
        self.rows += 1
        self._pending += 1
        if urgent or self._pending >= self.flush_steps or self.clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Push buffered rows to the operating system."""
        if not self._fh.closed:
            self._fh.flush()
            self.flushes += 1
            self._pending = 0
            self._last_flush = self.clock()

    def close(self) -> None:
        """Flush, sync to disk and close (idempotent)."""
        if not self._fh.closed:
            self.flush()
            try:
                os.fsync(self._fh.fileno())
            except OSError:
                pass
            self._fh.close()

    @property
    def closed(self) -> bool:
        return self._fh.closed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001 - a log that cannot be written must not stop the loop
            pass


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return _jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else repr(x)
    if isinstance(x, (int, str, bool)) or x is None:
        return x
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return repr(x)


# ---------------------------------------------------------------------------- loading
def _read_rows(path: Path) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """All step/event rows as dicts, and the runs' metadata, in file order (torn lines skipped)."""
    text = path.read_text(encoding="utf-8")
    rows: list[dict[str, Any]] = []
    runs: dict[str, dict[str, Any]] = {}
    if path.suffix.lower() == ".csv":
        lines = text.splitlines()
        if not lines or lines[0].strip() != ",".join(CSV_COLUMNS):
            raise ValueError(f"{path}: not a teleop CSV log")
        body = []
        for line in lines[1:]:
            if line.startswith("# run "):
                parts = line[6:].split(" ", 1)
                try:
                    runs[parts[0]] = json.loads(parts[1]) if len(parts) > 1 else {}
                except json.JSONDecodeError:
                    runs[parts[0]] = {}
            elif line.strip():
                body.append(line)
        for rec in csv.reader(io.StringIO("\n".join(body))):
            if len(rec) != len(CSV_COLUMNS):
                continue  # torn line
            row = dict(zip(CSV_COLUMNS, rec))
            out: dict[str, Any] = {
                "run": row["run"],
                "type": row["kind"],
                "source": row["source"],
                "raw": row["raw"],
                "events": [e for e in row["events"].split(";") if e],
            }
            for c in _NUMERIC:
                out[c] = float(row[c]) if row[c] not in ("",) else None
            rows.append(out)
    else:
        for line in text.splitlines():
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue  # torn line
            if obj.get("type") == "run":
                runs[obj["run"]] = {"started": obj.get("started"), **(obj.get("meta") or {})}
            elif obj.get("type") in ("step", "event"):
                rows.append(obj)
    return rows, runs


def load_run_log(path: str | os.PathLike[str], run: str | int | None = -1) -> dict[str, Any]:
    """Replay a run log into arrays.

    ``run``: a run id, an index into the runs in file order (default ``-1``, the last run), or ``None`` for
    all runs. Returns a dict: ``run`` (ids, one per step), ``step``, ``t``, ``goal``, ``angle``, ``true_angle``,
    ``saturation``, ``compute_ms`` (float arrays, NaN where absent), ``raw`` (float array, NaN for rejected
    non-numbers) and ``raw_text`` (list of the raw fields as written), ``hold``, ``estop`` (bool arrays),
    ``source`` (list), ``step_events`` (list of lists, per step), ``events`` (list of ``(t, text)`` of the whole
    selection, steps and out-of-step events), ``runs`` (the selected runs' metadata by id).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such run log")
    rows, runs = _read_rows(p)
    ids = list(runs) or list(dict.fromkeys(r["run"] for r in rows))
    if run is None:
        keep = set(ids)
    elif isinstance(run, int):
        if not ids:
            raise ValueError(f"{p}: the log holds no run")
        try:
            keep = {ids[run]}
        except IndexError:
            raise ValueError(f"{p}: run index {run} out of range ({len(ids)} runs)") from None
    else:
        if run not in ids:
            raise ValueError(f"{p}: no run {run!r}; runs: {ids}")
        keep = {run}
    sel = [r for r in rows if r.get("run") in keep]
    steps = [r for r in sel if r.get("type") == "step"]

    def col(name: str) -> np.ndarray:
        return np.array([np.nan if _num(r.get(name)) is None else float(r[name]) for r in steps], dtype=np.float64)

    raw_text = ["" if r.get("raw") is None else str(r.get("raw")) for r in steps]
    raw = np.array(
        [
            _num(r.get("raw"))
            if _num(r.get("raw")) is not None
            else (float(r["raw"]) if isinstance(r.get("raw"), str) and _looks_numeric(r["raw"]) else np.nan)
            for r in steps
        ],
        dtype=np.float64,
    )
    events = [(r.get("t"), e) for r in sel for e in (r.get("events") or [])]
    return {
        "run": [r["run"] for r in steps],
        "step": col("step"),
        "t": col("t"),
        "raw": raw,
        "raw_text": raw_text,
        "goal": col("goal"),
        "angle": col("angle"),
        "true_angle": col("true_angle"),
        "saturation": col("saturation"),
        "compute_ms": col("compute_ms"),
        "hold": np.array([bool(r.get("hold")) for r in steps], dtype=bool),
        "estop": np.array([bool(r.get("estop")) for r in steps], dtype=bool),
        "source": [r.get("source") for r in steps],
        "step_events": [list(r.get("events") or []) for r in steps],
        "events": events,
        "runs": {k: v for k, v in runs.items() if k in keep},
    }
