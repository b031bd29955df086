"""Tests of the live apps without a browser: the Start/Stop/E-stop/Reset state machine, the strip chart's scale,
the status line, the slider, closing, the browser-camera frame source (kernel side) and Pong's buttons."""

from __future__ import annotations

import asyncio
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("ipywidgets")

from efold_lib import plots
from efold_lib.env import DT
from efold_lib.teleop import StandInOperator
from efold_lib.teleop.appstate import STATES, AppState, AppStateError
from efold_lib.teleop.chart import StripChart
from efold_lib.teleop.loop import timing_verdict
from efold_lib.teleop.ui import SLIDER_HELP, TeleopApp, close_all_apps, status_text

ZERO = SimpleNamespace(act=lambda obs: np.zeros(20), name="zero")


class FollowEnv:
    """A block that moves halfway to its goal every step (no MuJoCo); ``drop_at``: report a drop at that step."""

    def __init__(self, drop_at: int | None = None) -> None:
        self.drop_at = drop_at

    def _obs(self):
        return {"observation": np.zeros(61), "achieved_goal": np.zeros(7), "desired_goal": np.zeros(7)}

    def reset(self, seed=None, options=None):
        self.angle = float((options or {}).get("initial_angle", 0.0))
        self.goal, self.steps = self.angle, 0
        return self._obs(), {"angle": self.angle}

    def set_goal(self, angle):
        self.goal = float(angle)
        return self._obs()

    def step(self, action):
        self.steps += 1
        self.angle += 0.5 * (self.goal - self.angle)
        dropped = self.drop_at is not None and self.steps >= self.drop_at
        return (
            self._obs(),
            0.0,
            dropped,
            False,
            {"angle": self.angle, "dropped": dropped, "diverged": False, "tilt": 0.0},
        )

    def close(self):
        pass


def make_app(sources=("slider",), env=None, **kw) -> TeleopApp:
    return TeleopApp(policy=ZERO, env=env or FollowEnv(), render=False, sources=sources, **kw)


def run(coro):
    return asyncio.run(coro)


# ---------------------------------------------------------------------------- state machine
EXPECTED = {
    "start": {"idle": "running", "stopped": "running", "running": "running"},
    "stop": {"running": "stopped", "idle": "idle", "stopped": "stopped", "estopped": "estopped", "ended": "ended"},
    "estop": {
        "idle": "estopped",
        "running": "estopped",
        "stopped": "estopped",
        "estopped": "estopped",
        "ended": "estopped",
    },
    "reset": {"idle": "idle", "running": "idle", "stopped": "idle", "estopped": "idle", "ended": "idle"},
    "end": {"running": "ended"},
    "finish": {"running": "stopped"},
    "close": {s: "closed" for s in ("idle", "running", "stopped", "estopped", "ended", "closed")},
}


@pytest.mark.parametrize("event", sorted(EXPECTED))
@pytest.mark.parametrize("state", STATES)
def test_every_transition_of_the_state_machine(state, event):
    st = AppState()
    st.state = state
    want = EXPECTED[event].get(state)
    if want is None:
        with pytest.raises(AppStateError):
            st.fire(event)
        assert st.state == state
    else:
        assert st.fire(event, reason="drop: x" if event == "end" else None) == want
        assert st.history[-1] == (event, state, want)


def test_state_machine_refusals_say_what_to_press():
    st = AppState()
    st.fire("start")
    st.fire("end", "drop: the block left the palm")
    with pytest.raises(AppStateError, match=r"drop: the block left the palm.*press Reset"):
        st.fire("start")
    st.fire("estop")
    with pytest.raises(AppStateError, match="E-stop is latched: press Reset"):
        st.fire("start")
    assert st.fire("reset") == "idle" and st.reason is None
    with pytest.raises(ValueError, match="unknown event"):
        st.fire("pause")


# ---------------------------------------------------------------------------- the app's buttons
def test_reset_ends_the_loop_and_leaves_the_app_idle():
    app = make_app()

    async def main():
        app.start(driver=StandInOperator(seed=1))
        await app.wait(0.4)
        assert app.loop.k > 0 and app.state.state == "running"
        app.reset_button.click()
        await asyncio.sleep(0.3)  # the old task would have stepped ~7 times by now
        app.slider.value = 1.0

    run(main())
    assert app.loop.k == 0 and app.loop.records == [] and app.task.done()
    assert app.state.state == "idle" and not app.running
    assert status_text(app.status.value).startswith("idle")
    app.close()


