"""Real devices: a webcam (``cv2.VideoCapture``) and an IMU streaming text lines over UDP or a serial port.

IMU line format (one reading per line, UTF-8/ASCII, ``\\n``-terminated; a UDP datagram may carry several
lines): either ``key=value`` tokens separated by spaces or commas, or one JSON object::

    t=12.340 angle=0.5236          # block z angle, rad (wrapped or not: the receiver unwraps)
    t=12.350 gz=-0.0123            # z angular rate, rad/s (the receiver integrates it)
    t=12.360 angle_deg=30.0        # the same in degrees ...
    t=12.370 gz_dps=-0.70          # ... and degrees per second (raw MPU-6050 style)
    {"t": 12.38, "angle": 0.5236}
    {"t": 12.39, "gz": -0.0123}

* ``t``: the device's clock in seconds, strictly increasing; optional (when absent the host's monotonic
  receive time is used, so do not mix lines with and without ``t``).
* exactly one of ``angle`` / ``angle_deg`` / ``gz`` / ``gz_dps`` per line; other keys (``ax=...``,
  ``seq=...``) are ignored; blank lines and lines starting with ``#`` are skipped (not errors).
* a line that cannot be parsed, lacks a value, has a NaN/inf number, or a ``t`` not after the previous
  accepted one, is **dropped and counted** (``stats``: ``malformed``, ``nonfinite``, ``out_of_order``);
  the stream never raises on bad data. Lines over 512 bytes are malformed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import socket
import threading
import time
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np

from efold_lib.sensors.base import DeviceError, HoldLast, Reading, SensorError, Unwrapper, finite_float

__all__ = ["parse_imu_line", "ImuSample", "ImuStreamSource", "WebcamSource", "find_webcam"]

DEG = math.pi / 180.0
MAX_LINE = 512

_KEYS = {"angle": ("angle", 1.0), "angle_deg": ("angle", DEG), "gz": ("gz", 1.0), "gz_dps": ("gz", DEG)}
_TOKEN = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)=(\S+)$")


class ImuSample(tuple):
    """A parsed IMU line: ``(t or None, kind, value)``, ``kind`` ``"angle"`` (rad) or ``"gz"`` (rad/s)."""

    __slots__ = ()

    def __new__(cls, t: float | None, kind: str, value: float) -> ImuSample:
        return tuple.__new__(cls, (t, kind, value))

    t = property(lambda self: self[0])
    kind = property(lambda self: self[1])
    value = property(lambda self: self[2])


def parse_imu_line(line: str | bytes) -> ImuSample | None:
    """Parse one IMU line (format in the module docstring).

    Returns ``None`` for a blank or comment line; raises ``ValueError`` (message says why; ``"non-finite"``
    in it for NaN/inf) for anything malformed. Never returns NaN.
    """
    if isinstance(line, bytes):
        if len(line) > MAX_LINE:
            raise ValueError(f"line longer than {MAX_LINE} bytes")
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError("not UTF-8 text") from None
    s = line.strip()
    if len(s) > MAX_LINE:
        raise ValueError(f"line longer than {MAX_LINE} characters")
    if not s or s.startswith("#"):
        return None
    fields: dict[str, Any] = {}
    if s.startswith("{"):
        try:
            obj = json.loads(s)
        except ValueError:
            raise ValueError("invalid JSON") from None
        if not isinstance(obj, dict):
            raise ValueError("JSON line is not an object")
        fields = obj
    else:
        for tok in re.split(r"[,\s]+", s):
            if not tok:
                continue
            m = _TOKEN.match(tok)
            if m is None:
                raise ValueError(f"token {tok[:40]!r} is not key=value")
            fields[m.group(1)] = m.group(2)
    present = [k for k in _KEYS if k in fields]
    if len(present) != 1:
        raise ValueError(
            "expected exactly one of angle, angle_deg, gz, gz_dps"
            if not present
            else f"several values in one line: {present}"
        )
    key = present[0]
    kind, factor = _KEYS[key]

    def number(name: str) -> float:
        raw = fields[name]
        if isinstance(raw, bool) or not isinstance(raw, (int, float, str)):
            raise ValueError(f"{name} is not a number: {raw!r}")
        try:
            x = float(raw)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{name} is not a number: {str(raw)[:40]!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"{name} is non-finite: {raw!r}")
        return x

    value = number(key) * factor
    t = number("t") if "t" in fields else None
    return ImuSample(t, kind, value)


def _parse_url(url: str) -> tuple[str, dict[str, Any]]:
    u = urlparse(url)
    q = {k: v[-1] for k, v in parse_qs(u.query).items()}
    if u.scheme == "udp":
        return "udp", {"host": u.hostname or "127.0.0.1", "port": u.port or 0}
    if u.scheme == "serial":
        return "serial", {"port": (u.netloc + u.path) or u.path, "baudrate": int(q.get("baud", 115200))}
    raise SensorError(f"IMU stream URL must be udp://HOST:PORT or serial:///dev/ttyX?baud=N, got {url!r}")


class ImuStreamSource:
    """An IMU that streams lines (module docstring) over UDP or a serial port: a :class:`Sensor`.

    Build it with :meth:`udp` / :meth:`serial` or ``ImuStreamSource.open("udp://127.0.0.1:5005")``.
    ``read()`` drains what has arrived (at most ``max_lines`` lines per call, never blocking), and returns the
    newest angle: ``angle`` lines are unwrapped; ``gz`` lines are integrated (trapezoid over the device's
    ``t``) after subtracting the bias from :meth:`calibrate`. Nothing new since the last read: the previous
    reading again with ``extra["new"] = False`` (like a camera between frames); no good line for more than
    ``timeout_s`` (host clock): the held value, ``valid=False`` and ``stale``. Bad lines are dropped and
    counted in :attr:`stats`.

    ``read(true_angle, t)`` takes (and ignores) the simulation arguments, so it fits the :class:`Sensor`
    loop; the reading's timestamp is the device's ``t`` of the newest line (or the host receive time).
    """

    def __init__(self, transport: Any, source: str, timeout_s: float = 0.5, max_lines: int = 10_000) -> None:
        self._io = transport
        self.source = source
        self.max_lines = int(max_lines)
        self._hold = HoldLast(source, timeout_s)
        self._buf = b""
        self.bias = 0.0
        self.reset()

    # ---------------------------------------------------------------- construction
    @classmethod
    def udp(cls, host: str = "127.0.0.1", port: int = 5005, timeout_s: float = 0.5, **kw: Any) -> ImuStreamSource:
        """Listen for datagrams on ``host:port`` (``port=0``: any free port; see :attr:`address`)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((host, int(port)))
        except OSError as exc:
            sock.close()
            why = exc.strerror or exc
            raise DeviceError(f"cannot listen for IMU datagrams on udp://{host}:{port}: {why}") from None
        sock.setblocking(False)
        h, p = sock.getsockname()[:2]
        return cls(_Udp(sock), f"udp://{h}:{p}", timeout_s, **kw)

    @classmethod
    def serial(cls, port: str, baudrate: int = 115200, timeout_s: float = 0.5, **kw: Any) -> ImuStreamSource:
        """Read lines from a serial port (needs ``pyserial``: ``pip install pyserial``)."""
        try:
            import serial  # type: ignore[import-not-found]
        except ImportError:
            raise DeviceError("reading an IMU over a serial port needs pyserial: pip install pyserial") from None
        if not os.path.exists(port) and not str(port).upper().startswith("COM"):
            raise DeviceError(f"no serial port {port!r} (no such device)")
        try:
            ser = serial.Serial(port, baudrate=int(baudrate), timeout=0)
        except Exception as exc:  # noqa: BLE001 - serial.SerialException and OS errors
            raise DeviceError(f"cannot open serial port {port!r}: {exc}") from None
        return cls(_Serial(ser), f"serial://{port}?baud={int(baudrate)}", timeout_s, **kw)

    @classmethod
    def open(cls, url: str, timeout_s: float = 0.5, **kw: Any) -> ImuStreamSource:
        """``udp://HOST:PORT`` or ``serial:///dev/ttyUSB0?baud=115200``."""
        kind, args = _parse_url(url)
        if kind == "udp":
            return cls.udp(timeout_s=timeout_s, **args, **kw)
        return cls.serial(timeout_s=timeout_s, **args, **kw)

    @property
    def address(self) -> tuple[str, int] | None:
        """``(host, port)`` of a UDP source, else ``None``."""
        return self._io.address if isinstance(self._io, _Udp) else None

    def close(self) -> None:
        self._io.close()

    def __enter__(self) -> ImuStreamSource:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget the angle, unwrapping and counters (the calibrated bias stays)."""
        self._hold.reset()
        self._unwrap = Unwrapper()
        self._angle: float | None = None
        self._offset = 0.0
        self._last_t: float | None = None
        self._last_gz: float | None = None
        self._collect: list[float] | None = None
        self._t_host_valid = 0.0
        self.stats = {"packets": 0, "lines": 0, "accepted": 0, "malformed": 0, "nonfinite": 0, "out_of_order": 0}

    def rezero(self, angle: float = 0.0) -> None:
        """The block's current orientation reads ``angle`` (rad) from now on."""
        a = finite_float(angle)
        if a is None:
            raise SensorError(f"rezero angle must be finite, got {angle!r}")
        if self._angle is not None:
            self._offset = self._angle - a
            self._hold.angle = a
        else:
            self._offset = -a

    def calibrate(self, duration_s: float = 2.0) -> float:
        """Average the ``gz`` lines received over the next ``duration_s`` seconds (block held still) as the bias.

        Returns it (rad/s); raises ``DeviceError`` when no ``gz`` line arrived in that time.
        """
        d = finite_float(duration_s)
        if d is None or d <= 0:
            raise SensorError(f"duration_s must be a finite number > 0, got {duration_s!r}")
        self._collect = []
        end = time.monotonic() + d
        try:
            while time.monotonic() < end:
                self._drain()
                time.sleep(0.005)
            got = self._collect
        finally:
            self._collect = None
        if not got:
            raise DeviceError(f"{self.source}: no gz lines in {d:g} s; cannot calibrate (is the IMU sending rates?)")
        self.bias = float(np.mean(got))
        return self.bias

    # ---------------------------------------------------------------- data
    def feed(self, data: bytes, t_host: float | None = None) -> int:
        """Process raw bytes as if received (used by the transports; handy in tests). Returns lines accepted."""
        self.stats["packets"] += 1
        self._buf += data
        lines = self._buf.split(b"\n")
        self._buf = lines.pop()  # partial line kept for the next chunk (serial)
        if len(self._buf) > MAX_LINE:
            self._buf = b""
            self.stats["lines"] += 1
            self.stats["malformed"] += 1
        th = time.monotonic() if t_host is None else t_host
        n = 0
        for raw in lines:
            n += self._line(raw.rstrip(b"\r"), th)
        return n

    def _line(self, raw: bytes, t_host: float) -> int:
        try:
            sample = parse_imu_line(raw)
        except ValueError as exc:
            self.stats["lines"] += 1
            self.stats["nonfinite" if "non-finite" in str(exc) else "malformed"] += 1
            return 0
        if sample is None:
            return 0
        self.stats["lines"] += 1
        t = t_host if sample.t is None else sample.t
        if self._last_t is not None and t <= self._last_t:
            self.stats["out_of_order"] += 1
            return 0
        if sample.kind == "angle":
            self._angle = self._unwrap(sample.value)
        else:
            if self._collect is not None:
                self._collect.append(sample.value)
            if self._angle is None:
                self._angle = 0.0
            elif self._last_gz is not None and self._last_t is not None:  # trapezoid, both ends minus the bias
                self._angle += (0.5 * (sample.value + self._last_gz) - self.bias) * (t - self._last_t)
            self._last_gz = sample.value
        self._last_t = t
        self.stats["accepted"] += 1
        return 1

    def _drain(self) -> int:
        got = 0
        for _ in range(self.max_lines):
            try:
                chunk = self._io.recv()
            except OSError as exc:
                raise DeviceError(f"{self.source}: {exc}") from None
            if not chunk:
                break
            if isinstance(self._io, _Udp):
                chunk = chunk if chunk.endswith(b"\n") else chunk + b"\n"  # a datagram is whole lines
            got += self.feed(chunk)
        return got

    def read(self, true_angle: float | None = None, t: float | None = None) -> Reading:
        """Drain the stream and return the newest reading (``true_angle`` and ``t`` are ignored)."""
        got = self._drain()
        host_now = time.monotonic()
        if got and self._angle is not None and self._last_t is not None:
            self._t_host_valid = host_now
            return self._hold.valid(self._angle - self._offset, self._last_t, new_lines=got, **self.stats)
        if self._hold.t_valid is None:
            return self._hold.invalid(host_now, "no IMU line yet", **self.stats)
        age = host_now - self._t_host_valid  # host time since the last good line
        last = self._hold.last
        if last is not None and last.valid and age <= self._hold.timeout_s:  # between samples (cf. camera frames)
            return dataclasses.replace(last, extra={**last.extra, "new": False})
        return self._hold.invalid(self._hold.t_valid + age, f"no IMU line for {age:.2f} s", **self.stats)

    def __repr__(self) -> str:
        return f"ImuStreamSource({self.source!r})"


