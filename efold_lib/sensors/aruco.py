"""External extraction: ArUco markers in camera images -> the block's in-plane angle (OpenCV >= 4.7 API).

Angle convention. Image axes are x to the right, y down; the camera looks straight down on the block
(not mirrored), so a counter-clockwise turn of the block seen from above is a counter-clockwise turn in
the image and a positive z angle. A marker's angle is the direction of its top edge (corner 0 -> corner
1, OpenCV's corner order: top-left, top-right, bottom-right, bottom-left in the marker's own frame),
measured counter-clockwise from the image x axis: ``atan2(-dy, dx)``. All four edges vote (the side
edges turned by 90 degrees), which halves the corner noise. With camera intrinsics the corners are
undistorted first; with intrinsics and the marker's side length the angle comes from the marker's 3D
pose (``cv2.solvePnP``, ``SOLVEPNP_IPPE_SQUARE``) and is free of the perspective bias of a tilted camera.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from efold_lib.sensors.base import (
    HoldLast,
    Reading,
    SensorError,
    Unwrapper,
    check_time,
    finite_float,
)

__all__ = [
    "DEFAULT_DICTIONARY",
    "MarkerDetection",
    "CameraIntrinsics",
    "CharucoSpec",
    "ArucoExtractor",
    "dictionary_names",
    "get_dictionary",
    "make_detector",
    "detect_markers",
    "corners_angle",
    "draw_detections",
    "marker_image",
    "calibrate_charuco",
    "render_charuco_views",
]

DEFAULT_DICTIONARY = "DICT_4X4_50"


def dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco dictionaries (``"DICT_4X4_50"``, ``"DICT_6X6_250"``, ...)."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)


def get_dictionary(name: str | cv2.aruco.Dictionary) -> cv2.aruco.Dictionary:
    """The predefined dictionary ``name`` (case-insensitive, ``"DICT_"`` optional); ``SensorError`` if unknown."""
    if isinstance(name, cv2.aruco.Dictionary):
        return name
    key = str(name).strip().upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    if key not in dictionary_names():
        raise SensorError(f"unknown ArUco dictionary {name!r}; known: {', '.join(dictionary_names())}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def dictionary_size(dictionary: str | cv2.aruco.Dictionary) -> int:
    """Number of markers in a dictionary (valid ids are 0 .. size-1)."""
    return int(get_dictionary(dictionary).bytesList.shape[0])


def make_detector(
    dictionary: str | cv2.aruco.Dictionary = DEFAULT_DICTIONARY, refine: str = "subpix"
) -> cv2.aruco.ArucoDetector:
    """An ``ArucoDetector`` with OpenCV's default parameters, except the corner refinement.

    ``refine``: ``"subpix"`` (default: sub-pixel corners, the angle error drops by about 3x for a
    fraction of a millisecond), ``"contour"``, ``"apriltag"`` or ``"none"`` (OpenCV's default).
    """
    methods = {
        "none": cv2.aruco.CORNER_REFINE_NONE,
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
        "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
        "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    }
    if refine not in methods:
        raise SensorError(f"refine must be one of {sorted(methods)}, got {refine!r}")
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = methods[refine]
    return cv2.aruco.ArucoDetector(get_dictionary(dictionary), params)


@dataclass(frozen=True)
class MarkerDetection:
    """One detected marker: ``id``, ``corners`` (4x2 float pixels, OpenCV order), in-plane ``angle`` (rad)."""

    id: int
    corners: np.ndarray
    angle: float

    @property
    def angle_deg(self) -> float:
        return math.degrees(self.angle)

    @property
    def center(self) -> np.ndarray:
        return self.corners.mean(axis=0)

    @property
    def side_px(self) -> float:
        """Mean edge length (pixels)."""
        return float(np.mean(np.linalg.norm(self.corners - np.roll(self.corners, -1, axis=0), axis=1)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "angle_deg": round(self.angle_deg, 4) + 0.0,  # + 0.0: no "-0.0"
            "corners": [[round(float(x), 3), round(float(y), 3)] for x, y in self.corners],
        }


def corners_angle(corners: np.ndarray) -> float:
    """In-plane angle (rad, in (-pi, pi]) of a marker from its 4 corners (see the module docstring)."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    top, bottom = c[1] - c[0], c[2] - c[3]
    left, right = c[3] - c[0], c[2] - c[1]
    # side edges point along the marker's -y of the image frame... turned by -90 deg onto the top edge:
    # (x, y) -> (y, -x)
    v = top + bottom + np.array([left[1], -left[0]]) + np.array([right[1], -right[0]])
    return float(math.atan2(-v[1], v[0]))


def _to_gray(image: Any) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise SensorError("image must be a non-empty numpy array")
    img = image
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.number) or not np.all(np.isfinite(img)):
            raise SensorError("image must hold finite numbers")
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    raise SensorError(f"image must be HxW, HxWx3 or HxWx4, got shape {img.shape}")


