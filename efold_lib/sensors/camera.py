"""A simulated top-down camera over the operator's block, and :class:`CameraSensor` (frames -> readings).

The simulated camera draws with OpenCV/NumPy, no MuJoCo: a dark table, the block's light top face
with its ArUco marker turned by the block's angle (``cv2.warpAffine`` of a supersampled texture, so
edges are anti-aliased), then optional lighting change, an occluding finger, lens blur and sensor
noise, at a set resolution and frame rate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Protocol

import cv2
import numpy as np

from efold_lib.sensors.aruco import DEFAULT_DICTIONARY, ArucoExtractor, marker_image
from efold_lib.sensors.base import Reading, SensorError, check_time, finite_float

__all__ = ["FrameSource", "SimulatedCamera", "CameraSensor", "simulated_camera_sensor"]


class FrameSource(Protocol):
    """Something that yields camera frames: ``frame(true_angle, t) -> (image | None, timestamp)``.

    ``None`` means "no new frame since the last call" (frame rate not reached, device hiccup).
    """

    source: str

    def frame(
        self, true_angle: float | None = None, t: float | None = None
    ) -> tuple[np.ndarray | None, float]: ...  # pragma: no cover


_SKIN_GREY = 184.0  # grey level of the occluding finger (luma of a light skin tone)


class SimulatedCamera:
    """Top-down camera over the operator's block with an ArUco marker on top (a :class:`FrameSource`).

    Geometry: the block's top face (``block_mm`` square) carries the marker (``marker_mm`` black square
    incl. its black border; white around it), seen at ``px_per_mm`` pixels per millimetre: the default 2.0
    is a 640-pixel-wide, 60-degree lens about 0.28 m above the block, so a 40 mm marker is 80 px wide.

    Image effects (all attributes may be changed between frames, e.g. ``cam.occlusion = 0.6``):

    * ``noise_std``: Gaussian sensor noise, grey levels (0-255) per pixel and channel;
    * ``blur_sigma``: Gaussian lens blur, pixels;
    * ``gain``, ``bias``: lighting change, ``out = gain * in + bias`` (grey levels);
    * ``gradient``: uneven light, brightness falls off linearly by this fraction from left to right;
    * ``occlusion``: fraction (0-1) of the marker covered by a finger coming in from the left;
    * ``jitter_px``: random shift of the block per frame (the operator's hand is not a fixture), pixels;
    * ``occlusion_windows``: ``(t_start, t_end, fraction)`` in seconds: the finger covers ``fraction`` of the
      marker for frames taken in ``[t_start, t_end)`` (on top of ``occlusion``), for scripted loss demos;
    * ``distractors``: extra markers ``(id, (x_px, y_px), angle_rad)`` on the table.

    Angle error of :class:`ArucoExtractor` on these frames (tested over the full circle, see
    ``tests/test_sensors.py``): clean frames (no noise, no blur) <= 1 deg (measured max 0.3 deg); the
    defaults (noise 3, blur 0.8, 80 px marker) <= 0.5 deg (max 0.1); noise 8 + blur 1.5 <= 1 deg (max 0.25);
    the same with a 40 px marker (``px_per_mm=1``) <= 2.5 deg (max 1.4); dim, uneven light (gain 0.5,
    bias 30, gradient 0.5) <= 0.5 deg. A finger across the marker's black border loses it (from 5-15 %
    of the marker covered: ArUco needs the whole square outline).

    ``render(angle)`` draws one RGB uint8 frame (height, width, 3) with the block turned by ``angle`` (rad,
    counter-clockwise seen from above). ``frame(true_angle, t)`` does so at most ``fps`` times per second
    and returns ``(None, t)`` in between. ``seed`` seeds noise and jitter.
    """

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        marker_id: int = 0,
        dictionary: str = DEFAULT_DICTIONARY,
        block_mm: float = 50.0,
        marker_mm: float = 40.0,
        px_per_mm: float = 2.0,
        noise_std: float = 3.0,
        blur_sigma: float = 0.8,
        gain: float = 1.0,
        bias: float = 0.0,
        gradient: float = 0.0,
        occlusion: float = 0.0,
        jitter_px: float = 0.0,
        distractors: Sequence[tuple[int, tuple[float, float], float]] = (),
        occlusion_windows: Sequence[tuple[float, float, float]] = (),
        center: tuple[float, float] | None = None,
        supersample: int = 3,
        seed: int | None = None,
        source: str = "simulated-camera",
    ) -> None:
        for name, v, lo in (("width", width, 16), ("height", height, 16)):
            if not isinstance(v, (int, np.integer)) or v < lo:
                raise SensorError(f"{name} must be an int >= {lo}, got {v!r}")
        for name, v in (("fps", fps), ("block_mm", block_mm), ("marker_mm", marker_mm), ("px_per_mm", px_per_mm)):
            if finite_float(v) is None or v <= 0:
                raise SensorError(f"{name} must be a positive number, got {v!r}")
        if marker_mm > block_mm:
            raise SensorError(f"marker_mm ({marker_mm}) must not exceed block_mm ({block_mm})")
        self.width, self.height = int(width), int(height)
        self.fps = float(fps)
        self.marker_id = int(marker_id)
        self.dictionary = dictionary
        self.block_mm, self.marker_mm, self.px_per_mm = float(block_mm), float(marker_mm), float(px_per_mm)
        self.noise_std, self.blur_sigma = float(noise_std), float(blur_sigma)
        self.gain, self.bias, self.gradient = float(gain), float(bias), float(gradient)
        self.occlusion = float(occlusion)
        self.jitter_px = float(jitter_px)
        self.distractors = list(distractors)
        self.occlusion_windows = [(float(a), float(b), float(f)) for a, b, f in occlusion_windows]
        self.center = (self.width / 2.0, self.height / 2.0) if center is None else (float(center[0]), float(center[1]))
        self.ss = max(1, int(supersample))
        self.rng = np.random.default_rng(seed)
        self.source = source
        self._tex_cache: dict[tuple[int, float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._bg: np.ndarray | None = None
        self._bank: np.ndarray | None = None
        self._ramp: np.ndarray | None = None
        self._next_frame_t: float | None = None
        self._last_t: float | None = None
        self.frames = 0

    @property
    def marker_px(self) -> float:
        """Side of the marker's black square in the image, pixels."""
        return self.marker_mm * self.px_per_mm

    def _texture(self, marker_id: int, block_mm: float, marker_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Supersampled grey texture of a block face with its marker, and its mask (both square)."""
        key = (marker_id, block_mm, marker_mm)
        if key not in self._tex_cache:
            b = max(8, int(round(block_mm * self.px_per_mm * self.ss)))
            m = max(6, int(round(marker_mm * self.px_per_mm * self.ss)))
            tex = np.full((b, b), 235, np.uint8)
            edge = max(1, b // 60)
            tex[:edge, :] = tex[-edge:, :] = tex[:, :edge] = tex[:, -edge:] = 185  # the block's bevelled rim
            o = (b - m) // 2
            tex[o : o + m, o : o + m] = np.where(marker_image(marker_id, m, self.dictionary) > 127, 235, 20)
            self._tex_cache[key] = (tex, np.ones((b, b), np.float32))
        return self._tex_cache[key]

    def _paste(self, canvas: np.ndarray, tex: np.ndarray, mask: np.ndarray, cx: float, cy: float, angle: float) -> None:
        """Composite ``tex`` turned by ``angle`` (rad, counter-clockwise) centred at (cx, cy) onto ``canvas``."""
        ss = self.ss
        half = 0.5 * math.sqrt(2.0) * tex.shape[0] / ss + 2
        x0, y0 = int(math.floor(cx - half)), int(math.floor(cy - half))
        x1, y1 = int(math.ceil(cx + half)), int(math.ceil(cy + half))
        w, h = x1 - x0, y1 - y0
        tc = (tex.shape[1] - 1) / 2.0
        rot = cv2.getRotationMatrix2D((tc, tc), math.degrees(angle), 1.0)
        # centre of the ROI in supersampled pixel coordinates (pixel centres at (i + 0.5) * ss - 0.5)
        rot[:, 2] += np.array([(cx - x0) * ss - 0.5 - tc, (cy - y0) * ss - 0.5 - tc])
        big_t = cv2.warpAffine(tex, rot, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=0)
        big_m = cv2.warpAffine(mask, rot, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=0)
        small_t = cv2.resize(big_t.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        small_m = cv2.resize(big_m, (w, h), interpolation=cv2.INTER_AREA)
        # clip the ROI to the canvas
        cx0, cy0 = max(x0, 0), max(y0, 0)
        cx1, cy1 = min(x1, canvas.shape[1]), min(y1, canvas.shape[0])
        if cx1 <= cx0 or cy1 <= cy0:
            return
        sub_t = small_t[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        sub_m = small_m[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        region = canvas[cy0:cy1, cx0:cx1]
        region *= 1.0 - sub_m
        region += sub_m * sub_t

    def _background(self) -> np.ndarray:
        if self._bg is None or self._bg.shape != (self.height, self.width):
            yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float32)
            self._bg = (55.0 + 6.0 * np.sin(xx / 23.0) * np.cos(yy / 31.0)).astype(np.float32)  # a dull table
            self._ramp = (xx[0] / max(1, self.width - 1)).astype(np.float32)
        return self._bg

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Unit Gaussian noise of ``shape``: a window at a random offset into a bank of 4 frames' worth (fast)."""
        n = int(np.prod(shape))
        if self._bank is None or self._bank.size < 4 * n:
            self._bank = self.rng.standard_normal(4 * n, dtype=np.float32)
        o = int(self.rng.integers(0, self._bank.size - n + 1))
        return self._bank[o : o + n].reshape(shape)

    def render(self, angle: float, t: float | None = None) -> np.ndarray:
        """One RGB uint8 frame with the block at ``angle`` (rad); effects as set on the attributes.

        ``t`` (s) selects the ``occlusion_windows`` that apply. The camera is monochrome (three equal
        channels): the extractor works on grey levels anyway.
        """
        a = finite_float(angle)
        if a is None:
            raise SensorError(f"angle must be finite, got {angle!r}")
        canvas = self._background().copy()
        for mid, (dx, dy), da in self.distractors:
            tex, mask = self._texture(int(mid), self.marker_mm * 1.25, self.marker_mm)
            self._paste(canvas, tex, mask, float(dx), float(dy), float(da))
        cx, cy = self.center
        if self.jitter_px > 0:
            cx, cy = cx + self.rng.normal(0, self.jitter_px), cy + self.rng.normal(0, self.jitter_px)
        tex, mask = self._texture(self.marker_id, self.block_mm, self.marker_mm)
        self._paste(canvas, tex, mask, cx, cy, a)
        occ = self.occlusion
        if t is not None:
            occ = max([occ] + [f for t0, t1, f in self.occlusion_windows if t0 <= t < t1])
        occ = float(np.clip(occ, 0.0, 1.0))
        if occ > 0:  # a finger from the left, its tip at `occ` of the marker's width
            m = self.marker_px
            tip_x = cx - m / 2 + occ * m
            thick = 0.45 * m
            p0 = (-10, int(round(cy - thick / 2)))
            p1 = (int(round(tip_x - thick / 2)), int(round(cy + thick / 2)))
            cv2.rectangle(canvas, p0, p1, _SKIN_GREY, -1, cv2.LINE_AA)
            cv2.circle(canvas, (p1[0], int(round(cy))), int(round(thick / 2)), _SKIN_GREY, -1, cv2.LINE_AA)
        if self.gradient:
            canvas *= 1.0 - self.gradient * self._ramp[None, :]
        if self.gain != 1.0 or self.bias != 0.0:
            canvas = self.gain * canvas + self.bias
        if self.blur_sigma > 0:
            canvas = cv2.GaussianBlur(canvas, (0, 0), self.blur_sigma)
        if self.noise_std > 0:
            canvas += self.noise_std * self._noise(canvas.shape)
        grey = np.clip(canvas, 0, 255).astype(np.uint8)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)

    def reset(self) -> None:
        self._next_frame_t = None
        self._last_t = None
        self.frames = 0

    def frame(self, true_angle: float | None = None, t: float | None = None) -> tuple[np.ndarray | None, float]:
        """A frame of the block at ``true_angle`` (rad) if one is due at time ``t`` (s), else ``(None, t)``.

        Frames are due every ``1/fps`` s from the first call. A NaN/inf angle raises ``SensorError``
        (the caller, :class:`CameraSensor`, counts it).
        """
        if true_angle is None or t is None:
            raise SensorError("SimulatedCamera.frame needs the block's true angle and the time")
        tt = float(t)
        if self._next_frame_t is not None and tt + 1e-9 < self._next_frame_t:
            return None, tt
        img = self.render(true_angle, tt)
        period = 1.0 / self.fps
        self._next_frame_t = (
            tt + period
            if self._next_frame_t is None
            else self._next_frame_t + period * max(1, math.floor((tt + 1e-9 - self._next_frame_t) / period) + 1)
        )
        self.frames += 1
        return img, tt


