"""Operator sources: where the end-effect command of each control step comes from.

A source answers ``read(t) -> Command`` once per control step (``t``: control time, s). The
command's ``value`` is passed on *unvalidated* (the :class:`~efold_lib.teleop.safety.SafetyLayer`
rejects garbage); ``fresh`` says it is a new measurement, ``stale`` that the source's own data is
too old to trust.

=====================  =========================================================================
source                 what
=====================  =========================================================================
:class:`SliderSource`  the value of a slider (anything with ``.value``: an ipywidgets
                       ``FloatSlider`` or a plain object): the operator's block angle, read directly
:class:`OperatorSource` a :class:`~efold_lib.teleop.operator.StandInOperator` read directly
                       (no sensor): ``--source script``
:class:`SensorSource`  a simulated sensor (``efold_lib.sensors``: IMU, ArUco camera) on top of an
                       operator (stand-in or slider): the operator's true angle goes through the
                       sensor model
:class:`DeviceSource`  a real device sensor (webcam with a printed marker, IMU stream): it ignores
                       the operator and reads its own clock
:class:`CsvSource`     a recorded goal file (``goals.load_csv``), one angle per 0.04 s step;
                       stale after its end
=====================  =========================================================================

:func:`make_source` builds any of them by name (``"slider"``, ``"script"``, ``"imu"``,
``"camera"``, ``"csv"``, ``"webcam"``, ``"imu-stream"``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from efold_lib.common import finite_or_none
from efold_lib.goals import DT

__all__ = [
    "SOURCE_KINDS",
    "Command",
    "CsvSource",
    "DeviceSource",
    "OperatorSource",
    "SensorSource",
    "SliderSource",
    "Source",
    "SourceError",
    "make_camera_sensor",
    "make_device_sensor",
    "make_imu_sensor",
    "make_source",
    "true_angle_of",
]

SOURCE_KINDS: tuple[str, ...] = ("slider", "script", "imu", "camera", "csv", "webcam", "imu-stream")

#: The simulated camera of the teleoperation loop: 240x240 (a 60 px marker), 2x supersampled, keeps frame
#: synthesis plus ArUco detection near 2 ms on an idle core (a 640x480 frame costs 15-45 ms here, up to more
#: than a control period).
TELEOP_CAMERA = {"width": 240, "height": 240, "px_per_mm": 1.5, "supersample": 2}


class SourceError(ValueError):
    """A source could not be built (bad argument, missing file, device absent)."""


@dataclass
class Command:
    """One step's command from a source (angles in rad, times in s)."""

    value: Any
    """The commanded angle as received: anything (the safety layer validates it)."""
    fresh: bool
    """A new measurement this step (not a held value)."""
    stale: bool
    """The source says its data is too old to trust."""
    t: float
    """Control time of the read."""
    source: str
    true_angle: float | None = None
    """The operator block's true angle, when the simulation knows it."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Source details (a sensor's reading under ``"reading"``, reasons of invalid readings...)."""


@runtime_checkable
class Source(Protocol):
    name: str

    def read(self, t: float) -> Command:  # pragma: no cover - protocol
        ...

    def reset(self) -> None:  # pragma: no cover - protocol
        ...


def true_angle_of(operator: Any, t: float) -> Any:
    """The operator's block angle at ``t``: ``operator.angle(t)`` (a stand-in), ``operator.value`` (a slider)
    or ``operator(t)`` (a callable of time). Returned as is (possibly garbage from a slider)."""
    angle = getattr(operator, "angle", None)
    if callable(angle):
        return angle(t)
    if hasattr(operator, "value"):
        return operator.value
    if callable(operator):
        return operator(t)
    raise SourceError(f"operator {operator!r} has neither .angle(t), .value nor __call__")


finite_number = finite_or_none
"""``float(x)`` for a finite real number; ``None`` for None, bool, str, bytes, NaN, inf or junk (never raises):
:func:`efold_lib.common.finite_or_none` by the name the teleoperation code uses."""


class SliderSource:
    """Reads ``slider.value`` every step: always fresh (a slider that is not moved is an operator holding still)."""

    def __init__(self, slider: Any, name: str = "slider") -> None:
        if not hasattr(slider, "value"):
            raise SourceError(f"a slider source needs an object with .value, got {type(slider).__name__}")
        self.slider = slider
        self.name = name

    def read(self, t: float) -> Command:
        v = self.slider.value
        return Command(v, True, False, float(t), self.name, finite_number(v))

    def reset(self) -> None:
        pass


