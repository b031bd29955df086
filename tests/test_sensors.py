"""Tests for efold_lib.sensors: simulated IMU and camera, ArUco extraction, real photos, device streams, CLI."""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from efold_lib import goals
from efold_lib.cli import main as cli_main
from efold_lib.paths import REPO_DIR
from efold_lib.sensors import (
    MPU6050,
    ArucoExtractor,
    CameraIntrinsics,
    CameraSensor,
    CharucoSpec,
    DeviceError,
    ImuSpec,
    ImuStreamSource,
    Reading,
    Sensor,
    SensorError,
    SimulatedCamera,
    SimulatedImu,
    Unwrapper,
    WebcamSource,
    calibrate_charuco,
    corners_angle,
    detect_markers,
    ideal_spec,
    parse_imu_line,
    record,
    render_charuco_views,
    simulated_camera_sensor,
)

DEG = math.pi / 180.0
PHOTOS = REPO_DIR.parent / "shared" / "data" / "aruco-photos"
needs_photos = pytest.mark.skipif(
    not PHOTOS.is_dir(),
    reason=f"real ArUco photos not found at {PHOTOS} (a copy of shared/ beside the repository holds them)",
)


def ang_err(a: float, b: float) -> float:
    """|a - b| wrapped, in degrees."""
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


# --------------------------------------------------------------------------- #
# common interface
# --------------------------------------------------------------------------- #
def test_all_sensors_share_the_interface() -> None:
    imu = SimulatedImu(seed=0)
    cam = simulated_camera_sensor(seed=0)
    with ImuStreamSource.udp(port=0) as stream:
        for s in (imu, cam, stream):
            assert isinstance(s, Sensor)
            r = s.read(0.3, 0.0)
            assert isinstance(r, Reading) and math.isfinite(r.angle) and isinstance(r.source, str)
    assert imu.read(0.3, 0.04).valid and cam.read(0.3, 0.04).valid


def test_unwrapper_179_to_minus_179_is_plus_2_degrees() -> None:
    u = Unwrapper()
    assert u(179 * DEG) == pytest.approx(179 * DEG)
    assert u(-179 * DEG) - 179 * DEG == pytest.approx(2 * DEG)
    assert u(-90 * DEG) == pytest.approx(270 * DEG)


# --------------------------------------------------------------------------- #
# simulated IMU
# --------------------------------------------------------------------------- #
def _static_errors(t_end: float, seeds: range, calibration_s: float | None) -> np.ndarray:
    errs = []
    for seed in seeds:
        imu = SimulatedImu(seed=seed)
        if calibration_s:
            imu.calibrate(calibration_s)
        imu.read(0.0, 0.0)
        errs.append(imu.read(0.0, t_end).angle)  # one read: the gyro is still sampled at 100 Hz in between
    return np.asarray(errs)


def test_imu_drift_grows_with_time_and_calibration_bounds_it() -> None:
    seeds = range(300)
    raw5, raw60 = (np.sqrt(np.mean(_static_errors(t, seeds, None) ** 2)) for t in (5.0, 60.0))
    cal5, cal60 = (np.sqrt(np.mean(_static_errors(t, seeds, 2.0) ** 2)) for t in (5.0, 60.0))
    assert raw60 > 10 * raw5  # uncalibrated: the zero-rate offset integrates linearly
    assert cal60 > 10 * cal5  # calibrated: the bias random walk still grows like t^1.5
    assert cal60 < raw60 / 100  # calibration removes the offset
    # the stated bound: ImuSpec.drift_std, the model's prediction (300 seeds: ~4 % sampling error)
    for t, got in ((5.0, cal5), (60.0, cal60)):
        assert 0.8 < got / MPU6050.drift_std(t, 2.0) < 1.2
    assert 0.8 < raw60 / MPU6050.drift_std(60.0, None) < 1.2
    assert math.degrees(cal60) < 2.0  # about a degree after a minute: the paper's slow IMU drift


