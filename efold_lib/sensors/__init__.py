"""End-effect sensors: the operator block's z angle from an IMU inside it or a camera looking down on it.

Internal extraction (an IMU in the block) is smooth but drifts: a gyro's bias integrates into an angle
error that grows with time and needs recalibration. External extraction (a top-down camera tracking an
ArUco marker glued on the block) is noisier per frame but does not drift, and loses the block when a hand
covers the marker. Both exist here in simulation (so notebooks and CI need no hardware) and for real
devices (a webcam and a printed marker, or an IMU streaming lines).

One interface (:mod:`efold_lib.sensors.base`)::

    reading = sensor.read(true_angle, t)   # simulated: block's true angle (rad) at time t (s)
    reading = sensor.read()                # real devices: their own data and clock
    reading.angle      # rad, continuous (unwrapped); always finite (held value when not measured)
    reading.valid      # measured now? (False: marker lost, no packet, rejected input)
    reading.stale      # last valid measurement older than the sensor's timeout_s
    reading.timestamp  # s;  reading.source: str;  reading.extra: dict (reason, marker id, corners, ...)
    sensor.rezero(angle=0.0); sensor.reset()

Sensors:

* :class:`SimulatedImu` (``ImuSpec``, defaults from the InvenSense MPU-6050 datasheet): z gyro with white
  noise, bias random walk, scale error, quantisation, saturation and a sample rate, integrated;
  ``calibrate(duration_s)`` estimates the bias at rest, ``rezero()``.
* :class:`CameraSensor` = a frame source + :class:`ArucoExtractor` (``cv2.aruco.ArucoDetector``: id
  filter, in-plane angle from the corners by ``atan2``, unwrapping, hold-last on loss, stale after
  ``timeout_s``, optional :class:`CameraIntrinsics`). Frame sources: :class:`SimulatedCamera` (OpenCV
  drawing of the block and its DICT_4X4_50 marker with noise, blur, lighting, occlusion, resolution,
  frame rate) and :class:`WebcamSource` (``cv2.VideoCapture``, index or URL, bounded open time).
  ``simulated_camera_sensor(...)`` builds the simulated pair.
* :class:`ImuStreamSource`: a real IMU streaming text lines over UDP (``ImuStreamSource.udp(port=5005)``)
  or a serial port (``ImuStreamSource.serial("/dev/ttyUSB0")``, needs ``pyserial``).
* :func:`calibrate_charuco` (``CharucoDetector`` + ``cv2.calibrateCamera``), :func:`render_charuco_views`.
* Tactile features: :func:`touch_reading`, :func:`touch_rollout` (gymnasium-robotics touch-sensor task).
* :func:`record` reads a sensor along a trajectory into a :class:`SensorTrace` (for Fig. 7a).

IMU stream line format (UDP datagrams or serial lines, ``\\n``-terminated, several per datagram allowed)::

    t=<seconds> angle=<rad>        t=<seconds> angle_deg=<deg>
    t=<seconds> gz=<rad/s>         t=<seconds> gz_dps=<deg/s>
    {"t": <seconds>, "angle": <rad>}   or   {"t": <seconds>, "gz": <rad/s>}

``t`` is the device clock (s, strictly increasing; optional, else host receive time); tokens are separated
by spaces or commas; unknown keys are ignored; ``#`` lines and blank lines are skipped. Malformed, NaN/inf
and out-of-order lines are dropped and counted in ``stats`` (never raised). Angles are unwrapped, rates
integrated (trapezoid on ``t``, minus the bias from ``calibrate()``).

Command line (``python -m efold_lib ...``): ``marker --id 0 --size-mm 40 --out marker.pdf`` writes a
printable marker at true size; ``aruco-angle IMAGE [--dictionary D] [--json OUT]`` prints the markers found.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_LAZY = {
    # base
    "Reading": "base",
    "Sensor": "base",
    "SensorError": "base",
    "DeviceError": "base",
    "HoldLast": "base",
    "Unwrapper": "base",
    "SensorTrace": "base",
    "record": "base",
    "wrap": "base",
    # imu
    "ImuSpec": "imu",
    "MPU6050": "imu",
    "SimulatedImu": "imu",
    "ideal_spec": "imu",
    # aruco
    "DEFAULT_DICTIONARY": "aruco",
    "MarkerDetection": "aruco",
    "CameraIntrinsics": "aruco",
    "CharucoSpec": "aruco",
    "ArucoExtractor": "aruco",
    "dictionary_names": "aruco",
    "get_dictionary": "aruco",
    "make_detector": "aruco",
    "detect_markers": "aruco",
    "corners_angle": "aruco",
    "draw_detections": "aruco",
    "marker_image": "aruco",
    "calibrate_charuco": "aruco",
    "render_charuco_views": "aruco",
    "dictionary_size": "aruco",
    # camera
    "FrameSource": "camera",
    "SimulatedCamera": "camera",
    "CameraSensor": "camera",
    "simulated_camera_sensor": "camera",
    # devices
    "parse_imu_line": "devices",
    "ImuSample": "devices",
    "ImuStreamSource": "devices",
    "WebcamSource": "devices",
    "find_webcam": "devices",
    # tactile
    "TOUCH_ENV_ID": "tactile",
    "TOUCH_GROUPS": "tactile",
    "TouchReading": "tactile",
    "make_touch_env": "tactile",
    "touch_sensor_names": "tactile",
    "touch_reading": "tactile",
    "touch_rollout": "tactile",
    # notebook demo
    "BlockDemo": "demo",
    # printable markers
    "write_marker": "markers",
    "photo_markers": "markers",
    "SHARED_PHOTOS_DIR": "markers",
}

__all__ = [*_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(f"efold_lib.sensors.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'efold_lib.sensors' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