class CameraSensor:
    """A camera (simulated or real) plus an :class:`ArucoExtractor`: a :class:`Sensor` of the block's angle.

    ``read(true_angle, t)``: asks ``camera.frame(true_angle, t)`` for a frame (a simulated camera draws the
    block at ``true_angle``; a real one ignores it and stamps frames with the host's monotonic clock when ``t``
    is ``None``) and passes it to the extractor. When no new frame is due the previous reading is returned
    again (``extra["new"] = False``), its ``stale`` flag updated for the current time.
    """

    def __init__(self, camera: FrameSource, extractor: ArucoExtractor | None = None) -> None:
        self.camera = camera
        self.extractor = extractor or ArucoExtractor()
        self.source = self.extractor.source
        self.last_frame: np.ndarray | None = None
        self.rejected = 0
        self._last: Reading | None = None
        self._t: float | None = None

    def read(self, true_angle: float | None = None, t: float | None = None) -> Reading:
        ex = self.extractor
        if t is not None:
            tt, why = check_time(t, self._t)
            if tt is None:
                self.rejected += 1
                return ex._hold.invalid(self._t if self._t is not None else 0.0, why or "bad time")
        if isinstance(self.camera, SimulatedCamera) and finite_float(true_angle) is None:
            self.rejected += 1
            now = float(t) if t is not None else (self._t or 0.0)
            return ex._hold.invalid(now, f"true angle {true_angle!r} is not a finite number")
        img, ts = self.camera.frame(true_angle, t)
        now = ts if t is None else float(t)
        self._t = now
        if img is None:
            if self._last is None:
                return ex._hold.invalid(now, "no frame yet")
            tv = ex._hold.t_valid
            stale = tv is None or now - tv > ex.timeout_s
            return dataclasses.replace(self._last, stale=bool(stale), extra={**self._last.extra, "new": False})
        self.last_frame = img
        self._last = ex.process(img, ts)
        return self._last

    def rezero(self, angle: float = 0.0) -> None:
        self.extractor.rezero(angle)

    def reset(self) -> None:
        self.extractor.reset()
        if hasattr(self.camera, "reset"):
            self.camera.reset()
        self._last = None
        self._t = None
        self.rejected = 0

    def close(self) -> None:
        if hasattr(self.camera, "close"):
            self.camera.close()


def simulated_camera_sensor(
    seed: int | None = None, timeout_s: float = 0.5, extractor_id: int | None = None, **camera_kw: Any
) -> CameraSensor:
    """A :class:`CameraSensor` over a :class:`SimulatedCamera` (``camera_kw``), tracking the camera's marker id
    (or ``extractor_id``), with the same dictionary."""
    cam = SimulatedCamera(seed=seed, **camera_kw)
    ex = ArucoExtractor(
        marker_id=cam.marker_id if extractor_id is None else extractor_id,
        dictionary=cam.dictionary,
        timeout_s=timeout_s,
    )
    return CameraSensor(cam, ex)
