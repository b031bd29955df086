"""The webcam of the browser that shows the notebook, as the operator's camera (an ``anywidget`` widget).

When JupyterLab runs on another machine (a lab server, a container, a cloud notebook), ``cv2.VideoCapture``
in the kernel cannot reach the student's webcam. :class:`BrowserCamera` asks the *browser* for it instead:

* in the browser, ``navigator.mediaDevices.getUserMedia`` opens the camera; every ``1 / fps_target`` s the
  newest video frame is drawn into a canvas ``width`` pixels wide (320 by default: ArUco detection on a
  320x240 frame takes a few ms), encoded as JPEG (``quality``) and sent to the kernel as a binary widget
  message; the browser measures the frame rate it sends (:attr:`BrowserCamera.browser_fps`);
* in the kernel, the newest frame is kept; :meth:`BrowserCamera.frame` decodes it on demand, so the
  widget is a frame source (``frame(true_angle, t) -> (image | None, t)``) for the same
  :class:`~efold_lib.sensors.CameraSensor` and :class:`~efold_lib.sensors.ArucoExtractor` that a
  kernel-side webcam feeds (:func:`browser_camera_sensor`).

The camera runs only while :attr:`BrowserCamera.enabled` is true (the teleoperation app sets it when the
browser camera is picked as the source). A refused permission, a browser without a camera or a page that
is not a secure context (``getUserMedia`` needs https or ``http://localhost``) sets :attr:`status` to a
sentence that says so; no frames arrive, the reading goes invalid and then stale, and the safety layer
HOLDs the block. Nothing raises in the kernel.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import anywidget
import cv2
import numpy as np
import traitlets

__all__ = ["BrowserCamera", "browser_camera_sensor"]

_ESM = r"""
function describe(e) {
  const name = (e && e.name) || "Error";
  const msg = (e && e.message) || String(e);
  if (name === "NotAllowedError" || name === "SecurityError") return `permission refused (${name}: ${msg})`;
  if (name === "NotFoundError" || name === "OverconstrainedError" || name === "DevicesNotFoundError")
    return `no camera found (${name}: ${msg})`;
  if (name === "NotReadableError") return `camera busy or unreadable (${name}: ${msg})`;
  return `camera error (${name}: ${msg})`;
}

