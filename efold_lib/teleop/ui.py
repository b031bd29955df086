"""The JupyterLab teleoperation app: an ipywidgets front end on :class:`~efold_lib.teleop.loop.TeleopLoop`.

:class:`TeleopApp` shows

* a wide ``FloatSlider``: the operator's block angle (rad), moved by the user (drag it, or click its handle
  and use the arrow keys: one 0.01 rad step per key press), or by the stand-in from code;
* a source dropdown: the slider directly, a simulated IMU or a simulated ArUco camera on top of
  the slider (the operator's block seen through the sensor model), the webcam of the browser that shows
  the notebook (:mod:`efold_lib.webcam_widget`), a kernel-side webcam when one is present;
* Start / Stop / E-stop / Reset / Close buttons, driven by the state machine of :mod:`.appstate`;
* an ``ipywidgets.Image`` live view of the rendered hand (side view, the goal as the ghost block;
  240x240 JPEG by default, one frame per control step unless the loop runs late);
* a strip chart (:class:`~efold_lib.teleop.chart.StripChart`: operator, goal and block angle on one unwrapped
  scale, HOLD shaded, colours of :data:`efold_lib.plots.PALETTE`);
* a status line: state, source, block angle and goal, reading valid/stale, HOLD, e-stop, loop timing and the
  view's frame rate (the last three only once the loop has stepped since Start or Reset).

An app stays usable after the notebook's cells have run: it is closed by its Close button, by
:meth:`TeleopApp.close`, or when the kernel shuts down (every open app is closed at interpreter exit).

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
import atexit
import math
import os
import re
import time
import weakref
from collections import deque
from typing import Any

from efold_lib.goals import DT
from efold_lib.teleop.appstate import AppState, AppStateError
from efold_lib.teleop.chart import StripChart, encode_image, legend_html
from efold_lib.teleop.loop import StepRecord, TeleopLoop
from efold_lib.teleop.safety import SafetyLayer
from efold_lib.teleop.sources import (
    DeviceSource,
    SensorSource,
    SliderSource,
    finite_number,
    make_camera_sensor,
    make_device_sensor,
    make_imu_sensor,
)

__all__ = [
    "SLIDER_HELP",
    "SOURCE_LABELS",
    "AppStateError",
    "StripChart",
    "TeleopApp",
    "browser_camera_available",
    "close_all_apps",
    "encode_image",
    "status_text",
    "webcam_available",
]

SOURCE_LABELS: dict[str, str] = {
    "slider": "slider (direct)",
    "imu": "simulated IMU",
    "camera": "simulated camera",
    "browser-camera": "browser webcam + printed marker",
    "webcam": "kernel webcam + printed marker",
}

#: The operator slider: width of the widget and the step of one arrow-key press (rad).
SLIDER_WIDTH_PX = 760
SLIDER_STEP = 0.01
SLIDER_HELP = (
    "Fine control: click the slider's handle, then each ← / → key press moves it by 0.01 rad "
    "(hold the key to keep going); or click the number on its right and type an angle."
)

_LIVE_APPS: weakref.WeakSet[Any] = weakref.WeakSet()


def close_all_apps(widgets: bool = True) -> int:
    """Close every app that is still open; returns how many. Run at interpreter exit (kernel shutdown) with
    ``widgets=False``: loops, environments and cameras are closed, the front end is not messaged any more."""
    n = 0
    for app in list(_LIVE_APPS):
        try:
            app.close(widgets=widgets)
            n += 1
        except Exception:  # noqa: BLE001  # pragma: no cover - best effort at exit
            pass
    return n


atexit.register(close_all_apps, widgets=False)


def status_text(html: str) -> str:
    """A status line's HTML as plain text."""
    return re.sub(r"\s+", " ", re.sub("<[^>]+>", "", html.replace("&nbsp;", " "))).strip()


def browser_camera_available() -> bool:
    """Whether the browser-webcam widget can be built (``anywidget`` is installed)."""
    import importlib.util

    return importlib.util.find_spec("anywidget") is not None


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