class _Udp:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.address = sock.getsockname()[:2]

    def recv(self) -> bytes:
        try:
            data, _ = self.sock.recvfrom(65536)
            return data
        except (BlockingIOError, InterruptedError):
            return b""

    def close(self) -> None:
        self.sock.close()


class _Serial:
    def __init__(self, ser: Any) -> None:
        self.ser = ser

    def recv(self) -> bytes:
        try:
            n = self.ser.in_waiting
            return self.ser.read(min(n, 4096)) if n else b""
        except Exception as exc:  # noqa: BLE001 - serial.SerialException on unplug
            raise OSError(f"serial port failed: {exc}") from None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ser.close()


# ---------------------------------------------------------------------------- webcam
def _quiet_opencv() -> None:
    import cv2

    with contextlib.suppress(Exception):
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


def find_webcam(max_index: int = 4) -> int | None:
    """Index of the first ``/dev/videoN`` that opens and delivers a frame, or ``None`` (Linux; elsewhere tries 0)."""
    candidates = range(max_index) if os.name != "posix" or os.path.isdir("/dev") else []
    for i in candidates:
        if os.name == "posix" and not os.path.exists(f"/dev/video{i}"):
            continue
        try:
            cam = WebcamSource(i, open_timeout_s=3.0)
        except DeviceError:
            continue
        cam.close()
        return i
    return None


