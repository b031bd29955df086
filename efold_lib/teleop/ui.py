"""The JupyterLab teleoperation app: an ipywidgets front end on :class:`~efold_lib.teleop.loop.TeleopLoop`.

:class:`TeleopApp` shows

* a ``FloatSlider``: the operator's block angle (rad), moved by the user, or by the stand-in from code;
* a source dropdown: the slider directly, a simulated IMU or a simulated ArUco camera on top of
  the slider (the operator's block seen through the sensor model), a webcam when one is present;
* Start / Stop / E-stop / Reset buttons;
* an ``ipywidgets.Image`` live view of the rendered hand (side view, the goal as the ghost block;
  240x240 JPEG by default, one frame per control step unless the loop runs late);
* a strip chart (an image drawn with NumPy: block angle and goal over the last seconds, HOLD shaded);
* a status line: source, reading valid/stale, HOLD, drops, e-stop, loop timing, frame rate.

The loop runs as an **asyncio task** (:meth:`TeleopApp.start`), so the kernel keeps handling
widget messages; never a blocking ``while`` loop in a cell. In CI, :meth:`TeleopApp.start` with
``driver=StandInOperator(...)`` runs a second task that sets ``slider.value`` from code, and
``await app.wait(seconds)`` lets both run for a while.

Rendering needs an OpenGL context (MuJoCo's default on a desktop; ``MUJOCO_GL=egl`` on a server,
set *before* Python starts, never from a notebook). Without one the app runs without the live view
and says so in the status line.
"""

from __future__ import annotations

import asyncio
import io
import math
import os
import time
from collections import deque
from typing import Any

import numpy as np

from efold_lib.goals import DT
from efold_lib.teleop.loop import StepRecord, TeleopLoop
from efold_lib.teleop.safety import SafetyLayer
from efold_lib.teleop.sources import (
    DeviceSource,
    SensorSource,
    SliderSource,
    make_camera_sensor,
    make_device_sensor,
    make_imu_sensor,
)

__all__ = ["SOURCE_LABELS", "StripChart", "TeleopApp", "encode_image", "webcam_available"]

SOURCE_LABELS: dict[str, str] = {"slider": "slider (direct)", "imu": "simulated IMU", "camera": "simulated camera",
                                 "webcam": "webcam + printed marker"}

_GOAL_RGB = np.array([255, 127, 14], np.uint8)  # orange
_ANGLE_RGB = np.array([31, 119, 180], np.uint8)  # blue
_OPERATOR_RGB = np.array([150, 150, 150], np.uint8)


def webcam_available() -> bool:
    """Whether a webcam device node exists (Linux ``/dev/video*``) and :mod:`efold_lib.sensors` can read it."""
    import glob

    if not glob.glob("/dev/video*"):
        return False
    try:
        from efold_lib import sensors

        return callable(getattr(sensors, "WebcamSource", None))
    except ImportError:  # pragma: no cover
        return False