class TeleopApp:
    """The teleoperation app (see the module docstring).

    Args:
        policy: a policy object or name (default ``"efold-authors"``).
        env: an environment (default a new dense one without time limit). Give the app its own: a notebook
            that steps a shared environment in later cells would move the app's block under it.
        sources: the source kinds offered in the dropdown (default slider, imu, camera, browser-camera, plus
            webcam when a kernel-side camera is present).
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
        self.browser_camera_view_fps = 8.0
        """The live view's top frame rate while the browser camera streams (frames/s)."""
        self.fast_render = bool(fast_render)
        if isinstance(policy, str):
            from efold_lib.policies import load_policy

            self.policy_name = policy
            policy = load_policy(policy)
        else:
            self.policy_name = str(getattr(policy, "name", None) or type(policy).__name__)
        if sources is None:
            sources = (
                ("slider", "imu", "camera")
                + (("browser-camera",) if browser_camera_available() else ())
                + (("webcam",) if webcam_available() else ())
            )
        unknown = [k for k in sources if k not in SOURCE_LABELS]
        if not sources or unknown:
            raise ValueError(f"unknown source kind(s) {unknown or sources!r}; use {', '.join(SOURCE_LABELS)}")
        self.kinds = tuple(sources)
        self.size = int(size)
        self.camera = camera
        self.seed = int(seed)
        self.render_enabled = bool(render)
        self.render_error: str | None = None
        self.chart = StripChart(chart_seconds)
        self.state = AppState()

        self.slider = W.FloatSlider(
            value=0.0,
            min=-math.pi,
            max=math.pi,
            step=SLIDER_STEP,
            description="operator (rad)",
            continuous_update=True,
            readout_format=".2f",
            layout=W.Layout(width=f"{SLIDER_WIDTH_PX}px"),
            style={"description_width": "100px"},
        )
        self.slider_help = W.HTML(f"<small>{SLIDER_HELP}</small>")
        self.dropdown = W.Dropdown(
            options=[(SOURCE_LABELS[k], k) for k in self.kinds],
            value=self.kinds[0],
            description="source",
            style={"description_width": "100px"},
        )
        self.start_button = W.Button(description="Start", button_style="success", icon="play")
        self.stop_button = W.Button(description="Stop", icon="pause")
        self.estop_button = W.Button(description="E-stop", button_style="danger", icon="stop")
        self.reset_button = W.Button(description="Reset", button_style="warning", icon="refresh")
        self.close_button = W.Button(description="Close", icon="times", tooltip="stop and close this app")
        self.image = W.Image(format="jpeg", width=self.size, height=self.size)
        self.chart_image = W.Image(format="png", width=self.chart.width, height=self.chart.height)
        self.legend = W.HTML()
        self.status = W.HTML()
        self.actions: dict[str, Any] = {
            "start": self.start,
            "stop": self.stop,
            "estop": self.estop,
            "reset": self.reset,
            "close": self.close,
        }
        """What each button calls (an app that embeds this one, such as Pong, puts its own start, reset and close
        here)."""
        for name, button in (
            ("start", self.start_button),
            ("stop", self.stop_button),
            ("estop", self.estop_button),
            ("reset", self.reset_button),
            ("close", self.close_button),
        ):
            button.on_click(lambda _, name=name: self._safe(self.actions[name]))
        self.dropdown.observe(self._on_source, names="value")
        lead0 = safety.config.lead_s if safety is not None else 0.0
        self.lead_slider = W.FloatSlider(
            value=min(max(lead0, 0.0), 0.4),
            min=0.0,
            max=0.4,
            step=0.02,
            description="lead (s)",
            readout_format=".2f",
            style={"description_width": "100px"},
        )
        self.lead_slider.observe(self._on_lead, names="value")
        self.auto_lead_box = W.Checkbox(
            value=bool(safety.config.auto_lead) if safety is not None else False,
            description="auto lead",
            indent=False,
            layout=W.Layout(width="110px"),
        )
        self.auto_lead_box.observe(self._on_auto_lead, names="value")
        leash0 = safety.config.leash if safety is not None else 0.0
        self.leash_slider = W.FloatSlider(
            value=min(max(leash0, 0.0), 3.0),
            min=0.0,
            max=3.0,
            step=0.1,
            description="leash (rad)",
            readout_format=".1f",
            style={"description_width": "100px"},
        )
        self.leash_slider.observe(self._on_leash, names="value")
        self.browser_camera: Any = None
        if "browser-camera" in self.kinds:
            if not browser_camera_available():
                raise ValueError("the browser-camera source needs anywidget (pip install -r requirements.txt)")
            from efold_lib.webcam_widget import BrowserCamera

            self.browser_camera = BrowserCamera()
            self.browser_camera.observe(lambda _: self._update_status(), names="status")
        for widget, css in (
            (self.slider, "efold-operator"),
            (self.dropdown, "efold-source"),
            (self.image, "efold-view"),
            (self.chart_image, "efold-chart"),
            (self.status, "efold-status"),
        ):
            widget.add_class(css)  # stable handles for the browser test and for styling
        self.buttons = W.HBox(
            [self.start_button, self.stop_button, self.estop_button, self.reset_button, self.close_button]
        )
        side = [self.chart_image, self.legend] + ([self.browser_camera] if self.browser_camera is not None else [])
        self.widget = W.VBox(
            [
                W.VBox([self.slider, self.slider_help]),
                W.HBox([self.dropdown, self.lead_slider, self.auto_lead_box, self.leash_slider]),
                self.buttons,
                W.HBox([self.image, W.VBox(side)]),
                self.status,
            ]
        )

        self._sources: dict[str, Any] = {}
        source = self._make_source(self.kinds[0])
        log_obj = None
        if log is not None:
            from efold_lib.teleop.runlog import RunLog

            log_obj = RunLog(log, meta={"app": "TeleopApp", "policy": self.policy_name, "seed": self.seed})
        self.loop = TeleopLoop(policy, source, env=env, safety=safety, log=log_obj, view=self._view, seed=self.seed)
        self.loop.running = False
        self.task: asyncio.Task | None = None
        self.driver_task: asyncio.Task | None = None
        self.frames = 0
        self.skipped_frames = 0
        self._render_est_s = 0.02
        self._last_frame_t = -math.inf
        self._frame_times: deque[float] = deque(maxlen=50)
        self._last_reading: Any = None
        self._steps_since_start = 0
        if self.kinds[0] == "browser-camera":
            self.browser_camera.start()
        self._show_frame()
        self._update_chart()
        self._update_status()
        _LIVE_APPS.add(self)

    def _on_lead(self, change: dict[str, Any]) -> None:
        """The lead slider: the safety layer's command prediction (:attr:`SafetyConfig.lead_s`), 0 = off."""
        self._set_safety("lead_s", change["new"], 1.0)

    def _on_auto_lead(self, change: dict[str, Any]) -> None:
        """The auto-lead box: the lead tunes itself to the hand's lag (:attr:`SafetyConfig.auto_lead`), starting
        from the lead slider's value."""
        self.loop.safety.set_auto_lead(bool(change["new"]))
        self._update_status()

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
        except Exception as exc:  # noqa: BLE001 - any failure of a source is shown in the status line
            self._update_status(error=str(exc))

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
        elif kind == "browser-camera":
            from efold_lib.webcam_widget import browser_camera_sensor

            src = DeviceSource(browser_camera_sensor(self.browser_camera), name="browser-camera")
        elif kind == "webcam":
            src = DeviceSource(make_device_sensor("webcam"), name="webcam")
        else:
            raise ValueError(f"unknown source kind {kind!r}")
        self._sources[kind] = src
        return src

    def _on_source(self, change: dict[str, Any]) -> None:
        try:
            self.switch_source(change["new"])
        except Exception as exc:  # noqa: BLE001 - a webcam that vanished: say so, keep the old source
            self._update_status(error=f"cannot switch to {change['new']}: {exc}")

    def switch_source(self, kind: str) -> None:
        """Take commands from source ``kind`` from the next step on (bumpless). The browser camera is opened
        while it is the source and closed otherwise."""
        src = self._make_source(kind)
        self.loop.switch_source(src)
        if self.browser_camera is not None:
            if kind == "browser-camera":
                self.browser_camera.start()
            else:
                self.browser_camera.stop()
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
        """The loop is stepping (state ``running``)."""
        return self.state.state == "running" and self._task_alive()

    def _task_alive(self) -> bool:
        return self.task is not None and not self.task.done()

    async def _run(self, seconds: float | None) -> None:
        try:
            await self.loop.run_async(seconds, realtime=True)
        except Exception as exc:  # noqa: BLE001 - a policy or source that failed: end the session and say why
            self.loop.running = False
            if self.state.can("end"):
                self.state.fire("end", f"error: {type(exc).__name__}: {exc}")
            return
        if self.state.state == "running":  # the loop ended by itself, not by Stop / E-stop / Reset
            reason = self.loop.stopped_reason
            if reason and reason != "stopped":
                self.state.fire("end", reason)
            else:
                self.state.fire("finish")

    def start(self, seconds: float | None = None, driver: Any = None) -> asyncio.Task:
        """Start the loop as an asyncio task (``seconds=None``: until Stop); ``driver``: a stand-in operator that
        moves the slider from code (a second task). Returns the loop's task.

        Raises :class:`AppStateError` while the E-stop is latched or after the session ended (press Reset)."""
        was = self.state.state
        self.state.fire("start")
        if was != "running" or not self._task_alive():
            if self._task_alive():  # an e-stopped loop still ticking from before: end it first
                self.task.cancel()
            self._frame_times.clear()
            self._steps_since_start = 0
            self.task = self._event_loop().create_task(self._run(seconds))
            self.task.add_done_callback(lambda _: self._update_status())
        if driver is not None:
            self.drive(driver)
        self._update_status()
        return self.task  # type: ignore[return-value]

    def drive(self, operator: Any) -> asyncio.Task:
        """Move the slider from code with ``operator`` (a :class:`StandInOperator`): its angle at the loop's control
        time, twice per control period, while the loop's task runs (also while e-stopped: the hand stays frozen)."""
        if self.driver_task is not None and not self.driver_task.done():
            self.driver_task.cancel()

        async def _drive() -> None:
            lo, hi = self.slider.min, self.slider.max
            while self._task_alive():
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
        except asyncio.CancelledError:
            if not self.task.cancelled():
                raise
        return self.metrics()

    async def run_for(self, seconds: float, driver: Any = None) -> dict[str, Any]:
        """Start, run ``seconds`` of control time, stop; returns :meth:`metrics` (for scripts and tests)."""
        task = self.start(seconds, driver=driver)
        await task
        self.stop()
        return self.metrics()

    def _cancel_driver(self) -> None:
        if self.driver_task is not None:
            self.driver_task.cancel()
            self.driver_task = None

    def stop(self) -> None:
        """Stop the loop after the current step (the state is kept: Start continues)."""
        self.state.fire("stop")
        self.loop.running = False
        self._cancel_driver()
        self._update_status()

    def estop(self) -> None:
        """Emergency stop: the hand freezes; latched until :meth:`reset`."""
        self.state.fire("estop")
        self.loop.estop()
        self._update_status()

    def reset(self) -> None:
        """End the loop's task, reset the environment, the safety layer (clears an e-stop), the sources and the
        chart, and put the operator slider back on the block's starting angle. The app is then idle: Start begins a
        new session at t = 0."""
        self.state.fire("reset")
        self._cancel_driver()
        if self._task_alive():
            self.task.cancel()
        start = self.loop.initial_angle or 0.0
        self.slider.value = float(min(max(start, self.slider.min), self.slider.max))
        self.loop.reset()
        self.loop.running = False  # a task that has not seen its cancellation yet must not step again
        for src in self._sources.values():
            if src is not self.loop.source and hasattr(src, "reset"):
                src.reset()
        self.chart.clear()
        self._frame_times.clear()
        self._steps_since_start = 0
        self._last_reading = None
        self._show_frame()
        self._update_chart()
        self._update_status()

    def metrics(self) -> dict[str, Any]:
        """The loop's metrics plus the live view's frame rate and frame count and the app's state."""
        m = self.loop.metrics()
        m["frames"] = self.frames
        m["skipped_frames"] = self.skipped_frames
        m["fps"] = self._fps()
        m["render_error"] = self.render_error
        m["state"] = self.state.state
        return m

    def close(self, widgets: bool = True) -> None:
        """Stop, close the environment (if the app made it), the sources and (``widgets``) the widgets. Idempotent."""
        if self.state.state == "closed":
            return
        self.state.fire("close")
        self.loop.running = False
        self._cancel_driver()
        if self._task_alive():
            self.task.cancel()
        self.loop.close()
        for src in self._sources.values():
            if hasattr(src, "close"):
                src.close()
        if widgets:
            if self.browser_camera is not None:
                self.browser_camera.close()
            self.widget.close()
        _LIVE_APPS.discard(self)

    # ------------------------------------------------------------------ view
    def _fps(self) -> float:
        ts = self._frame_times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return math.nan
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def _view_min_gap_s(self) -> float:
        """The least time between two frames of the view: none, except while the browser camera streams. The browser
        that draws the view also encodes the camera's frames on the same machine, so the view then takes at most
        :attr:`browser_camera_view_fps` and the frames the policy follows are not starved."""
        if self.browser_camera is not None and self.browser_camera.enabled:
            return 1.0 / self.browser_camera_view_fps
        return 0.0

    def _show_frame(self, timed: bool = False) -> None:
        if not self.render_enabled or self.render_error is not None:
            return
        t0 = time.perf_counter()
        env = self.loop.env
        try:
            frame = env.render(camera=self.camera, width=self.size, height=self.size, antialias=not self.fast_render)
        except Exception as exc:  # noqa: BLE001 - no OpenGL context: run without the live view
            self.render_error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            return
        self.image.value = encode_image(frame, "jpeg")
        dt = time.perf_counter() - t0
        if self.frames:  # the first frame also creates the renderer: not a fair estimate
            self._render_est_s = 0.8 * self._render_est_s + 0.2 * dt
        self.loop.render_ms.append(1000.0 * dt)
        self.frames += 1
        self._last_frame_t = time.perf_counter()
        if timed:  # frames of the running loop only: the frame rate never counts the time stopped
            self._frame_times.append(self._last_frame_t)

    def _update_chart(self) -> None:
        self.chart_image.value = encode_image(self.chart.image(), "png")
        self.legend.value = legend_html(self.chart.n * DT, self.chart.y_range)

    def _view(self, rec: StepRecord, loop: TeleopLoop) -> None:
        self._steps_since_start += 1
        if not rec.estop:
            operator = rec.true_angle  # known for the slider and the simulated sensors
            if operator is None and rec.fresh:  # a real camera: its reading is all we know of the operator
                operator = finite_number(rec.raw)
            self.chart.append(rec.goal, rec.angle, rec.hold, operator)
        self._last_reading = (rec.fresh, rec.stale)
        # a frame only when it ends at most view_slack_s after this step's deadline (the control loop comes first:
        # the schedule catches up on the next steps), but at least 4 frames per second
        due = loop.next_deadline
        est = self._render_est_s
        since = time.perf_counter() - self._last_frame_t
        fits = (due is None or loop.clock.now() + est <= due + self.view_slack_s) and since >= self._view_min_gap_s()
        if fits or since > 0.25:
            self._show_frame(timed=True)
        else:
            self.skipped_frames += 1
        if rec.step % 5 == 0 or rec.events or rec.estop or self._steps_since_start <= 2:
            self._update_chart()
            self._update_status()

    def _update_status(self, error: str | None = None) -> None:
        loop = self.loop
        s = loop.safety
        state = self.state.state
        stepped = loop.k > 0  # the loop has stepped since Reset: the reading and HOLD mean something
        label = {
            "idle": "idle (press Start)",
            "running": "running",
            "stopped": "stopped (Start continues)",
            "estopped": "E-STOP latched (press Reset)",
            "ended": "ended (press Reset)",
            "closed": "closed",
        }[state]
        colour = {"estopped": "#b00", "ended": "#b00", "running": "#080"}.get(state, "#444")
        parts = [
            f"<b style='color:{colour}'>{label}</b>",
            f"source <b>{getattr(loop.source, 'name', '?')}</b>",
            f"block {loop.block_angle:+.3f} rad",
            f"goal {s.goal:+.3f} rad" if stepped else "goal -",
        ]
        if stepped and self._last_reading:
            fresh, stale = self._last_reading
            parts.append(
                "reading "
                + (
                    "<span style='color:#080'>valid</span>"
                    if fresh
                    else ("<span style='color:#b00'>stale</span>" if stale else "held")
                )
            )
            if s.hold:
                parts.append("<b style='color:#b60'>HOLD</b>")
        if s.lag is not None:
            parts.append(f"lead auto {s.lag.lag_s:.2f} s")
        cam = self.browser_camera
        if cam is not None and getattr(loop.source, "name", "") == "browser-camera" and not cam.streaming:
            why = cam.status if cam.status != "off" else "waiting for the browser (is the notebook open in one?)"
            parts.append(f"<b style='color:#b00'>browser camera: {why}</b>")
        if state == "ended" and self.state.reason:
            parts.append(f"<b style='color:#b00'>{self.state.reason}</b>")
        if loop.records:
            m = loop.timing()
            parts.append(
                f"t {m['seconds']:.1f} s | compute p50 {m['p50']:.1f} / p99 {m['p99']:.1f} ms,"
                f" overruns {m['overruns']}, late {loop.late_steps} | holds {s.hold_events},"
                f" rejected {s.rejected}"
            )
        if self.render_error:
            parts.append(f"no live view ({self.render_error})")
        elif state == "running" and self._steps_since_start > 0:
            fps = self._fps()
            if math.isfinite(fps):
                parts.append(f"view {fps:.0f} fps")
        if error:
            parts.append(f"<b style='color:#b00'>{error}</b>")
        self.status.value = " | ".join(parts)

    def _ipython_display_(self) -> None:  # pragma: no cover - Jupyter only
        from IPython.display import display

        display(self.widget)