class WebcamSource:
    """A real camera (``cv2.VideoCapture``): a :class:`FrameSource` for :class:`CameraSensor`.

    ``device``: an index (``0`` for ``/dev/video0``), a path, or a URL (``rtsp://...``, ``http://.../video``).
    Opening happens in a helper thread bounded by ``open_timeout_s`` (and OpenCV's own open/read timeouts
    where the backend honours them), so a missing or unreachable device raises ``DeviceError`` with the
    reason within that time instead of hanging. ``width``/``height``/``fps`` are requests to the driver.

    A background thread keeps grabbing frames so that :meth:`frame` always returns the newest one (no
    driver-buffer lag); ``frame()`` returns ``(None, t)`` when nothing new arrived since the last call.
    Frames are BGR uint8 as OpenCV delivers them, stamped with ``time.monotonic()`` at arrival.
    """

    def __init__(
        self,
        device: int | str = 0,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        open_timeout_s: float = 5.0,
        read_timeout_s: float = 2.0,
    ) -> None:
        import cv2

        _quiet_opencv()
        self.device = device
        self.source = f"webcam:{device}"
        if isinstance(device, (int, np.integer)):
            if device < 0:
                raise DeviceError(f"webcam index must be >= 0, got {device}")
            if os.name == "posix" and os.path.isdir("/dev") and not os.path.exists(f"/dev/video{device}"):
                raise DeviceError(f"no webcam {device}: /dev/video{device} does not exist (is a camera plugged in?)")
        elif isinstance(device, str):
            if "://" not in device and not os.path.exists(device):
                raise DeviceError(f"no webcam or video at {device!r} (no such file or device)")
        else:
            raise DeviceError(f"webcam device must be an index or a path/URL, got {device!r}")
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
            int(open_timeout_s * 1000),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC,
            int(read_timeout_s * 1000),
        ]
        box: dict[str, Any] = {}

        def _open() -> None:
            try:
                cap = cv2.VideoCapture(device, cv2.CAP_ANY, params)
                if cap.isOpened():
                    for prop, v in (
                        (cv2.CAP_PROP_FRAME_WIDTH, width),
                        (cv2.CAP_PROP_FRAME_HEIGHT, height),
                        (cv2.CAP_PROP_FPS, fps),
                    ):
                        if v:
                            cap.set(prop, float(v))
                    ok, img = cap.read()
                    box["first"] = img if ok else None
                box["cap"] = cap
            except Exception as exc:  # noqa: BLE001  # pragma: no cover - backend specific
                box["error"] = exc

        opener = threading.Thread(target=_open, name=f"open-{self.source}", daemon=True)
        opener.start()
        opener.join(open_timeout_s)
        if opener.is_alive():
            raise DeviceError(f"{self.source}: no answer within {open_timeout_s:g} s (unreachable URL or busy device)")
        if "error" in box:
            raise DeviceError(f"{self.source}: cannot open: {box['error']}")
        cap = box.get("cap")
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise DeviceError(f"{self.source}: cannot open (missing device, no permission, or unsupported stream)")
        if box.get("first") is None:
            cap.release()
            raise DeviceError(f"{self.source}: opened but delivered no frame (in use by another program?)")
        self.cap = cap
        self.failed_reads = 0
        self.frames = 0
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, float] | None = (box["first"], time.monotonic())
        self._seq = 1
        self._given = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"grab-{self.source}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            ok, img = self.cap.read()
            if not ok or img is None:
                self.failed_reads += 1
                time.sleep(0.01)
                continue
            with self._lock:
                self._latest = (img, time.monotonic())
                self._seq += 1
                self.frames += 1

    @property
    def image_size(self) -> tuple[int, int]:
        with self._lock:
            assert self._latest is not None
            h, w = self._latest[0].shape[:2]
        return w, h

    def frame(self, true_angle: float | None = None, t: float | None = None) -> tuple[np.ndarray | None, float]:
        """The newest frame and its arrival time, or ``(None, now)`` if none arrived since the last call."""
        with self._lock:
            if self._latest is None or self._seq == self._given:
                return None, time.monotonic()
            self._given = self._seq
            return self._latest

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.cap.release()

    def __enter__(self) -> WebcamSource:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