def detect_markers(
    image: np.ndarray,
    dictionary: str | cv2.aruco.Dictionary = DEFAULT_DICTIONARY,
    detector: cv2.aruco.ArucoDetector | None = None,
) -> list[MarkerDetection]:
    """All markers of ``dictionary`` in ``image`` (grey, BGR or RGB uint8), with their in-plane angles.

    Uses ``cv2.aruco.ArucoDetector.detectMarkers``; OpenCV 5 answers "nothing found" with empty arrays
    (older versions with ``None``), both give ``[]`` here.
    """
    gray = _to_gray(image)
    det = detector if detector is not None else make_detector(dictionary)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return []
    out = []
    for c, i in zip(corners, np.asarray(ids).reshape(-1)):
        c4 = np.asarray(c, dtype=np.float64).reshape(4, 2)
        out.append(MarkerDetection(int(i), c4, corners_angle(c4)))
    return out


def draw_detections(
    image: np.ndarray, detections: Sequence[MarkerDetection], color=(255, 0, 255), thickness: int | None = None
) -> np.ndarray:
    """A copy of ``image`` (as 3-channel) with each marker's outline, id, angle and top-edge arrow drawn."""
    out = image.copy()
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    th = thickness or max(1, round(min(out.shape[:2]) / 320))
    for d in detections:
        pts = np.round(d.corners).astype(np.int32)
        cv2.polylines(out, [pts.reshape(-1, 1, 2)], True, color, th, cv2.LINE_AA)
        cv2.circle(out, tuple(int(v) for v in pts[0]), 2 * th + 1, (0, 200, 0), -1, cv2.LINE_AA)
        c = d.center
        r = 0.5 * d.side_px
        tip = c + r * np.array([math.cos(d.angle), -math.sin(d.angle)])
        cv2.arrowedLine(
            out,
            tuple(int(v) for v in np.round(c)),
            tuple(int(v) for v in np.round(tip)),
            (0, 160, 255),
            th,
            cv2.LINE_AA,
            tipLength=0.25,
        )
        cv2.putText(
            out,
            f"{d.id}: {d.angle_deg:.1f}",
            tuple(int(v) for v in np.round(c + [-r, -r - 4])),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4 * th,
            color,
            th,
            cv2.LINE_AA,
        )
    return out


def marker_image(
    marker_id: int, side_px: int, dictionary: str | cv2.aruco.Dictionary = DEFAULT_DICTIONARY, border_bits: int = 1
) -> np.ndarray:
    """The marker ``marker_id`` as a ``side_px`` square uint8 image (black border included, no white margin)."""
    d = get_dictionary(dictionary)
    n = int(d.bytesList.shape[0])
    if not (0 <= int(marker_id) < n):
        raise SensorError(f"marker id {marker_id!r} is outside 0..{n - 1} of this dictionary")
    return cv2.aruco.generateImageMarker(d, int(marker_id), int(side_px), borderBits=border_bits)


