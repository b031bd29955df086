"""The common interface of all end-effect sensors: :class:`Reading`, :class:`Sensor`, and shared helpers."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from efold_lib.common import finite_or_none

__all__ = [
    "Reading",
    "Sensor",
    "SensorError",
    "DeviceError",
    "HoldLast",
    "Unwrapper",
    "SensorTrace",
    "record",
    "wrap",
]

TWO_PI = 2.0 * math.pi


class SensorError(ValueError):
    """A sensor was configured or called with invalid arguments."""


class DeviceError(RuntimeError):
    """A real device (camera, serial port, socket) is missing, busy or broke; the message says which and why."""


def wrap(x: float) -> float:
    """Map an angle (rad) to (-pi, pi]."""
    return math.pi - (math.pi - x) % TWO_PI


finite_float = finite_or_none
"""``float(value)`` if it is a finite real number, else ``None`` (never raises): :func:`efold_lib.common.finite_or_none`
by the name the sensors use."""


@dataclass(frozen=True)
class Reading:
    """One end-effect reading.

    Attributes:
        angle: z angle of the operator's block (rad), continuous (unwrapped: it may leave (-pi, pi]
            and a turn of 179 deg -> -179 deg is a +2 deg change). Always finite: a sensor that has
            nothing to report holds its last valid value (0.0 before the first one).
        valid: ``True`` when ``angle`` was measured for this reading; ``False`` when it is held
            (marker lost, no packet, rejected input).
        stale: ``True`` when the last valid measurement is older than the sensor's timeout (or there
            has been none): the held value should not be trusted to drive a robot.
        timestamp: time of the reading (s), on the clock the sensor was driven with (simulation time,
            the device's clock, or the host's monotonic clock).
        source: which sensor produced it (``"imu"``, ``"camera"``, ``"udp://127.0.0.1:5005"``, ...).
        extra: sensor-specific details (marker id and corners, bias estimate, counters, reason of an
            invalid reading under ``"reason"``).
    """

    angle: float
    valid: bool
    stale: bool
    timestamp: float
    source: str
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict (numpy arrays in ``extra`` become lists)."""

        def plain(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, (np.floating, np.integer, np.bool_)):
                return v.item()
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [plain(x) for x in v]
            return v

        return {
            "angle": self.angle,
            "valid": self.valid,
            "stale": self.stale,
            "timestamp": self.timestamp,
            "source": self.source,
            "extra": plain(self.extra),
        }


@runtime_checkable
class Sensor(Protocol):
    """Anything that turns the operator block's angle (simulation) or a device's data (real) into readings.

    ``read(true_angle, t)``: simulated sensors need both (the block's true angle in rad and the time in s,
    non-decreasing); real sources ignore ``true_angle`` and use their own clock when ``t`` is ``None``.
    So one control loop ``reading = sensor.read(operator_angle, t)`` works with either kind.
    """

    source: str

    def read(self, true_angle: float | None = None, t: float | None = None) -> Reading:  # pragma: no cover
        ...

    def rezero(self, angle: float = 0.0) -> None:  # pragma: no cover
        """Declare the block's current orientation to be ``angle`` (rad)."""
        ...

    def reset(self) -> None:  # pragma: no cover
        """Forget all state (unwrapping, held value, counters)."""
        ...


class Unwrapper:
    """Turns wrapped angles (rad) into a continuous one: each new value is put on the branch nearest the last.

    179 deg followed by -179 deg is a +2 deg step (unwrapped 181 deg). The first value is taken as given.
    """

    def __init__(self) -> None:
        self.last: float | None = None

    def __call__(self, wrapped: float) -> float:
        if self.last is None:
            self.last = float(wrapped)
        else:
            self.last = self.last + wrap(float(wrapped) - self.last)
        return self.last

    def reset(self) -> None:
        self.last = None


class HoldLast:
    """Builds readings that hold the last valid value when a measurement is missing.

    ``timeout_s``: age (s) of the last valid measurement beyond which readings are ``stale``.
    """

    def __init__(self, source: str, timeout_s: float) -> None:
        t = finite_float(timeout_s)
        if t is None or t < 0:
            raise SensorError(f"timeout_s must be a finite number >= 0, got {timeout_s!r}")
        self.source = source
        self.timeout_s = t
        self.reset()

    def reset(self) -> None:
        self.angle = 0.0
        self.t_valid: float | None = None
        self.last: Reading | None = None

    def valid(self, angle: float, t: float, **extra: Any) -> Reading:
        self.angle = float(angle)
        self.t_valid = float(t)
        self.last = Reading(self.angle, True, False, float(t), self.source, extra)
        return self.last

    def invalid(self, t: float, reason: str, **extra: Any) -> Reading:
        stale = self.t_valid is None or (t - self.t_valid) > self.timeout_s
        extra = {"reason": reason, "last_valid_t": self.t_valid, **extra}
        self.last = Reading(self.angle, False, bool(stale), float(t), self.source, extra)
        return self.last


@dataclass
class SensorTrace:
    """Readings of one sensor over a trajectory, as arrays (see :func:`record`).

    ``t`` (s), ``true`` (rad, the block's true angle), ``angle`` (rad, the readings), ``valid``, ``stale``
    (bool). ``error`` is ``angle - true`` (rad; NaN where the reading is invalid).
    """

    source: str
    t: np.ndarray
    true: np.ndarray
    angle: np.ndarray
    valid: np.ndarray
    stale: np.ndarray
    readings: list[Reading]

    @property
    def error(self) -> np.ndarray:
        return np.where(self.valid, self.angle - self.true, np.nan)

    def rms_error(self, since: float = 0.0) -> float:
        """RMS of the valid readings' error (rad) from time ``since`` (s) on."""
        e = self.error[(self.t >= since) & self.valid]
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def record(sensor: Sensor, true_angles: Iterable[float], dt: float, t0: float = 0.0) -> SensorTrace:
    """Read ``sensor`` once per ``dt`` seconds along ``true_angles`` (rad; e.g. ``goals.HumanLike(...).values(n)``).

    The ``k``-th reading is ``sensor.read(true_angles[k], t0 + k*dt)``.
    """
    true = np.asarray(list(true_angles), dtype=np.float64)
    if true.ndim != 1:
        raise SensorError("true_angles must be one-dimensional")
    ts = t0 + dt * np.arange(true.size)
    readings = [sensor.read(float(a), float(t)) for a, t in zip(true, ts)]
    return SensorTrace(
        source=getattr(sensor, "source", type(sensor).__name__),
        t=ts,
        true=true,
        angle=np.array([r.angle for r in readings], dtype=np.float64),
        valid=np.array([r.valid for r in readings], dtype=bool),
        stale=np.array([r.stale for r in readings], dtype=bool),
        readings=readings,
    )


def check_time(t: Any, last_t: float | None) -> tuple[float | None, str | None]:
    """Validate a read time: ``(t, None)`` when finite and not before ``last_t``, else ``(None, reason)``."""
    x = finite_float(t)
    if x is None:
        return None, f"time {t!r} is not a finite number"
    if last_t is not None and x < last_t:
        return None, f"time {x!r} is before the previous read at {last_t!r} (out of order)"
    return x, None