function render({ model, el }) {
  const box = document.createElement("div");
  box.className = "efold-browser-camera";
  const video = document.createElement("video");
  video.muted = true;
  video.playsInline = true;
  video.autoplay = true;
  video.width = model.get("preview_width");
  video.style.display = "none";
  const label = document.createElement("div");
  label.className = "efold-browser-camera-status";
  box.append(label, video);
  el.appendChild(box);
  const canvas = document.createElement("canvas");
  let stream = null, timer = null, busy = false, opening = false;
  let seq = 0, windowStart = performance.now(), windowCount = 0;

  function show() {
    const fps = model.get("browser_fps");
    const streaming = model.get("status") === "streaming";
    label.textContent = `browser camera: ${model.get("status")}` + (streaming ? ` | ${fps.toFixed(1)} fps sent` : "");
    label.dataset.fps = String(fps);
    video.style.display = streaming ? "" : "none";
  }
  function setStatus(text) {
    model.set("status", text);
    model.save_changes();
    show();
  }
  function countFrame() {
    windowCount += 1;
    const now = performance.now();
    if (now - windowStart >= 1000) {
      model.set("browser_fps", (windowCount * 1000) / (now - windowStart));
      model.save_changes();
      windowCount = 0;
      windowStart = now;
      show();
    }
  }
  function grab() {
    if (busy || !stream || video.readyState < 2 || !video.videoWidth) return;
    const w = model.get("width");
    const h = Math.max(1, Math.round((w * video.videoHeight) / video.videoWidth));
    canvas.width = w;
    canvas.height = h;
    canvas.getContext("2d").drawImage(video, 0, 0, w, h);
    busy = true;
    canvas.toBlob(async (blob) => {
      try {
        if (blob && stream) {
          const buf = await blob.arrayBuffer();
          seq += 1;
          model.send({ kind: "frame", seq, width: w, height: h }, undefined, [buf]);
          countFrame();
        }
      } finally {
        busy = false;
      }
    }, "image/jpeg", model.get("quality"));
  }
  function close() {
    if (timer) clearInterval(timer);
    timer = null;
    if (stream) stream.getTracks().forEach((t) => t.stop());
    stream = null;
    video.srcObject = null;
  }
  async function open() {
    if (stream || opening) return;
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      setStatus("no camera access on this page (getUserMedia needs https or http://localhost)");
      return;
    }
    opening = true;
    setStatus("asking the browser for the camera");
    try {
      stream = await navigator.mediaDevices.getUserMedia({ video: { width: { ideal: 640 }, height: { ideal: 480 } },
                                                            audio: false });
    } catch (e) {
      stream = null;
      opening = false;
      setStatus(describe(e));
      return;
    }
    opening = false;
    if (!model.get("enabled")) { close(); return; }
    video.srcObject = stream;
    try { await video.play(); } catch (e) { /* autoplay of a muted video is allowed; frames still arrive */ }
    windowStart = performance.now();
    windowCount = 0;
    setStatus("streaming");
    timer = setInterval(grab, 1000 / Math.max(1, model.get("fps_target")));
  }
  model.on("change:enabled", () => {
    if (model.get("enabled")) open();
    else { close(); setStatus("off"); }
  });
  model.on("change:status", show);
  model.on("change:browser_fps", show);
  show();
  if (model.get("enabled")) open();
  return () => close();
}
export default { render };
"""

_CSS = """
.efold-browser-camera { font-size: 12px; color: #444; }
.efold-browser-camera video { display: block; margin-top: 2px; transform: scaleX(-1); }
"""


class BrowserCamera(anywidget.AnyWidget):
    """The browser's webcam as a frame source (see the module docstring).

    Keyword arguments (widget traits): ``width`` (pixels of the frames sent, default 320), ``fps_target``
    (frames per second asked for, default 20), ``quality`` (JPEG quality 0.1-1, default 0.8),
    ``preview_width`` (the preview video's width). Set by the browser: ``status`` (``"off"``,
    ``"streaming"`` or a sentence on why not), ``browser_fps`` (frame rate measured in the browser).
    """

    _esm = _ESM
    _css = _CSS
    enabled = traitlets.Bool(False).tag(sync=True)
    width = traitlets.Int(320).tag(sync=True)
    fps_target = traitlets.Float(20.0).tag(sync=True)
    quality = traitlets.Float(0.8).tag(sync=True)
    preview_width = traitlets.Int(160).tag(sync=True)
    status = traitlets.Unicode("off").tag(sync=True)
    browser_fps = traitlets.Float(0.0).tag(sync=True)

    def __init__(self, **kw: Any) -> None:
        for name, lo, hi in (("width", 32, 1920), ("fps_target", 1.0, 60.0), ("quality", 0.1, 1.0)):
            if name in kw:
                v = kw[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):
                    raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        super().__init__(**kw)
        self.source = "browser-camera"
        self._lock = threading.Lock()
        self._latest: tuple[bytes, float] | None = None
        self._seq = 0
        self._given = 0
        self.frames = 0
        """Frames received from the browser."""
        self.bad_frames = 0
        """Frames that did not decode as an image."""
        self.on_msg(self._on_msg)

    def _on_msg(self, _widget: Any, content: Any, buffers: Any) -> None:
        if isinstance(content, dict) and content.get("kind") == "frame" and buffers:
            self.receive(bytes(buffers[0]))

    def receive(self, jpeg: bytes, t: float | None = None) -> None:
        """Take one encoded frame (what the browser sends), stamped ``t`` (default: now, monotonic)."""
        with self._lock:
            self._latest = (bytes(jpeg), time.monotonic() if t is None else float(t))
            self._seq += 1
            self.frames += 1

    def frame(self, true_angle: float | None = None, t: float | None = None) -> tuple[np.ndarray | None, float]:
        """The newest frame (BGR uint8) and its arrival time, or ``(None, now)`` when none arrived since the last
        call or it did not decode (counted in :attr:`bad_frames`)."""
        with self._lock:
            if self._latest is None or self._seq == self._given:
                return None, time.monotonic()
            self._given = self._seq
            data, ts = self._latest
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.size == 0:
            self.bad_frames += 1
            return None, ts
        return img, ts

    @property
    def streaming(self) -> bool:
        """The browser says frames are flowing."""
        return self.status == "streaming"

    def start(self) -> None:
        """Ask the browser to open its camera (a permission prompt may appear there)."""
        self.enabled = True

    def stop(self) -> None:
        """Close the camera in the browser."""
        self.enabled = False

    def reset(self) -> None:
        """Forget frames not read yet."""
        with self._lock:
            self._given = self._seq

    def close(self) -> None:
        self.enabled = False
        super().close()


def browser_camera_sensor(camera: Any = None, marker_id: int | None = 0, timeout_s: float = 0.5, **kw: Any) -> Any:
    """A :class:`~efold_lib.sensors.CameraSensor` of ``camera`` (default a new :class:`BrowserCamera`) with an
    :class:`~efold_lib.sensors.ArucoExtractor` for ``marker_id`` (the printed marker; ``kw`` go to the extractor)."""
    from efold_lib.sensors.aruco import ArucoExtractor
    from efold_lib.sensors.camera import CameraSensor

    cam = camera if camera is not None else BrowserCamera()
    return CameraSensor(cam, ArucoExtractor(marker_id=marker_id, timeout_s=timeout_s, source="browser-camera", **kw))