# ---------------------------------------------------------------------------- intrinsics
@dataclass
class CameraIntrinsics:
    """Pinhole intrinsics: ``camera_matrix`` (3x3, pixels), ``dist_coeffs`` (OpenCV order k1 k2 p1 p2 [k3...]),
    ``image_size`` (width, height), and the calibration's RMS reprojection error (pixels) when known."""

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] | None = None
    rms: float | None = None

    def __post_init__(self) -> None:
        self.camera_matrix = np.asarray(self.camera_matrix, dtype=np.float64).reshape(3, 3)
        self.dist_coeffs = np.asarray(self.dist_coeffs, dtype=np.float64).reshape(-1)
        if not (np.all(np.isfinite(self.camera_matrix)) and np.all(np.isfinite(self.dist_coeffs))):
            raise SensorError("camera intrinsics must be finite")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
        """Ideal intrinsics of a ``width`` x ``height`` camera with horizontal field of view ``hfov_deg``."""
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(
            np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]),
            np.zeros(5),
            (int(width), int(height)),
        )

    def undistort(self, points: np.ndarray) -> np.ndarray:
        """Pixel points (N, 2) with lens distortion removed (still in pixels)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(p, self.camera_matrix, self.dist_coeffs, P=self.camera_matrix).reshape(-1, 2)

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera_matrix": self.camera_matrix.tolist(),
            "dist_coeffs": self.dist_coeffs.tolist(),
            "image_size": list(self.image_size) if self.image_size else None,
            "rms": self.rms,
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        return p

    @classmethod
    def load(cls, path: str | Path) -> CameraIntrinsics:
        """Read a JSON file written by :meth:`save`; ``SensorError`` with the file name on any problem."""
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
            size = d.get("image_size")
            return cls(
                np.array(d["camera_matrix"]),
                np.array(d.get("dist_coeffs", [0] * 5)),
                tuple(size) if size else None,
                d.get("rms"),
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SensorError(f"{path}: not a camera intrinsics file ({exc})") from None


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` chessboard squares of ``square_length`` (m) with markers
    of ``marker_length`` (m) from ``dictionary`` in the white squares.

    Defaults: the 5 x 7 board of OpenCV's calibration tutorial (DICT_6X6_250, 40 mm squares, 20 mm
    markers), which is the board in the shared photos ``img_00.jpg`` / ``img_01.jpg``.
    """

    squares_x: int = 5
    squares_y: int = 7
    square_length: float = 0.04
    marker_length: float = 0.02
    dictionary: str = "DICT_6X6_250"
    legacy_pattern: bool = False

    def board(self) -> cv2.aruco.CharucoBoard:
        b = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length, self.marker_length, get_dictionary(self.dictionary)
        )
        b.setLegacyPattern(self.legacy_pattern)
        return b

    def image(self, px_per_square: int = 100, margin_px: int = 0) -> np.ndarray:
        """The board as a uint8 image (for printing or rendering)."""
        size = (self.squares_x * px_per_square + 2 * margin_px, self.squares_y * px_per_square + 2 * margin_px)
        return self.board().generateImage(size, marginSize=margin_px, borderBits=1)


def calibrate_charuco(
    images: Sequence[np.ndarray],
    spec: CharucoSpec = CharucoSpec(),
    min_corners: int = 6,
    flags: int = 0,
) -> CameraIntrinsics:
    """Camera intrinsics from photos of a ChArUco board (``cv2.aruco.CharucoDetector`` + ``cv2.calibrateCamera``).

    Views with fewer than ``min_corners`` chessboard corners are skipped; at least 2 usable views are
    needed (use 10-20 at varied tilts for a real camera). ``flags``: ``cv2.calibrateCamera`` flags, e.g.
    ``cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST`` for few views. Raises ``SensorError`` when too few
    views are usable. The result's ``rms`` is the reprojection error in pixels.
    """
    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    obj_pts, img_pts, size = [], [], None
    for img in images:
        gray = _to_gray(img)
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif (gray.shape[1], gray.shape[0]) != size:
            raise SensorError(f"all calibration images must have the same size; got {size} and {gray.shape[::-1]}")
        ch_corners, ch_ids, _, _ = detector.detectBoard(gray)
        if ch_ids is None or len(ch_ids) < min_corners:
            continue
        obj, imgp = board.matchImagePoints(ch_corners, ch_ids)
        if obj is None or len(obj) < min_corners:
            continue
        obj_pts.append(obj.astype(np.float32))
        img_pts.append(imgp.astype(np.float32))
    if len(obj_pts) < 2:
        raise SensorError(
            f"ChArUco calibration needs at least 2 views with >= {min_corners} corners; "
            f"{len(obj_pts)} of {len(images)} usable"
        )
    rms, k, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    return CameraIntrinsics(k, dist.reshape(-1), size, float(rms))


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return (
        cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0]
        @ cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0]
        @ cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0]
    )