def test_imu_without_errors_integrates_a_human_trajectory_exactly() -> None:
    true = goals.HumanLike(seed=3, horizon=500, start=0.0).values(500)
    trace = record(SimulatedImu(ideal_spec(), seed=0), true, 0.04)
    assert np.max(np.abs(trace.error)) < 1e-9
    assert trace.valid.all() and not trace.stale.any()


def test_imu_default_noise_is_small_on_a_moving_block() -> None:
    true = goals.HumanLike(seed=4, horizon=250, start=0.0).values(250)  # 10 s
    imu = SimulatedImu(seed=1)
    imu.calibrate(2.0)
    trace = record(imu, true, 0.04)
    # remaining error: scale-factor error (<= 3 %) times the angle turned, plus a little drift
    assert np.max(np.abs(trace.error)) <= 0.03 * np.max(np.abs(true)) + 0.01


def test_imu_quantisation() -> None:
    spec = ideal_spec(lsb_dps=1.0)
    slow = SimulatedImu(spec, seed=0)  # 0.4 deg/s rounds to 0 LSB: the block seems still
    fast = SimulatedImu(spec, seed=0)  # 0.6 deg/s rounds to 1 deg/s
    for k in range(26):
        t = 0.04 * k
        r_slow, r_fast = slow.read(0.4 * DEG * t, t), fast.read(0.6 * DEG * t, t)
    assert r_slow.angle == 0.0
    assert r_fast.angle == pytest.approx(1.0 * DEG * 1.0)
    sat = SimulatedImu(ideal_spec(range_dps=100.0), seed=0)
    sat.read(0.0, 0.0)
    assert sat.read(4.0, 1.0).angle == pytest.approx(100 * DEG)  # 229 deg/s clipped at the 100 deg/s range


def test_imu_calibrate_estimates_the_bias_and_rezero_sets_zero() -> None:
    imu = SimulatedImu(seed=5)
    est = imu.calibrate(2.0)
    assert abs(est - imu.bias) < 0.01 * DEG
    assert abs(imu.bias) > 0.1 * DEG  # a real offset was there to find
    imu.read(0.0, 0.0)
    imu.read(0.5, 1.0)
    imu.rezero(0.25)
    assert imu.read(0.5, 1.0).angle == pytest.approx(0.25)
    assert imu.read(0.7, 2.0).angle == pytest.approx(0.45, abs=0.02)


def test_imu_rejects_nan_and_out_of_order_input() -> None:
    imu = SimulatedImu(seed=0)
    good = imu.read(0.2, 1.0)
    for angle, t in ((float("nan"), 1.04), (0.2, float("inf")), (0.2, 0.5), ("x", 1.1)):
        r = imu.read(angle, t)
        assert not r.valid and math.isfinite(r.angle) and r.angle == good.angle and "reason" in r.extra
    assert imu.rejected == 4
    assert imu.read(0.2, 1.2).valid
    with pytest.raises(SensorError):
        ImuSpec(noise_density_dps_rthz=float("nan"))


# --------------------------------------------------------------------------- #
# simulated camera + ArUco extractor
# --------------------------------------------------------------------------- #
def _sweep(camera: SimulatedCamera, angles: np.ndarray, extractor: ArucoExtractor | None = None) -> list[Reading]:
    sensor = CameraSensor(camera, extractor or ArucoExtractor(0, camera.dictionary))
    return [sensor.read(float(a), 0.04 * k) for k, a in enumerate(angles)]


def test_clean_renders_full_circle_within_one_degree() -> None:
    cam = SimulatedCamera(noise_std=0.0, blur_sigma=0.0, seed=0)
    ex = ArucoExtractor(0)
    for a in np.linspace(-math.pi, math.pi, 72, endpoint=False):
        ex.reset()
        r = ex.process(cam.render(a), 0.0)
        assert r.valid
        assert ang_err(r.angle, a) <= 1.0