class OperatorSource:
    """Reads a stand-in operator's (or any callable's) true angle directly, no sensor: always fresh."""

    def __init__(self, operator: Any, name: str = "script") -> None:
        self.operator = operator
        self.name = name

    def read(self, t: float) -> Command:
        v = true_angle_of(self.operator, t)
        return Command(v, True, False, float(t), self.name, finite_number(v))

    def reset(self) -> None:
        if hasattr(self.operator, "reset"):
            self.operator.reset()


class SensorSource:
    """A simulated sensor on top of an operator: ``sensor.read(true_angle, t)`` -> command.

    ``calibrate_s > 0``: call ``sensor.calibrate(calibrate_s)`` (a gyro's bias estimate, block held still) now and
    after every :meth:`reset`.

    ``fresh`` is the reading's ``valid`` flag and a new sample (a camera between frames returns its previous
    reading with ``extra["new"] = False``: not fresh); ``stale`` is the reading's ``stale``.
    """

    def __init__(self, sensor: Any, operator: Any, name: str | None = None, calibrate_s: float = 0.0) -> None:
        if not callable(getattr(sensor, "read", None)):
            raise SourceError(f"sensor {sensor!r} has no read(true_angle, t)")
        self.sensor = sensor
        self.operator = operator
        self.name = name or getattr(sensor, "source", type(sensor).__name__)
        self.calibrate_s = float(calibrate_s)
        if self.calibrate_s > 0:
            sensor.calibrate(self.calibrate_s)

    def read(self, t: float) -> Command:
        true = true_angle_of(self.operator, t)
        r = self.sensor.read(true, float(t))
        fresh = bool(r.valid) and r.extra.get("new", True) is not False
        return Command(
            r.angle,
            fresh,
            bool(r.stale),
            float(t),
            self.name,
            finite_number(true),
            {"reading": r, "reason": r.extra.get("reason"), "rate": r.extra.get("rate") if fresh else None},
        )

    def reset(self) -> None:
        if hasattr(self.operator, "reset"):
            self.operator.reset()
        self.sensor.reset()  # a gyro forgets its bias calibration here: calibrate again (block held still)
        if self.calibrate_s > 0:
            self.sensor.calibrate(self.calibrate_s)


class DeviceSource:
    """A real device sensor (webcam + marker, IMU stream): ``sensor.read(None, None)`` on its own clock."""

    def __init__(self, sensor: Any, name: str | None = None) -> None:
        if not callable(getattr(sensor, "read", None)):
            raise SourceError(f"device {sensor!r} has no read()")
        self.sensor = sensor
        self.name = name or getattr(sensor, "source", type(sensor).__name__)

    def read(self, t: float) -> Command:
        r = self.sensor.read(None, None)
        fresh = bool(r.valid) and r.extra.get("new", True) is not False
        return Command(
            r.angle,
            fresh,
            bool(r.stale),
            float(t),
            self.name,
            None,
            {
                "reading": r,
                "reason": r.extra.get("reason"),
                "device_t": r.timestamp,
                "rate": r.extra.get("rate") if fresh else None,
            },
        )

    def reset(self) -> None:
        self.sensor.reset()

    def close(self) -> None:
        if hasattr(self.sensor, "close"):
            self.sensor.close()


class CsvSource:
    """Replays a goal CSV (``step,goal_rad``, one angle per 0.04 s step, see :func:`efold_lib.goals.load_csv`).

    Step ``k = round(t / DT)`` gives the ``k``-th value; past the end the last value is held and marked
    ``stale`` (the recording stopped updating), so the safety layer HOLDs. ``loop=True`` starts over instead.
    """

    def __init__(self, path_or_values: Any, loop: bool = False, name: str = "csv") -> None:
        from efold_lib import goals

        if isinstance(path_or_values, (str, os.PathLike)):
            self.path = os.fspath(path_or_values)
            try:
                rec = goals.load_csv(self.path)
            except FileNotFoundError:
                raise SourceError(f"{self.path}: no such file") from None
            except (ValueError, OSError) as exc:
                raise SourceError(str(exc).splitlines()[0]) from None
        else:
            self.path = None
            rec = path_or_values if isinstance(path_or_values, goals.Recorded) else goals.Recorded(path_or_values)
        self.values = rec.samples
        self.loop = bool(loop)
        self.name = name

    def __len__(self) -> int:
        return int(self.values.size)

    def read(self, t: float) -> Command:
        k = int(round(float(t) / DT))
        n = self.values.size
        if self.loop:
            k %= n
        if k < n:
            v = float(self.values[k])
            return Command(v, True, False, float(t), self.name, v, {"index": k})
        v = float(self.values[-1])
        return Command(v, False, True, float(t), self.name, v, {"index": n - 1, "reason": "end of recording"})

    def reset(self) -> None:
        pass