def render_charuco_views(
    spec: CharucoSpec = CharucoSpec(),
    intrinsics: CameraIntrinsics | None = None,
    n_views: int = 8,
    seed: int = 0,
    max_tilt_deg: float = 35.0,
    distance_m: tuple[float, float] = (0.35, 0.55),
    noise_std: float = 2.0,
) -> list[np.ndarray]:
    """Synthetic photos (uint8 grey) of the board ``spec`` seen by a pinhole camera at random poses.

    For testing :func:`calibrate_charuco` against known ``intrinsics`` (default: 640x480, 60 deg field of
    view, no distortion; distortion is not rendered). Tilts are uniform in +-``max_tilt_deg`` about the
    board's x and y axes, any in-plane rotation, the board centred near the optical axis.
    """
    intr = intrinsics or CameraIntrinsics.from_fov(640, 480, 60.0)
    if intr.image_size is None:
        raise SensorError("intrinsics.image_size is needed to render views")
    w, h = intr.image_size
    rng = np.random.default_rng(seed)
    px = 200  # pixels per square of the texture
    margin = px // 2
    tex = spec.image(px, margin)
    ppm = px / spec.square_length  # texture pixels per metre
    bw, bh = spec.squares_x * spec.square_length, spec.squares_y * spec.square_length
    views = []
    for _ in range(n_views):
        tilt = math.radians(max_tilt_deg)
        r = _rot(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-math.pi, math.pi))
        dist = rng.uniform(*distance_m)
        # board centre on the optical axis (jittered); t = centre position - R @ board centre offset
        centre = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), dist])
        t = centre - r @ np.array([bw / 2, bh / 2, 0.0])
        # texture pixel (u, v) -> board metres ((u - margin)/ppm, (v - margin)/ppm, 0)
        s = np.array([[1 / ppm, 0, -margin / ppm], [0, 1 / ppm, -margin / ppm], [0, 0, 1]])
        hmat = intr.camera_matrix @ np.column_stack([r[:, 0], r[:, 1], t]) @ s
        img = cv2.warpPerspective(tex, hmat, (w, h), flags=cv2.INTER_AREA, borderValue=128)
        img = img.astype(np.float64) + rng.normal(0.0, noise_std, img.shape)
        views.append(np.clip(img, 0, 255).astype(np.uint8))
    return views