@pytest.mark.parametrize(
    "effects, bound_deg",
    [
        ({}, 0.5),  # defaults: noise 3 grey levels, blur 0.8 px, 80 px marker
        ({"noise_std": 8.0, "blur_sigma": 1.5}, 1.0),
        ({"noise_std": 8.0, "blur_sigma": 1.5, "px_per_mm": 1.0}, 2.5),  # 40 px marker
        ({"gain": 0.5, "bias": 30.0, "gradient": 0.5}, 0.5),  # dim, uneven light
        ({"jitter_px": 20.0}, 0.5),
    ],
)
def test_noisy_renders_within_stated_bounds(effects: dict, bound_deg: float) -> None:
    angles = np.linspace(-math.pi, math.pi, 36, endpoint=False)
    readings = _sweep(SimulatedCamera(seed=1, fps=25.0, **effects), angles)
    assert all(r.valid for r in readings)
    errs = [ang_err(r.angle, a) for r, a in zip(readings, angles)]
    assert max(errs) <= bound_deg


def test_unwrapping_across_pi_follows_several_turns() -> None:
    angles = np.arange(-3 * math.pi, 3 * math.pi, 7 * DEG)  # three full turns, crossing +-pi each time
    readings = _sweep(SimulatedCamera(width=320, height=240, seed=2, fps=25.0), angles)
    got = np.array([r.angle for r in readings])
    assert all(r.valid for r in readings)
    # continuous, not wrapped: same branch as the truth after the first frame (-3 pi reads as +pi)
    offset = got[0] - angles[0]
    assert abs(offset - 2 * math.pi * round(offset / (2 * math.pi))) < 1 * DEG
    assert np.max(np.abs(got - offset - angles)) < 1 * DEG
    ex = ArucoExtractor(0)
    cam = SimulatedCamera(seed=3, noise_std=0.0)
    a = ex.process(cam.render(179 * DEG), 0.0).angle
    b = ex.process(cam.render(-179 * DEG), 0.04).angle
    assert math.degrees(b - a) == pytest.approx(2.0, abs=0.3)


def test_id_filter_wrong_id_and_two_markers() -> None:
    wrong = ArucoExtractor(marker_id=0).process(SimulatedCamera(marker_id=1, seed=0).render(0.3), 0.0)
    assert not wrong.valid and "not among" in wrong.extra["reason"] and wrong.extra["ids"] == [1]
    with_other = SimulatedCamera(marker_id=0, seed=0, distractors=[(5, (100.0, 100.0), 1.0)])
    r = ArucoExtractor(marker_id=0).process(with_other.render(0.3), 0.0)
    assert r.valid and r.extra["id"] == 0 and ang_err(r.angle, 0.3) < 0.5
    two_same = SimulatedCamera(marker_id=0, seed=0, distractors=[(0, (100.0, 100.0), 1.0)])
    ex = ArucoExtractor(marker_id=0)
    r = ex.process(two_same.render(0.3), 0.0)
    assert not r.valid and ex.stats["ambiguous"] == 1
    any_id = ArucoExtractor(marker_id=None).process(with_other.render(0.3), 0.0)
    assert not any_id.valid  # two markers and no id to choose by


def test_blank_and_bad_frames_give_invalid_readings_without_exceptions() -> None:
    ex = ArucoExtractor(0, timeout_s=0.5)
    frames = [
        np.zeros((480, 640, 3), np.uint8),
        np.full((48, 64), 255, np.uint8),
        None,
        np.zeros(0),
        np.zeros((4, 4, 7)),
        np.full((32, 32), np.nan),
        "not an image",
    ]
    for k, f in enumerate(frames):
        r = ex.process(f, 0.1 * k)
        assert not r.valid and r.stale and r.angle == 0.0 and "reason" in r.extra
    assert ex.stats["lost"] == 2 and ex.stats["bad_frames"] == 5
    assert not ex.process(np.zeros((8, 8), np.uint8), float("nan")).valid  # bad time
    with pytest.raises(SensorError):
        ArucoExtractor(marker_id=50)  # DICT_4X4_50 holds ids 0..49
    with pytest.raises(SensorError):
        ArucoExtractor(dictionary="DICT_9X9_1")