def encode_image(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 80) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG or PNG bytes (Pillow)."""
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(rgb))
    if fmt == "jpeg":
        img.save(buf, format="JPEG", quality=quality)
    else:
        img.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class StripChart:
    """A scrolling chart of goal and block angle drawn into an RGB array (no matplotlib: ~1 ms per frame).

    ``seconds`` of history, ``width`` x ``height`` pixels; the y range follows the data (at least 1 rad).
    """

    def __init__(self, seconds: float = 10.0, width: int = 360, height: int = 120) -> None:
        self.n = max(2, int(round(seconds / DT)))
        self.width, self.height = int(width), int(height)
        self.goal: deque[float] = deque(maxlen=self.n)
        self.angle: deque[float] = deque(maxlen=self.n)
        self.operator: deque[float] = deque(maxlen=self.n)
        self.hold: deque[bool] = deque(maxlen=self.n)
        self.y_range = (-1.0, 1.0)

    def append(self, goal: float, angle: float, hold: bool = False, operator: float | None = None) -> None:
        self.goal.append(float(goal))
        self.angle.append(float(angle))
        self.hold.append(bool(hold))
        self.operator.append(math.nan if operator is None else float(operator))

    def clear(self) -> None:
        for d in (self.goal, self.angle, self.operator, self.hold):
            d.clear()

    def _trace(self, img: np.ndarray, values: np.ndarray, lo: float, hi: float, rgb: np.ndarray) -> None:
        h, w = self.height, self.width
        m = values.size
        if m < 2:
            return
        x = np.linspace(0, w - 1, self.n)[-m:].round().astype(int) if m <= self.n else np.arange(m)
        y = (h - 1) - (values - lo) / (hi - lo) * (h - 1)
        y = np.clip(np.nan_to_num(y, nan=-1e9), -1, h)
        ok = np.isfinite(values)
        rows = np.arange(h)[:, None]
        for j in range(1, m):
            if not (ok[j] and ok[j - 1]):
                continue
            x0, x1 = x[j - 1], x[j]
            y0, y1 = sorted((y[j - 1], y[j]))
            cols = slice(x0 + 1 if x1 > x0 else x0, x1 + 1)
            band = (rows >= math.floor(y0) - 0.5) & (rows <= math.ceil(y1) + 0.5)
            img[:, cols][band[:, 0]] = rgb

    def image(self) -> np.ndarray:
        """The chart as RGB uint8 (height, width, 3)."""
        h, w = self.height, self.width
        img = np.full((h, w, 3), 255, np.uint8)
        g, a, o = (np.asarray(d, dtype=np.float64) for d in (self.goal, self.angle, self.operator))
        if g.size:
            both = np.concatenate([g, a, o[np.isfinite(o)]])
            lo, hi = float(both.min()), float(both.max())
            mid, span = 0.5 * (lo + hi), max(1.0, (hi - lo) * 1.15)
            lo, hi = mid - span / 2, mid + span / 2
        else:
            lo, hi = -1.0, 1.0
        self.y_range = (lo, hi)
        m = g.size
        if m:
            x = np.linspace(0, w - 1, self.n)[-m:].round().astype(int)
            hold = np.asarray(self.hold, dtype=bool)
            for j in np.flatnonzero(hold):
                img[:, x[j]: x[j] + max(1, w // self.n + 1)] = (235, 235, 235)
        for level in np.arange(math.ceil(lo / (math.pi / 2)), math.floor(hi / (math.pi / 2)) + 1) * (math.pi / 2):
            r = int(round((h - 1) - (level - lo) / (hi - lo) * (h - 1)))
            if 0 <= r < h:
                img[r, ::4] = (190, 190, 190) if level else (120, 120, 120)
        self._trace(img, o, lo, hi, _OPERATOR_RGB)
        self._trace(img, g, lo, hi, _GOAL_RGB)
        self._trace(img, a, lo, hi, _ANGLE_RGB)
        return img


class TeleopApp:
    """The teleoperation app (see the module docstring).

    Args:
        policy: a policy object or name (default ``"efold-authors"``).
        env: an environment (default a new dense one without time limit).
        sources: the source kinds offered in the dropdown (default slider, imu, camera, plus webcam when present).
        size: side of the live view in pixels (square, default 240).
        camera: ``"side"`` (goal shown as the ghost block) or ``"top"``.
        chart_seconds: history of the strip chart (s).
        seed: environment and sensor seed.
        log: optional path of a run log (appended to; see :mod:`efold_lib.teleop.runlog`).
        render: draw the live view (``False``: chart and status only).
        safety: the safety layer (default settings).
        view_slack_s: how late (s) a frame may make the next control step; frames that would be later are skipped
            (default half a period: at most 20 ms of jitter, the 40 ms schedule is kept on average).
        fast_render: render the live view without multisample anti-aliasing (about 3x faster with a software
            OpenGL such as EGL on llvmpipe: ~13 ms instead of ~35 ms for 240x240 here); only the app's own
            renderer is affected.
    """

    def __init__(
        self,
        policy: Any = "efold-authors",
        env: Any = None,
        sources: tuple[str, ...] | None = None,
        size: int = 240,
        camera: str = "side",
        chart_seconds: float = 10.0,
        seed: int = 0,
        log: str | os.PathLike[str] | None = None,
        render: bool = True,
        safety: SafetyLayer | None = None,
        view_slack_s: float = 0.5 * DT,
        fast_render: bool = True,
    ) -> None:
        import ipywidgets as W

        self.view_slack_s = float(view_slack_s)
        self.fast_render = bool(fast_render)
        if isinstance(policy, str):
            from efold_lib.policies import load_policy

            self.policy_name = policy
            policy = load_policy(policy)
        else:
            self.policy_name = str(getattr(policy, "name", None) or type(policy).__name__)
        if sources is None:
            sources = ("slider", "imu", "camera") + (("webcam",) if webcam_available() else ())
        self.kinds = tuple(sources)
        self.size = int(size)
        self.camera = camera
        self.seed = int(seed)
        self.render_enabled = bool(render)
        self.render_error: str | None = None
        self.chart = StripChart(chart_seconds)

        self.slider = W.FloatSlider(value=0.0, min=-math.pi, max=math.pi, step=0.01, description="operator (rad)",
                                    continuous_update=True, readout_format=".2f",
                                    layout=W.Layout(width="420px"), style={"description_width": "100px"})
        self.dropdown = W.Dropdown(options=[(SOURCE_LABELS.get(k, k), k) for k in self.kinds], value=self.kinds[0],
                                   description="source", style={"description_width": "100px"})
        self.start_button = W.Button(description="Start", button_style="success", icon="play")
        self.stop_button = W.Button(description="Stop", icon="pause")
        self.estop_button = W.Button(description="E-stop", button_style="danger", icon="stop")
        self.reset_button = W.Button(description="Reset", button_style="warning", icon="refresh")
        self.image = W.Image(format="jpeg", width=self.size, height=self.size)
        self.chart_image = W.Image(format="png", width=self.chart.width, height=self.chart.height)
        self.legend = W.HTML()
        self.status = W.HTML()
        self.start_button.on_click(lambda _: self._safe(self.start))
        self.stop_button.on_click(lambda _: self._safe(self.stop))
        self.estop_button.on_click(lambda _: self._safe(self.estop))
        self.reset_button.on_click(lambda _: self._safe(self.reset))
        self.dropdown.observe(self._on_source, names="value")
        lead0 = safety.config.lead_s if safety is not None else 0.0
        self.lead_slider = W.FloatSlider(value=min(max(lead0, 0.0), 0.4), min=0.0, max=0.4, step=0.02,
                                         description="lead (s)", readout_format=".2f",
                                         style={"description_width": "100px"})
        self.lead_slider.observe(self._on_lead, names="value")
        leash0 = safety.config.leash if safety is not None else 0.0
        self.leash_slider = W.FloatSlider(value=min(max(leash0, 0.0), 3.0), min=0.0, max=3.0, step=0.1,
                                          description="leash (rad)", readout_format=".1f",
                                          style={"description_width": "100px"})
        self.leash_slider.observe(self._on_leash, names="value")
        self.widget = W.VBox([
            W.HBox([self.slider, self.dropdown, self.lead_slider, self.leash_slider]),
            W.HBox([self.start_button, self.stop_button, self.estop_button, self.reset_button]),
            W.HBox([self.image, W.VBox([self.chart_image, self.legend])]),
            self.status,
        ])

        self._sources: dict[str, Any] = {}
        source = self._make_source(self.kinds[0])
        log_obj = None
        if log is not None:
            from efold_lib.teleop.runlog import RunLog

            log_obj = RunLog(log, meta={"app": "TeleopApp", "policy": self.policy_name, "seed": self.seed})
        self.loop = TeleopLoop(policy, source, env=env, safety=safety, log=log_obj, view=self._view, seed=self.seed)
        self.task: asyncio.Task | None = None
        self.driver_task: asyncio.Task | None = None
        self.frames = 0
        self.skipped_frames = 0
        self._render_est_s = 0.02
        self._last_frame_t = -math.inf
        self._frame_times: deque[float] = deque(maxlen=50)
        self._last_reading: Any = None
        self._show_frame()
        self._update_chart()
        self._update_status()

    def _on_lead(self, change: dict[str, Any]) -> None:
        """The lead slider: the safety layer's command prediction (:attr:`SafetyConfig.lead_s`), 0 = off."""
        self._set_safety("lead_s", change["new"], 1.0)

    def _on_leash(self, change: dict[str, Any]) -> None:
        """The leash slider: how far the goal sent may run from the block (:attr:`SafetyConfig.leash`), 0 = off."""
        self._set_safety("leash", change["new"], math.inf)

    def _set_safety(self, name: str, value: Any, upper: float) -> None:
        """Set one safety setting from a slider, if it is a finite number in [0, ``upper``]."""
        v = float(value)
        if math.isfinite(v) and 0.0 <= v <= upper:
            setattr(self.loop.safety.config, name, v)

    def _safe(self, action: Any) -> None:
        """Run a button's action; an error goes to the status line, not into the widget's log."""
        try:
            action()
        except Exception as exc:
            self.status.value = f"<b style='color:#b00'>{exc}</b>"

    # ------------------------------------------------------------------ sources
    def _make_source(self, kind: str) -> Any:
        if kind in self._sources:
            return self._sources[kind]
        if kind == "slider":
            src: Any = SliderSource(self.slider)
        elif kind == "imu":
            src = SensorSource(make_imu_sensor(seed=self.seed), self.slider, name="imu", calibrate_s=2.0)
        elif kind == "camera":
            src = SensorSource(make_camera_sensor(seed=self.seed), self.slider, name="camera")
        elif kind == "webcam":
            src = DeviceSource(make_device_sensor("webcam"), name="webcam")
        else:
            raise ValueError(f"unknown source kind {kind!r}")
        self._sources[kind] = src
        return src

    def _on_source(self, change: dict[str, Any]) -> None:
        try:
            self.switch_source(change["new"])
        except Exception as exc:  # a webcam that vanished: say so, keep the old source
            self.status.value = f"<b style='color:#b00'>cannot switch to {change['new']}: {exc}</b>"

    def switch_source(self, kind: str) -> None:
        """Take commands from source ``kind`` from the next step on (bumpless)."""
        src = self._make_source(kind)
        self.loop.switch_source(src)
        if self.dropdown.value != kind:
            self.dropdown.value = kind
        self._update_status()

    # ------------------------------------------------------------------ control
    def _event_loop(self) -> asyncio.AbstractEventLoop:
        try:
            return asyncio.get_running_loop()
        except RuntimeError:
            return asyncio.get_event_loop()

    @property
    def running(self) -> bool:
        return self.task is not None and not self.task.done()

    def start(self, seconds: float | None = None, driver: Any = None) -> asyncio.Task:
        """Start the loop as an asyncio task (``seconds=None``: until Stop); ``driver``: a stand-in operator that
        moves the slider from code (a second task). Returns the loop's task."""
        if not self.running:
            if not self.loop.running and self.loop.stopped_reason and "drop" in self.loop.stopped_reason:
                self._update_status()
                raise RuntimeError("the block was dropped: press Reset first")
            self.task = self._event_loop().create_task(self.loop.run_async(seconds, realtime=True))
            self.task.add_done_callback(lambda _: self._update_status())
        if driver is not None:
            self.drive(driver)
        return self.task  # type: ignore[return-value]

    def drive(self, operator: Any) -> asyncio.Task:
        """Move the slider from code with ``operator`` (a :class:`StandInOperator`): its angle at the loop's control
        time, twice per control period, while the loop runs."""
        if self.driver_task is not None and not self.driver_task.done():
            self.driver_task.cancel()

        async def _drive() -> None:
            lo, hi = self.slider.min, self.slider.max
            while self.running:
                t = self.loop.t
                if t < operator.t:  # the loop was reset: the operator starts over too
                    operator.reset()
                self.slider.value = float(min(max(operator.angle(t), lo), hi))
                await asyncio.sleep(DT / 2)

        self.driver_task = self._event_loop().create_task(_drive())
        return self.driver_task

    async def wait(self, seconds: float | None = None) -> dict[str, Any]:
        """Await ``seconds`` of wall time (or until the loop ends), letting the tasks run; returns :meth:`metrics`."""
        if self.task is None:
            return self.metrics()
        try:
            await asyncio.wait_for(asyncio.shield(self.task), timeout=seconds)
        except asyncio.TimeoutError:
            pass
        return self.metrics()

    async def run_for(self, seconds: float, driver: Any = None) -> dict[str, Any]:
        """Start, run ``seconds`` of control time, stop; returns :meth:`metrics` (for scripts and tests)."""
        task = self.start(seconds, driver=driver)
        await task
        self.stop()
        return self.metrics()

    def stop(self) -> None:
        """Stop the loop after the current step (the state is kept: Start continues)."""
        self.loop.running = False
        if self.driver_task is not None:
            self.driver_task.cancel()
        self._update_status()

    def estop(self) -> None:
        """Emergency stop: the hand freezes; latched until :meth:`reset`."""
        self.loop.estop()
        self._update_status()

    def reset(self) -> None:
        """Stop, reset the environment, the safety layer (clears an e-stop), the sources and the chart."""
        self.stop()
        self.loop.reset()
        for src in self._sources.values():
            if src is not self.loop.source and hasattr(src, "reset"):
                src.reset()
        self.chart.clear()
        self._show_frame()
        self._update_chart()
        self._update_status()

    def metrics(self) -> dict[str, Any]:
        """The loop's metrics plus the live view's frame rate and frame count."""
        m = self.loop.metrics()
        m["frames"] = self.frames
        m["skipped_frames"] = self.skipped_frames
        m["fps"] = self._fps()
        m["render_error"] = self.render_error
        return m

    def close(self) -> None:
        self.stop()
        self.loop.close()
        for src in self._sources.values():
            if hasattr(src, "close"):
                src.close()
        self.widget.close()

    # ------------------------------------------------------------------ view
    def _fps(self) -> float:
        ts = self._frame_times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return math.nan
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def _show_frame(self) -> None:
        if not self.render_enabled or self.render_error is not None:
            return
        t0 = time.perf_counter()
        env = self.loop.env
        try:
            frame = env.render(camera=self.camera, width=self.size, height=self.size, antialias=not self.fast_render)
        except Exception as exc:  # no OpenGL context: run without the live view
            self.render_error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            return
        self.image.value = encode_image(frame, "jpeg")
        dt = time.perf_counter() - t0
        if self.frames:  # the first frame also creates the renderer: not a fair estimate
            self._render_est_s = 0.8 * self._render_est_s + 0.2 * dt
        self.loop.render_ms.append(1000.0 * dt)
        self.frames += 1
        self._last_frame_t = time.perf_counter()
        self._frame_times.append(self._last_frame_t)

    def _update_chart(self) -> None:
        self.chart_image.value = encode_image(self.chart.image(), "png")
        lo, hi = self.chart.y_range
        self.legend.value = (
            f"<span style='color:#1f77b4'><b>block angle</b></span> &nbsp; "
            f"<span style='color:#ff7f0e'><b>goal</b></span> &nbsp; <span style='color:#969696'>operator</span>"
            f" &nbsp; <span style='background:#ebebeb'>HOLD</span><br>"
            f"last {self.chart.n * DT:.0f} s, {lo:+.2f} .. {hi:+.2f} rad (grid every pi/2)")

    def _view(self, rec: StepRecord, loop: TeleopLoop) -> None:
        if not rec.estop:
            self.chart.append(rec.goal, rec.angle, rec.hold, rec.true_angle)
        self._last_reading = (rec.fresh, rec.stale)
        # a frame only when it ends at most view_slack_s after this step's deadline (the control loop comes first:
        # the schedule catches up on the next steps), but at least 4 frames per second
        due = loop.next_deadline
        est = self._render_est_s
        fits = due is None or loop.clock.now() + est <= due + self.view_slack_s
        if fits or time.perf_counter() - self._last_frame_t > 0.25:
            self._show_frame()
        else:
            self.skipped_frames += 1
        if rec.step % 5 == 0 or rec.events or rec.estop:
            self._update_chart()
            self._update_status()

    def _update_status(self) -> None:
        loop = self.loop
        m = loop.timing() if loop.records else {}
        s = loop.safety
        fresh, stale = self._last_reading if self._last_reading else (None, None)
        state = "running" if self.running else "stopped"
        parts = [f"<b>{state}</b>", f"source <b>{getattr(loop.source, 'name', '?')}</b>"]
        if fresh is not None:
            parts.append("reading " + ("<span style='color:#080'>valid</span>" if fresh else
                                       ("<span style='color:#b00'>stale</span>" if stale else "held")))
        if loop.safety.hold:
            parts.append("<b style='color:#b60'>HOLD</b>")
        if loop.safety.estopped:
            parts.append("<b style='color:#b00'>E-STOP (press Reset)</b>")
        if loop.stopped_reason and ("drop" in loop.stopped_reason or "diverged" in loop.stopped_reason):
            parts.append(f"<b style='color:#b00'>{loop.stopped_reason}</b>")
        if m:
            parts.append(f"t {m['seconds']:.1f} s | compute p50 {m['p50']:.1f} / p99 {m['p99']:.1f} ms,"
                         f" overruns {m['overruns']}, late {loop.late_steps} | holds {s.hold_events},"
                         f" rejected {s.rejected}")
        fps = self._fps()
        if self.render_error:
            parts.append(f"no live view ({self.render_error})")
        elif math.isfinite(fps):
            parts.append(f"view {fps:.0f} fps")
        self.status.value = " | ".join(parts)

    def _ipython_display_(self) -> None:  # pragma: no cover - Jupyter only
        from IPython.display import display

        display(self.widget)