# ---------------------------------------------------------------------------- factories
def make_imu_sensor(seed: int | None = 0, initial_angle: float | None = None, **kw: Any) -> Any:
    """A simulated MPU-6050 gyro (``efold_lib.sensors``) whose estimate starts at ``initial_angle`` (rad); ``None``:
    at the block's true angle of the first read (a gyro only knows relative motion: it is zeroed on the block's
    known angle when it is put into service)."""
    from efold_lib.sensors.imu import SimulatedImu

    return SimulatedImu(seed=seed, initial_angle=initial_angle, **kw)


def make_camera_sensor(seed: int | None = 0, timeout_s: float = 0.5, **camera_kw: Any) -> Any:
    """A simulated top-down camera + ArUco extractor (``efold_lib.sensors``) at :data:`TELEOP_CAMERA` size."""
    from efold_lib.sensors.camera import simulated_camera_sensor

    kw = {**TELEOP_CAMERA, **camera_kw}
    return simulated_camera_sensor(seed=seed, timeout_s=timeout_s, **kw)


#: Frame size requested from a real webcam: ArUco detection on a full 640x480 frame costs ~11 ms, a
#: quarter of the control period; 320x240 keeps it near 3 ms (a 40 mm marker ~35 cm away is still ~30 px).
WEBCAM_SIZE = (320, 240)
DEFAULT_IMU_STREAM = "udp://0.0.0.0:5005"


def make_device_sensor(kind: str, device: Any = None, **kw: Any) -> Any:
    """A real-device sensor of :mod:`efold_lib.sensors`: ``"webcam"`` (``WebcamSource`` + ``ArucoExtractor``; ``device``
    an index, path or URL, default the first camera found) or ``"imu-stream"`` (``ImuStreamSource.open(device)``,
    default :data:`DEFAULT_IMU_STREAM`). Raises :class:`SourceError` with the device's reason when it is absent."""
    from efold_lib import sensors

    try:
        if kind == "webcam":
            dev = device
            if isinstance(dev, str) and dev.isdigit():
                dev = int(dev)
            if dev is None:
                dev = sensors.find_webcam()
                if dev is None:
                    raise SourceError("webcam: no camera found (no /dev/video* delivers frames)")
            width, height = kw.pop("width", WEBCAM_SIZE[0]), kw.pop("height", WEBCAM_SIZE[1])
            cam = sensors.WebcamSource(dev, width=width, height=height)
            return sensors.CameraSensor(cam, sensors.ArucoExtractor(**kw))
        if kind == "imu-stream":
            return sensors.ImuStreamSource.open(str(device or DEFAULT_IMU_STREAM), **kw)
    except (sensors.DeviceError, sensors.SensorError, OSError) as exc:
        raise SourceError(f"{kind}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    raise SourceError(f"not a device source: {kind!r}")


def make_source(
    kind: str,
    operator: Any = None,
    *,
    seed: int = 0,
    csv: Any = None,
    device: Any = None,
    **kw: Any,
) -> Any:
    """Build a source by name (see :data:`SOURCE_KINDS`).

    ``operator``: the operator for ``slider`` (the slider itself), ``script``, ``imu`` and ``camera`` (a
    stand-in, a slider or a callable of time; default a seeded :class:`StandInOperator`). ``csv``: the file
    for ``csv``. ``device``: camera index / stream address for ``webcam`` / ``imu-stream``. ``kw`` go to the
    sensor's constructor.
    """
    from efold_lib.teleop.operator import StandInOperator

    if kind not in SOURCE_KINDS:
        raise SourceError(f"unknown source {kind!r}; use one of {', '.join(SOURCE_KINDS)}")
    if kind == "csv":
        if csv is None:
            raise SourceError("the csv source needs a file (--csv FILE)")
        return CsvSource(csv, **kw)
    if kind in ("webcam", "imu-stream"):
        return DeviceSource(make_device_sensor(kind, device, **kw), name=kind)
    if operator is None:
        operator = StandInOperator(seed=seed)
    if kind == "slider":
        return SliderSource(operator)
    if kind == "script":
        return OperatorSource(operator)
    if kind == "imu":
        calibrate_s = float(kw.pop("calibrate_s", 2.0))
        return SensorSource(make_imu_sensor(seed=seed, **kw), operator, name="imu", calibrate_s=calibrate_s)
    return SensorSource(make_camera_sensor(seed=seed, **kw), operator, name="camera")