def test_occlusion_holds_the_last_value_then_goes_stale() -> None:
    sensor = simulated_camera_sensor(seed=0, timeout_s=0.3, fps=25.0)
    cam = sensor.camera
    last = None
    for k in range(5):
        last = sensor.read(0.1 * k, 0.04 * k)
        assert last.valid
    cam.occlusion = 0.6  # a finger over most of the marker
    held = [sensor.read(0.5 + 0.05 * k, 0.04 * (5 + k)) for k in range(12)]
    assert all(not r.valid for r in held)
    assert all(r.angle == last.angle for r in held)
    ages = np.array([r.timestamp for r in held]) - last.timestamp
    assert all(r.stale == (age > 0.3) for r, age in zip(held, ages))
    assert held[0].stale is False and held[-1].stale is True
    cam.occlusion = 0.0
    back = sensor.read(1.2, 0.04 * 17)
    assert back.valid and not back.stale and ang_err(back.angle, 1.2) < 0.5


def test_frame_rate_limits_new_frames() -> None:
    sensor = simulated_camera_sensor(seed=0, fps=10.0)
    readings = [sensor.read(0.01 * k, 0.04 * k) for k in range(25)]  # 1 s at 25 Hz
    new = [r.extra.get("new", True) for r in readings]
    assert sensor.camera.frames == 10 and sum(new) == 10
    assert all(r.valid for r in readings)


def test_pose_from_intrinsics_matches_corner_angle() -> None:
    intr = CameraIntrinsics.from_fov(640, 480, 60.0)
    cam = SimulatedCamera(seed=0)
    ex = ArucoExtractor(0, intrinsics=intr, marker_length_m=0.04)
    for a in (-2.5, -0.4, 0.0, 1.3, 3.0):
        ex.reset()
        r = ex.process(cam.render(a), 0.0)
        assert r.valid and ang_err(r.angle, a) < 0.5 and "tvec" in r.extra


def test_camera_is_noisier_but_imu_drifts_fig7a() -> None:
    dt = 0.5  # a static block read at 2 Hz for 60 s (the IMU still samples at 100 Hz in between)
    static = np.full(int(60 / dt) + 1, 0.4)
    imu = SimulatedImu(seed=0)
    imu.calibrate(2.0)
    imu_trace = record(imu, static, dt)
    cam_trace = record(simulated_camera_sensor(seed=0, width=320, height=240, px_per_mm=1.0, noise_std=6.0), static, dt)
    first, last = imu_trace.t < 5, imu_trace.t > 55
    # IMU: smooth (tiny step-to-step noise) but the error grows; camera: no trend
    assert np.std(np.diff(imu_trace.angle)) < np.std(np.diff(cam_trace.angle))
    assert abs(imu_trace.error[last].mean()) > 3 * abs(imu_trace.error[first].mean())
    assert abs(cam_trace.error[last].mean() - cam_trace.error[first].mean()) < 0.2 * DEG


# --------------------------------------------------------------------------- #
# real photographs (OpenCV tutorial material, see shared/data/aruco-photos/NOTICE.md)
# --------------------------------------------------------------------------- #
@needs_photos
@pytest.mark.parametrize(
    "name, count",
    [("img_00.jpg", 17), ("img_01.jpg", 17), ("chocclusion_original.jpg", 13), ("singlemarkersoriginal.jpg", 6)],
)
def test_real_photos_every_marker_found(name: str, count: int) -> None:
    img = cv2.imread(str(PHOTOS / name))
    assert img is not None
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    _, ids, _ = plain.detectMarkers(img)
    found = detect_markers(img, "DICT_6X6_250")
    assert len(found) == count == len(ids)
    assert sorted(d.id for d in found) == sorted(np.asarray(ids).ravel().tolist())
    if name.startswith("single"):
        assert {d.id for d in found} == {23, 40, 62, 98, 124, 203}