# ---------------------------------------------------------------------------- extractor
class ArucoExtractor:
    """Camera frames -> end-effect readings of one marker (the marker on top of the operator's block).

    ``process(image, t)`` detects markers, keeps those with ``marker_id`` (``None``: any id), takes the
    marker's angle (:func:`corners_angle`, or from its 3D pose when ``intrinsics`` and ``marker_length_m``
    are given), unwraps it across frames and subtracts the zero offset (:meth:`rezero`).

    No usable marker (none found, only other ids, more than one candidate, a blank or bad frame, a NaN
    time or one before the previous frame) gives a reading that holds the last valid angle with
    ``valid=False`` and ``extra["reason"]``; when the last valid one is older than ``timeout_s`` it is
    also ``stale``. Never raises on a bad frame; counters in :attr:`stats`.

    Unwrapping across a loss: the next detection is put on the branch nearest the held value, so a
    marker lost while the block turns more than 180 degrees comes back off by a multiple of 360.

    Args:
        marker_id: the block's marker id, or ``None`` to accept any single marker.
        dictionary: ArUco dictionary name (default ``DICT_4X4_50``).
        timeout_s: age (s) after which a held value is stale (default 0.5 s: 12 control steps).
        intrinsics: optional :class:`CameraIntrinsics` (corners are undistorted).
        marker_length_m: the marker's side (m); with ``intrinsics``, the angle comes from ``solvePnP``.
        refine: corner refinement (see :func:`make_detector`).
        source: the readings' ``source``.
    """

    def __init__(
        self,
        marker_id: int | None = 0,
        dictionary: str = DEFAULT_DICTIONARY,
        timeout_s: float = 0.5,
        intrinsics: CameraIntrinsics | None = None,
        marker_length_m: float | None = None,
        refine: str = "subpix",
        source: str = "camera",
    ) -> None:
        n = dictionary_size(dictionary)
        if marker_id is not None and not (isinstance(marker_id, (int, np.integer)) and 0 <= int(marker_id) < n):
            raise SensorError(f"marker_id must be None or an int in 0..{n - 1}, got {marker_id!r}")
        if marker_length_m is not None and (finite_float(marker_length_m) is None or marker_length_m <= 0):
            raise SensorError(f"marker_length_m must be a positive length in metres, got {marker_length_m!r}")
        self.marker_id = None if marker_id is None else int(marker_id)
        self.dictionary = dictionary
        self.detector = make_detector(dictionary, refine)
        self.intrinsics = intrinsics
        self.marker_length_m = marker_length_m
        self.source = source
        self._hold = HoldLast(source, timeout_s)
        self._unwrap = Unwrapper()
        self.offset = 0.0
        self.reset()

    @property
    def timeout_s(self) -> float:
        return self._hold.timeout_s

    def reset(self) -> None:
        """Forget the unwrapping branch, the held value and the counters (the zero offset stays)."""
        self._hold.reset()
        self._unwrap.reset()
        self._t: float | None = None
        self.stats = {
            "frames": 0,
            "valid": 0,
            "lost": 0,
            "wrong_id": 0,
            "ambiguous": 0,
            "bad_frames": 0,
            "rejected_time": 0,
        }

    def rezero(self, angle: float = 0.0) -> None:
        """Make the current (last valid) unwrapped angle read as ``angle`` (rad) from now on."""
        a = finite_float(angle)
        if a is None:
            raise SensorError(f"rezero angle must be finite, got {angle!r}")
        if self._unwrap.last is not None:
            self.offset = self._unwrap.last - a
            self._hold.angle = a

    def _pose_angle(self, corners: np.ndarray) -> tuple[float, dict[str, Any]]:
        assert self.intrinsics is not None and self.marker_length_m is not None
        h = self.marker_length_m / 2
        obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(
            obj,
            corners.reshape(4, 1, 2),
            self.intrinsics.camera_matrix,
            self.intrinsics.dist_coeffs,
            flags=cv2.SOLVEPNP_IPPE_SQUARE,
        )
        if not ok:
            return corners_angle(self.intrinsics.undistort(corners)), {}
        x_axis = cv2.Rodrigues(rvec)[0][:, 0]  # the marker's x axis in camera coordinates (x right, y down)
        return float(math.atan2(-x_axis[1], x_axis[0])), {"rvec": rvec.reshape(3), "tvec": tvec.reshape(3)}

    def process(self, image: Any, t: float) -> Reading:
        """One frame taken at time ``t`` (s) -> a :class:`Reading` (see the class docstring)."""
        self.stats["frames"] += 1
        tt, why = check_time(t, self._t)
        if tt is None:
            self.stats["rejected_time"] += 1
            now = self._t if self._t is not None else 0.0
            return self._hold.invalid(now, why or "bad time")
        self._t = tt
        t0 = time.perf_counter()
        try:
            gray = _to_gray(image)
        except SensorError as exc:
            self.stats["bad_frames"] += 1
            return self._hold.invalid(tt, f"bad frame: {exc}")
        corners, ids, _ = self.detector.detectMarkers(gray)
        ms = 1000.0 * (time.perf_counter() - t0)
        ids = np.zeros(0, dtype=int) if ids is None else np.asarray(ids).reshape(-1)
        if ids.size == 0:
            self.stats["lost"] += 1
            return self._hold.invalid(tt, "no marker found", n_markers=0, detection_ms=ms)
        keep = np.arange(ids.size) if self.marker_id is None else np.flatnonzero(ids == self.marker_id)
        if keep.size == 0:
            self.stats["wrong_id"] += 1
            return self._hold.invalid(
                tt,
                f"marker {self.marker_id} not among the ids found {sorted(ids.tolist())}",
                n_markers=int(ids.size),
                ids=ids.tolist(),
                detection_ms=ms,
            )
        if keep.size > 1:
            self.stats["ambiguous"] += 1
            return self._hold.invalid(
                tt,
                f"{keep.size} candidate markers (ids {ids[keep].tolist()}); expected one",
                n_markers=int(ids.size),
                ids=ids.tolist(),
                detection_ms=ms,
            )
        c = np.asarray(corners[int(keep[0])], dtype=np.float64).reshape(4, 2)
        extra: dict[str, Any] = {}
        if self.intrinsics is not None and self.marker_length_m is not None:
            raw, extra = self._pose_angle(c)
        elif self.intrinsics is not None:
            raw = corners_angle(self.intrinsics.undistort(c))
        else:
            raw = corners_angle(c)
        self.stats["valid"] += 1
        angle = self._unwrap(raw) - self.offset
        return self._hold.valid(
            angle, tt, id=int(ids[keep[0]]), corners=c, raw_angle=raw, n_markers=int(ids.size), detection_ms=ms, **extra
        )