def test_estop_latches_until_reset_and_start_is_refused_meanwhile():
    app = make_app()

    async def main():
        app.start()
        await app.wait(0.2)
        app.estop_button.click()
        k = app.loop.k
        await app.wait(0.2)
        assert app.loop.k == k  # frozen: no step is counted
        app.start_button.click()  # refused: the reason goes to the status line
        assert app.state.state == "estopped" and "press Reset first" in status_text(app.status.value)
        app.reset_button.click()
        app.start_button.click()
        await app.wait(0.2)
        assert app.state.state == "running" and app.loop.k > 0
        app.stop_button.click()
        await asyncio.sleep(0.1)

    run(main())
    assert app.state.state == "stopped" and not app.running
    app.close()


def test_a_drop_ends_the_session_and_only_reset_starts_over():
    app = make_app(env=FollowEnv(drop_at=4))

    async def main():
        await asyncio.wait_for(app.start(), 5.0)

    run(main())
    assert app.state.state == "ended" and "drop" in app.state.reason and app.loop.k == 4
    with pytest.raises(AppStateError, match="press Reset"):
        app.start()
    text = status_text(app.status.value)
    assert "ended (press Reset)" in text and "drop" in text
    app.reset()
    assert app.state.state == "idle"
    app.close()


def test_a_timed_run_stops_and_start_continues_where_it_stopped():
    app = make_app()
    m = run(app.run_for(0.2))
    assert m["state"] == "stopped" and m["steps"] == 5

    async def more():
        await app.start(0.12)

    run(more())
    assert app.loop.k == 8 and app.state.state == "stopped"
    app.close()


def test_status_shows_hold_and_readings_only_after_the_first_step():
    app = make_app(sources=("browser-camera", "slider"))  # no browser: no frames, so the safety layer HOLDs
    before = status_text(app.status.value)
    assert before.startswith("idle") and "HOLD" not in before and "fps" not in before and "goal -" in before
    assert "reading" not in before

    async def main():
        app.start()
        await app.wait(0.4)

    run(main())
    during = status_text(app.status.value)
    assert "HOLD" in during and "reading stale" in during
    assert "browser camera: waiting for the browser" in during
    app.reset()
    after = status_text(app.status.value)
    assert "HOLD" not in after and "reading" not in after and "fps" not in after
    app.close()


def test_view_frame_rate_counts_only_frames_of_the_running_loop(env):
    app = TeleopApp(policy=ZERO, env=env, sources=("slider",))
    if app.render_error:
        pytest.skip(f"no OpenGL context: {app.render_error}")
    assert app.frames == 1 and len(app._frame_times) == 0  # the first picture is not part of any rate
    seen = []

    async def main():
        app.start(0.6)
        while not app.task.done():
            seen.append(status_text(app.status.value))
            await asyncio.sleep(0.05)

    run(main())
    assert any("view" in s and "fps" in s for s in seen)
    assert len(app._frame_times) == app.frames - 1  # every frame since Start, none from before
    assert "fps" not in status_text(app.status.value)  # stopped: no rate shown
    app.close()


@pytest.fixture(scope="module")
def env():
    from efold_lib.env import make_env

    e = make_env(reward="dense", max_steps=None, render_mode="rgb_array")
    yield e
    e.close()


def test_operator_slider_allows_fine_control():
    app = make_app()
    width = int(app.slider.layout.width.removesuffix("px"))
    assert width >= 700 and app.slider.step <= 0.01
    assert (app.slider.max - app.slider.min) / width <= 0.01  # rad per pixel of the widget
    assert "0.01 rad" in SLIDER_HELP and "←" in SLIDER_HELP and app.slider_help.value.count("0.01 rad") == 1
    app.close()


def test_close_button_and_close_all_apps():
    a, b, c = make_app(), make_app(), make_app()
    a.close_button.click()
    assert a.state.state == "closed" and a.widget.comm is None
    with pytest.raises(AppStateError, match="closed"):
        a.start()
    assert close_all_apps(widgets=False) >= 2  # as at kernel shutdown: no more messages to the front end
    assert b.state.state == c.state.state == "closed" and b.widget.comm is not None
    from efold_lib.teleop import ui

    assert not {a, b, c} & set(ui._LIVE_APPS)  # closed apps leave the list closed at exit
    a.close()  # twice is fine