@needs_photos
@pytest.mark.parametrize("name", ["img_00.jpg", "img_01.jpg", "chocclusion_original.jpg"])
def test_real_board_angles_agree_up_to_perspective(name: str) -> None:
    """All markers of a board lie in one plane: their angles differ only as the board's homography says."""
    board = CharucoSpec().board()
    layout = {int(i): np.asarray(o)[:, :2] for i, o in zip(board.getIds().ravel(), board.getObjPoints())}
    found = detect_markers(cv2.imread(str(PHOTOS / name)), "DICT_6X6_250")
    src = np.vstack([layout[d.id] for d in found])
    dst = np.vstack([d.corners for d in found])
    h, _ = cv2.findHomography(src, dst)
    resid = []
    for d in found:
        pred = cv2.perspectiveTransform(layout[d.id].reshape(-1, 1, 2).astype(np.float64), h).reshape(4, 2)
        resid.append(ang_err(d.angle, corners_angle(pred)))
    angles = np.degrees([d.angle for d in found])
    assert np.ptp(angles) < 12.0  # a few degrees of perspective spread, no outlier
    assert max(resid) < 3.5 and float(np.sqrt(np.mean(np.square(resid)))) < 1.5


@needs_photos
def test_charuco_calibration_on_the_real_board_photos() -> None:
    imgs = [cv2.imread(str(PHOTOS / n)) for n in ("img_00.jpg", "img_01.jpg")]
    flags = (
        cv2.CALIB_FIX_PRINCIPAL_POINT
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K1
        | cv2.CALIB_FIX_K2
        | cv2.CALIB_FIX_K3
    )
    intr = calibrate_charuco(imgs, flags=flags)  # two views: focal length only
    assert intr.rms < 1.0
    assert 400 < intr.camera_matrix[0, 0] < 700  # a 640x480 webcam lens, 50-75 deg field of view


def test_charuco_calibration_recovers_synthetic_intrinsics(tmp_path: Path) -> None:
    truth = CameraIntrinsics(np.array([[600.0, 0, 330.0], [0, 600.0, 235.0], [0, 0, 1]]), np.zeros(5), (640, 480))
    views = render_charuco_views(intrinsics=truth, n_views=8, seed=0)
    intr = calibrate_charuco(views)
    k = intr.camera_matrix
    assert abs(k[0, 0] / 600.0 - 1) < 0.01 and abs(k[1, 1] / 600.0 - 1) < 0.01
    assert abs(k[0, 2] - 330.0) < 3 and abs(k[1, 2] - 235.0) < 3 and intr.rms < 0.5
    back = CameraIntrinsics.load(intr.save(tmp_path / "cam.json"))
    assert np.allclose(back.camera_matrix, k) and back.image_size == (640, 480)
    with pytest.raises(SensorError):
        calibrate_charuco([np.zeros((480, 640), np.uint8)] * 3)


# --------------------------------------------------------------------------- #
# IMU stream (UDP), webcam
# --------------------------------------------------------------------------- #
def test_parse_imu_line_formats() -> None:
    assert parse_imu_line("t=1.5 angle=0.25") == (1.5, "angle", 0.25)
    assert parse_imu_line(b"t=1.5,gz=-0.5\r\n") == (1.5, "gz", -0.5)
    assert parse_imu_line("t=2 angle_deg=90 ax=0.1") == pytest.approx((2.0, "angle", math.pi / 2))
    assert parse_imu_line('{"t": 3, "gz_dps": 180}') == pytest.approx((3.0, "gz", math.pi))
    assert parse_imu_line("angle=1") == (None, "angle", 1.0)
    assert parse_imu_line("# a comment") is None and parse_imu_line("  ") is None
    for bad in (
        "t=1 angle=nan",
        "t=inf gz=0",
        "t=1",
        "t=1 angle=0 gz=0",
        "hello",
        "t=1 angle=abc",
        "[1, 2]",
        '{"t": 1, "angle": null}',
        '{"t": 1, "angle": true}',
        b"\xff\xfe",
        "t=1 angle=" + "1" * 600,
    ):
        with pytest.raises(ValueError):
            parse_imu_line(bad)


def _send(port: int, *datagrams: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))


