"""Interactive demo for the notebooks: turn a simulated operator block, watch the camera and both sensors."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from efold_lib.common import DT
from efold_lib.sensors.aruco import MarkerDetection, draw_detections
from efold_lib.sensors.camera import simulated_camera_sensor
from efold_lib.sensors.imu import SimulatedImu

__all__ = ["BlockDemo"]

CONTROL_DT = DT
"""The demo's step (s): the control period."""


class BlockDemo:
    """A simulated operator block read by a camera (:func:`simulated_camera_sensor`) and an IMU at once.

    :meth:`move_to` turns the block to a new angle over ``move_s`` seconds (both sensors read every 0.04 s
    on the way, so the IMU integrates the motion) and returns the last frame with the detection drawn and
    both readings. :meth:`widget` wraps it in ipywidgets sliders (angle, occlusion, pixel noise).
    """

    def __init__(self, seed: int = 0, move_s: float = 0.4, **camera_kw: Any) -> None:
        camera_kw.setdefault("width", 480)
        camera_kw.setdefault("height", 360)
        self.camera_sensor = simulated_camera_sensor(seed=seed, fps=25.0, **camera_kw)
        self.imu = SimulatedImu(seed=seed)
        self.imu.calibrate(2.0)
        self.move_s = float(move_s)
        self.t = 0.0
        self.angle = 0.0
        self.last = self._read()

    def _read(self) -> dict[str, Any]:
        cam = self.camera_sensor.read(self.angle, self.t)
        imu = self.imu.read(self.angle, self.t)
        return {"t": self.t, "true": self.angle, "camera": cam, "imu": imu}

    def move_to(self, angle: float, occlusion: float | None = None, noise_std: float | None = None) -> dict[str, Any]:
        """Turn the block to ``angle`` (rad) over ``move_s`` s; returns ``{"t", "true", "camera", "imu", "frame"}``."""
        cam = self.camera_sensor.camera
        if occlusion is not None:
            cam.occlusion = float(occlusion)
        if noise_std is not None:
            cam.noise_std = float(noise_std)
        start, n = self.angle, max(1, round(self.move_s / CONTROL_DT))
        for k in range(1, n + 1):
            s = k / n
            self.t += CONTROL_DT
            self.angle = start + (angle - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)  # minimum jerk
            self.last = self._read()
        self.last["frame"] = self.annotated()
        return self.last

    def annotated(self) -> np.ndarray:
        """The camera's last frame (RGB) with the detected marker and the three angles drawn."""
        frame = self.camera_sensor.last_frame
        r = self.last["camera"]
        dets = [MarkerDetection(r.extra["id"], r.extra["corners"], float(r.extra["raw_angle"]))] if r.valid else []
        out = draw_detections(frame, dets)
        lines = [
            f"true   {math.degrees(self.last['true']):8.2f} deg",
            f"camera {math.degrees(r.angle):8.2f} deg" + ("" if r.valid else " (held, marker lost)"),
            f"imu    {math.degrees(self.last['imu'].angle):8.2f} deg",
        ]
        for i, text in enumerate(lines):
            cv2.putText(out, text, (8, 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
        return out

    def widget(self):
        """ipywidgets UI: sliders for the block's angle (deg), occlusion and pixel noise; image and readings."""
        import ipywidgets as w

        angle = w.FloatSlider(value=math.degrees(self.angle), min=-360, max=360, step=1, description="angle (deg)")
        occ = w.FloatSlider(value=0.0, min=0.0, max=1.0, step=0.05, description="occlusion")
        noise = w.FloatSlider(
            value=self.camera_sensor.camera.noise_std, min=0.0, max=20.0, step=1.0, description="noise"
        )
        image = w.Image(format="png")
        text = w.HTML()

        def update(_: Any = None) -> None:
            out = self.move_to(math.radians(angle.value), occ.value, noise.value)
            image.value = cv2.imencode(".png", cv2.cvtColor(out["frame"], cv2.COLOR_RGB2BGR))[1].tobytes()
            c, i = out["camera"], out["imu"]
            text.value = (
                f"t = {out['t']:.2f} s | camera: valid={c.valid}, stale={c.stale}, "
                f"error {math.degrees(c.angle - out['true']):+.2f} deg | "
                f"IMU error {math.degrees(i.angle - out['true']):+.3f} deg"
            )

        for s in (angle, occ, noise):
            s.observe(update, names="value")
        update()
        return w.VBox([w.HBox([angle, occ, noise]), image, text])