# ---------------------------------------------------------------------------- strip chart
def test_chart_draws_operator_goal_and_block_on_one_unwrapped_scale():
    chart = StripChart(seconds=4.0, width=200, height=80)
    for _ in range(10):
        chart.append(2.38, 2.38, operator=2.38)
    short = 2.38 + math.remainder(-1.20 - 2.38, 2 * math.pi)  # the slider typed to -1.20: +2.70 rad the short way
    for k in range(1, 31):
        goal = min(short, 2.38 + 0.12 * k)
        chart.append(goal, 2.38 + 0.9 * (goal - 2.38), operator=-1.20)
    op, g, a = (np.asarray(x) for x in (chart.operator, chart.goal, chart.angle))
    assert op[-1] == pytest.approx(-1.20 + 2 * math.pi) and g[-1] == pytest.approx(short)
    assert np.all(np.abs(op - a) < math.pi) and np.all(np.abs(g - a) < math.pi)
    img = chart.image()
    lo, hi = chart.y_range
    assert lo > -1.0 and hi > 5.0  # -1.20 itself is nowhere on the chart
    col = img[:, -1]
    assert (col[chart.row_of(op[-1])] == plots.rgb("operator")).all() or (
        col[chart.row_of(op[-1])] == plots.rgb("goal")
    ).all()  # the goal is drawn over the operator there
    assert (img == plots.rgb("block")).all(axis=2).any() and (img == plots.rgb("goal")).all(axis=2).any()


def test_chart_puts_a_series_first_sample_on_the_block_branch():
    chart = StripChart(seconds=1.0)
    chart.append(6.2, 6.0, operator=-0.1)  # the block has turned once: a wrapped slider value joins it
    assert chart.operator[0] == pytest.approx(-0.1 + 2 * math.pi) and chart.goal[0] == pytest.approx(6.2)
    chart.append(0.0, math.nan, operator=None)
    assert math.isnan(chart.angle[-1]) and math.isnan(chart.operator[-1])
    chart.append(6.3, 6.1, operator=0.05)
    assert chart.operator[-1] == pytest.approx(0.05 + 2 * math.pi)
    chart.clear()
    chart.append(0.1, 0.1, operator=0.1)
    assert chart.operator[0] == pytest.approx(0.1)


# ---------------------------------------------------------------------------- browser camera (kernel side)
def _marker_jpeg(angle: float, size=(320, 240)) -> bytes:
    import cv2

    from efold_lib.sensors.camera import SimulatedCamera

    frame = SimulatedCamera(*size, px_per_mm=1.5, noise_std=1.0, seed=0).render(angle)
    return cv2.imencode(".jpg", frame)[1].tobytes()


def test_browser_camera_frames_drive_the_goal_through_the_aruco_extractor():
    pytest.importorskip("anywidget")
    app = make_app(sources=("slider", "browser-camera"))
    cam = app.browser_camera
    assert not cam.enabled
    app.dropdown.value = "browser-camera"
    assert cam.enabled and app.loop.source.name == "browser-camera"
    cam.status = "streaming"  # what the browser reports once frames flow
    jpeg = _marker_jpeg(0.6)

    async def main():
        app.start()
        for _ in range(40):
            cam._on_msg(cam, {"kind": "frame", "seq": 1}, [memoryview(jpeg)])  # as a message from the browser
            await asyncio.sleep(DT)

    run(main())
    app.stop()
    assert cam.frames == 40 and cam.bad_frames == 0
    assert app.loop.safety.goal == pytest.approx(0.6, abs=0.02) and app.loop.block_angle == pytest.approx(0.6, abs=0.05)
    assert "HOLD" not in status_text(app.status.value)
    # the chart's operator line is the camera reading; a step that got no new frame (a busy machine) is a gap (NaN)
    seen = [v for v in app.chart.operator if np.isfinite(v)]
    assert seen and seen[-1] == pytest.approx(0.6, abs=0.02)
    # while the browser camera streams, the live view takes at most browser_camera_view_fps (the browser that
    # draws it also encodes the frames): a step right after a frame skips the view, with the slider it does not
    rec, loop = app.loop.records[-1], app.loop
    app._last_frame_t, skipped = time.perf_counter(), app.skipped_frames
    app._view(rec, loop)
    assert app.skipped_frames == skipped + 1
    app.dropdown.value = "slider"
    assert not cam.enabled
    app._last_frame_t, skipped = time.perf_counter(), app.skipped_frames
    app._view(rec, loop)
    assert app.skipped_frames == skipped
    app.close()