def _read_until(stream: ImuStreamSource, accepted: int, timeout: float = 3.0) -> Reading:
    deadline = time.monotonic() + timeout
    r = stream.read()
    while stream.stats["accepted"] < accepted and time.monotonic() < deadline:
        time.sleep(0.005)
        r = stream.read()
    return r


def test_udp_stream_good_and_malformed_packets() -> None:
    with ImuStreamSource.udp(port=0, timeout_s=0.2) as stream:
        port = stream.address[1]
        assert not stream.read().valid  # nothing yet
        _send(
            port,
            b"t=0.00 angle=3.10",
            b"garbage \x00\xff",
            b"t=0.01 angle=nan",
            b"t=0.02 angle=-3.10\nt=0.03 angle=-3.05\n# comment\n",
            b'{"t": 0.04, "angle": -3.00}',
            b"t=0.035 angle=0",
            b"t=0.05 gz=1 angle=2",
            b"x" * 2000,
            b"[1,2,3]",
            b"t=0.05 angle=inf",
        )
        r = _read_until(stream, 4)
        assert r.valid and r.timestamp == pytest.approx(0.04)
        assert r.angle == pytest.approx(3.10 + (2 * math.pi - 6.10))  # unwrapped across +-pi: 3.283
        s = stream.stats
        assert s["accepted"] == 4 and s["nonfinite"] == 2 and s["out_of_order"] == 1
        assert s["malformed"] == 4 and s["packets"] == 10
        between = stream.read()  # nothing new yet: the same reading, flagged as not new
        assert between.valid and between.extra["new"] is False and between.angle == r.angle
        time.sleep(0.3)
        held = stream.read()
        assert not held.valid and held.stale and held.angle == r.angle


def test_udp_gyro_stream_is_integrated_and_calibrated() -> None:
    with ImuStreamSource.udp(port=0) as stream:
        port = stream.address[1]
        _send(port, "".join(f"t={0.01 * k:.2f} gz={0.5:.3f}\n" for k in range(101)).encode())
        r = _read_until(stream, 101)
        assert r.valid and r.angle == pytest.approx(0.5, abs=1e-9)  # 0.5 rad/s for 1 s
        stream.rezero(0.0)
        _send(port, b"t=1.01 gz=0.5\nt=1.02 gz=0.5\n")
        assert _read_until(stream, 103).angle == pytest.approx(0.01, abs=1e-9)
        # block held still, the gyro reads 0.02 rad/s: calibrate() takes that as the bias
        _send(port, "".join(f"t={1.03 + 0.01 * k:.2f} gz=0.02\n" for k in range(50)).encode())
        assert stream.calibrate(0.05) == pytest.approx(0.02)
        stream.rezero(0.0)
        _send(port, b"t=1.60 gz=0.02\nt=1.70 gz=0.02\n")
        assert _read_until(stream, 155).angle == pytest.approx(0.0, abs=1e-9)
    with ImuStreamSource.udp(port=0) as quiet, pytest.raises(DeviceError, match="no gz lines"):
        quiet.calibrate(0.05)


def test_missing_serial_and_busy_udp_port_give_clear_errors() -> None:
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="serial"):
        ImuStreamSource.serial("/dev/ttyNO_SUCH_PORT")
    with ImuStreamSource.udp(port=0) as first, pytest.raises(DeviceError, match="cannot listen"):
        ImuStreamSource.udp(port=first.address[1])
    with pytest.raises(SensorError):
        ImuStreamSource.open("tcp://x:1")
    assert time.monotonic() - t0 < 2.0


def test_missing_webcam_fails_fast_with_a_clear_message(monkeypatch: pytest.MonkeyPatch) -> None:
    t0 = time.monotonic()
    for device in (63, "/no/such/video.mp4", "http://127.0.0.1:9/video"):
        with pytest.raises(DeviceError) as err:
            WebcamSource(device, open_timeout_s=3.0)
        assert str(device) in str(err.value)
    assert time.monotonic() - t0 < 5.0

    def hanging_capture(*args, **kw):  # a backend that never answers
        time.sleep(3.0)
        raise RuntimeError("too late")

    monkeypatch.setattr(cv2, "VideoCapture", hanging_capture)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=r"no answer within 0\.5 s"):
        WebcamSource("rtsp://192.0.2.1/stream", open_timeout_s=0.5)
    assert time.monotonic() - t0 < 1.5


def test_video_file_through_the_webcam_path(tmp_path: Path) -> None:
    path = tmp_path / "block.avi"
    cam = SimulatedCamera(seed=0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (cam.width, cam.height))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for _ in range(10):
        writer.write(cam.render(0.7))
    writer.release()
    sensor = CameraSensor(WebcamSource(str(path)), ArucoExtractor(0))
    try:
        deadline = time.monotonic() + 3.0
        r = sensor.read()
        while not r.valid and time.monotonic() < deadline:
            time.sleep(0.01)
            r = sensor.read()
    finally:
        sensor.close()
    assert r.valid and ang_err(r.angle, 0.7) < 1.0 and r.source == "camera"


# --------------------------------------------------------------------------- #
# tactile
# --------------------------------------------------------------------------- #
def test_touch_rollout_reports_per_finger_forces() -> None:
    from efold_lib.sensors import TOUCH_GROUPS, touch_rollout

    out = touch_rollout(None, n_steps=5, seed=0)
    assert out["force"].shape == (5, len(TOUCH_GROUPS)) and out["touching"].dtype == bool
    assert np.all(np.isfinite(out["force"])) and np.all(out["force"] >= 0)
    assert out["touching"][:, TOUCH_GROUPS.index("palm")].any()  # the block rests on the palm


# --------------------------------------------------------------------------- #
# command line
# --------------------------------------------------------------------------- #
def test_cli_marker_png_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    png = tmp_path / "marker.png"
    assert cli_main(["marker", "--id", "7", "--size-mm", "40", "--out", str(png)]) == 0
    assert "100 %" in capsys.readouterr().out
    with Image.open(png) as im:
        dpi = im.info["dpi"][0]
        marker_px = 40 / 25.4 * dpi
        assert 295 < dpi < 305 and im.size[0] == pytest.approx(marker_px + 2 * 5 / 25.4 * dpi, abs=2)
    out_json = tmp_path / "a.json"
    assert cli_main(["aruco-angle", str(png), "--json", str(out_json)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out_json.read_text())
    (m,) = printed["markers"]
    assert m["id"] == 7 and abs(m["angle_deg"]) < 0.5 and len(m["corners"]) == 4


def test_cli_marker_pdf_is_true_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pdf = tmp_path / "marker.pdf"
    assert cli_main(["marker", "--id", "0", "--size-mm", "40", "--out", str(pdf)]) == 0
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF")
    assert b"/MediaBox [ 0 0 595.2755905512 841.8897637795 ]" in data  # A4 in points: 1:1 physical scale
    capsys.readouterr()


@needs_photos
def test_cli_aruco_angle_on_a_real_photo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ann = tmp_path / "annotated.png"
    assert (
        cli_main(
            [
                "aruco-angle",
                str(PHOTOS / "singlemarkersoriginal.jpg"),
                "--dictionary",
                "DICT_6X6_250",
                "--annotate",
                str(ann),
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert [m["id"] for m in result["markers"]] == [23, 40, 62, 98, 124, 203]
    assert cv2.imread(str(ann)).shape == (480, 640, 3)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["aruco-angle", "{tmp}/missing.png"], "no such file"),
        (["aruco-angle", "{tmp}/text.png"], "not an image"),
        (["aruco-angle", "{tmp}/text.png", "--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
        (["marker", "--id", "50", "--out", "{tmp}/m.png"], "outside 0..49"),
        (["marker", "--out", "{tmp}/m.svg"], ".png or .pdf"),
        (["marker", "--size-mm", "0", "--out", "{tmp}/m.png"], "size-mm"),
    ],
)
def test_cli_user_errors_exit_2_with_one_line(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "text.png").write_text("not a picture")
    assert cli_main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