def test_browser_camera_refused_gives_a_status_line_and_hold():
    pytest.importorskip("anywidget")
    app = make_app(sources=("browser-camera",))
    app.browser_camera.status = "permission refused (NotAllowedError: Permission denied)"

    async def main():
        app.start()
        await app.wait(0.4)

    run(main())
    text = status_text(app.status.value)
    assert "browser camera: permission refused" in text and "HOLD" in text
    assert not any(r.fresh for r in app.loop.records) and app.loop.safety.goal == pytest.approx(app.loop.block_angle)
    app.close()


def test_browser_camera_checks_settings_and_survives_a_bad_frame():
    pytest.importorskip("anywidget")
    from efold_lib.webcam_widget import BrowserCamera, browser_camera_sensor

    for bad in ({"width": 0}, {"fps_target": math.nan}, {"quality": 2.0}, {"width": True}):
        with pytest.raises(ValueError):
            BrowserCamera(**bad)
    cam = BrowserCamera()
    sensor = browser_camera_sensor(cam)
    cam.receive(b"not a jpeg")
    img, _ = cam.frame()
    assert img is None and cam.bad_frames == 1
    r = sensor.read(None, None)
    assert not r.valid  # nothing valid yet, and no exception
    cam.receive(_marker_jpeg(-0.3))
    r = sensor.read(None, None)
    assert r.valid and r.angle == pytest.approx(-0.3, abs=0.02) and r.source == "browser-camera"
    cam.close()


# ---------------------------------------------------------------------------- Pong
def test_pong_buttons_act_on_the_game_and_the_live_game_is_a_whole_one():
    from efold_lib.pong import PongApp

    app = PongApp("efold-authors", render=False)
    assert app.game.config.balls == 5

    async def main():
        res = await app.play(stand_in=True, max_seconds=3.0)  # a demo shorter than the game
        assert not res["over"] and app.teleop.state.state == "stopped"
        app.new_game()
        assert app.teleop.state.state == "idle" and app.game.t == 0.0 and not app._stand_in
        app.teleop.start_button.click()  # the app's Start plays the game
        await asyncio.sleep(0.5)
        assert app.teleop.state.state == "running" and app.game.t > 0.0
        app.teleop.reset_button.click()  # Reset starts the game over
        assert app.game.t == 0.0 and app.teleop.state.state == "idle"

    run(main())
    app.teleop.close_button.click()
    assert app.teleop.state.state == "closed"


def test_a_finished_pong_game_refuses_start_until_new_game():
    from efold_lib.pong import PongApp
    from efold_lib.pong.game import PongConfig

    app = PongApp("efold-authors", config=PongConfig(balls=1, ball_speed=1.0, serve_delay_s=0.2), render=False)
    res = run(app.play(stand_in=True))
    assert res["over"] and app.teleop.state.state == "ended" and app.teleop.state.reason == "game over"
    with pytest.raises(AppStateError, match="New game"):
        app.start()
    app.new_game()
    assert not app.game.over and app.teleop.state.state == "idle"
    app.close()


# ---------------------------------------------------------------------------- timing sentence
def test_timing_verdict_explains_a_miss():
    assert timing_verdict({"loop_ms_p99": 4.2, "overruns": 0}).startswith("p99 4.2 ms: within the 10 ms target")
    busy = timing_verdict({"loop_ms_p99": 20.7, "overruns": 1}, load=3.6, cores=2)
    assert "misses the 10 ms target" in busy and "load average 3.6 on 2 cores" in busy and "preempted" in busy
    idle = timing_verdict({"loop_ms_p99": 20.7, "overruns": 1}, load=0.2, cores=2)
    assert "the loop itself is too slow" in idle
    with pytest.raises(ValueError):
        timing_verdict({"loop_ms_p99": math.nan})


def test_source_menu_offers_the_browser_webcam_and_refuses_unknown_sources():
    pytest.importorskip("anywidget")
    app = TeleopApp(policy=ZERO, env=FollowEnv(), render=False)
    values = [v for _, v in app.dropdown.options]
    assert values[:4] == ["slider", "imu", "camera", "browser-camera"] and app.browser_camera is not None
    assert app.browser_camera in app.widget.children[3].children[1].children  # rendered with the app
    app.close()
    with pytest.raises(ValueError, match="unknown source kind"):
        make_app(sources=("slider", "telepathy"))
