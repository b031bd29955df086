"""Tests of efold_lib.teleop: safety layer, stand-in operator, loop timing, run logs, headless runs, CLI, app."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from efold_lib.common import json_text, machine_info, machine_label
from efold_lib.env import DT
from efold_lib.teleop import (
    Command,
    CsvSource,
    FakeClock,
    RunLog,
    SafetyLayer,
    SliderSource,
    StandInOperator,
    TeleopLoop,
    load_run_log,
    make_source,
    run_session,
    session_metrics,
    validate_command,
)


# ---------------------------------------------------------------------------- fakes
class FakeEnv:
    """A first-order 'block' that follows the goal: enough to test the loop without MuJoCo."""

    def __init__(self, gain: float = 0.5, drop_at: int | None = None, tilts: dict[int, float] | None = None) -> None:
        self.gain = gain
        self.drop_at = drop_at
        self.tilts = tilts or {}  # step -> tilt (rad) reported at that step
        self.steps = 0
        self.goals: list[float] = []

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": np.zeros(61), "achieved_goal": np.zeros(7), "desired_goal": np.zeros(7)}

    def reset(self, seed=None, options=None):
        self.angle = float((options or {}).get("initial_angle", 0.0))
        self.goal = self.angle
        self.steps = 0
        return self._obs(), {"angle": self.angle}

    def set_goal(self, angle):
        value = float(angle)
        if not math.isfinite(value):
            raise ValueError("non-finite goal")
        self.goal = value
        self.goals.append(value)
        return self._obs()

    def step(self, action):
        self.steps += 1
        self.angle += self.gain * (self.goal - self.angle)
        dropped = self.drop_at is not None and self.steps >= self.drop_at
        return (
            self._obs(),
            0.0,
            dropped,
            False,
            {"angle": self.angle, "dropped": dropped, "diverged": False, "tilt": self.tilts.get(self.steps, 0.05)},
        )

    def close(self):
        pass


class ClockPolicy:
    """A policy whose 'compute' advances a fake clock: ``costs[k]`` seconds at step k (default ``base``)."""

    def __init__(self, clock: FakeClock, base: float = 0.005, costs: dict[int, float] | None = None) -> None:
        self.clock, self.base, self.costs, self.k = clock, base, costs or {}, 0

    def act(self, obs):
        self.clock.advance(self.costs.get(self.k, self.base))
        self.k += 1
        return np.zeros(20)


class ListSource:
    """Yields scripted commands: ``(value, fresh, stale)`` per step, then repeats the last."""

    def __init__(self, items, name="list"):
        self.items, self.name, self.k = list(items), name, 0

    def read(self, t):
        v, fresh, stale = self.items[min(self.k, len(self.items) - 1)]
        self.k += 1
        return Command(v, fresh, stale, t, self.name)

    def reset(self):
        self.k = 0


@pytest.fixture(scope="module")
def authors():
    from efold_lib.policies import load_policy

    return load_policy("efold-authors")


@pytest.fixture(scope="module")
def env():
    from efold_lib.env import make_env

    e = make_env(reward="dense", max_steps=None)
    yield e
    e.close()


# ---------------------------------------------------------------------------- loop timing
def test_loop_timing_on_a_fake_clock():
    clock = FakeClock()
    policy = ClockPolicy(clock, base=0.005, costs={10: 0.050, 11: 0.012})
    loop = TeleopLoop(policy, SliderSource(SimpleNamespace(value=0.3)), env=FakeEnv(), clock=clock)
    m = loop.run(1.0, realtime=True)
    assert m["steps"] == 25
    assert m["loop_ms_p50"] == pytest.approx(5.0, abs=1e-6)
    assert m["loop_ms_max"] == pytest.approx(50.0, abs=1e-6)
    assert m["overruns"] == 1  # only the 50 ms step exceeds the 40 ms budget
    # paced: one overrun of 10 ms is caught up, total time is 25 periods
    assert clock.t == pytest.approx(25 * DT, abs=1e-9)
    assert m["late_steps"] == 0
    # fast mode: no sleeping at all
    clock2 = FakeClock()
    loop2 = TeleopLoop(
        ClockPolicy(clock2, base=0.002), SliderSource(SimpleNamespace(value=0.3)), env=FakeEnv(), clock=clock2
    )
    m2 = loop2.run(2.0, realtime=False)
    assert m2["steps"] == 50 and clock2.slept == 0.0
    assert clock2.t == pytest.approx(50 * 0.002)
    assert m2["loop_ms_p99"] == pytest.approx(2.0, abs=1e-6)


def test_runs_freeze_the_garbage_collector_unless_told_not_to():
    import gc

    def frozen_after(freeze_gc: bool) -> int:
        gc.unfreeze()
        clock = FakeClock()
        loop = TeleopLoop(
            ClockPolicy(clock, base=0.002),
            SliderSource(SimpleNamespace(value=0.3)),
            env=FakeEnv(),
            clock=clock,
            freeze_gc=freeze_gc,
        )
        loop.run(0.2)
        return gc.get_freeze_count()

    try:
        assert frozen_after(False) == 0
        assert frozen_after(True) > 1000  # the interpreter's objects (modules, torch, numpy) are out of reach
    finally:
        gc.unfreeze()


def test_loop_resyncs_when_far_behind():
    clock = FakeClock()
    policy = ClockPolicy(clock, base=0.001, costs={3: 0.2})  # one 200 ms hiccup
    loop = TeleopLoop(policy, SliderSource(SimpleNamespace(value=0.0)), env=FakeEnv(), clock=clock)
    m = loop.run(0.4, realtime=True)
    assert m["overruns"] == 1 and m["late_steps"] == 1


def test_asyncio_run_yields_and_paces():
    clock = FakeClock()
    loop = TeleopLoop(ClockPolicy(clock), SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(), clock=clock)
    ticks = []

    async def other():
        for _ in range(5):
            ticks.append(loop.k)
            await asyncio.sleep(0)

    async def main():
        t = asyncio.ensure_future(other())
        m = await loop.run_async(0.4, realtime=False)
        await t
        return m

    m = asyncio.run(main())
    assert m["steps"] == 10
    assert ticks != [ticks[0]] * 5  # the other task ran between loop steps


# ---------------------------------------------------------------------------- safety
@pytest.mark.parametrize(
    "bad",
    [float("nan"), None, "1.5", "left", 1e12, -1e4, float("inf"), True, [1.0], 1 + 2j, np.array([1.0, 2.0]), object()],
)
def test_bad_commands_are_rejected_and_reported(bad):
    value, reason = validate_command(bad)
    assert value is None and reason
    s = SafetyLayer(max_rate=None, blend_s=0.0)
    s.update(0.5, 0.0, 0.0)
    out = s.update(bad, DT, 0.0)
    assert out.rejected and out.value is None and out.goal == pytest.approx(0.5)
    assert s.rejected == 1 and any(e.startswith("reject") for e in out.events)


def test_good_commands_accepted():
    for good in (0.0, 3, -2.5, np.float32(1.25), np.int64(-1), np.array(0.7), 999.0):
        value, reason = validate_command(good)
        assert reason is None and value == pytest.approx(float(np.asarray(good)))


def test_rejected_commands_never_reach_the_env():
    slider = SimpleNamespace(value=0.2)
    fake = FakeEnv()
    loop = TeleopLoop(
        SimpleNamespace(act=lambda obs: np.zeros(20)), SliderSource(slider), env=fake, safety=SafetyLayer(max_rate=None)
    )
    loop.run(0.2)
    for bad in (float("nan"), None, "abc", 1e12):
        slider.value = bad
        loop.step()
    assert all(math.isfinite(g) and abs(g) < 10 for g in fake.goals)
    assert loop.metrics()["rejected"] == 4
    assert loop.safety.hold  # four steps without an acceptable command: HOLD


def test_hold_within_three_steps_of_stale_data_and_resume_on_fresh():
    s = SafetyLayer(max_rate=None, blend_s=0.0)
    block = 0.0
    for k in range(10):
        out = s.update(1.0, k * DT, block)
        assert not out.hold
    block = 0.8  # the robot's block lags behind the command
    holds = [s.update(1.0, (10 + j) * DT, block, fresh=False).hold for j in range(3)]
    assert holds == [False, False, True]  # last fresh at step 9 (0.36 s): HOLD at step 12 (0.48 s), 3 steps later
    assert s.goal == pytest.approx(0.8)  # goal = the block's current angle
    assert s.hold_events == 1
    # stays in HOLD while nothing fresh arrives, even after the source stops saying stale
    assert s.update(1.0, 13 * DT, 0.9, fresh=False).hold
    assert s.goal == pytest.approx(0.8)
    out = s.update(1.2, 14 * DT, 0.9, fresh=True)
    assert not out.hold and "resume" in out.events and out.goal == pytest.approx(1.2)


def test_source_stale_flag_holds_at_once_and_needs_fresh_data():
    s = SafetyLayer(max_rate=None)
    s.update(0.3, 0.0, 0.3)
    out = s.update(0.3, DT, 0.25, fresh=True, stale=True)
    assert out.hold and s.goal == pytest.approx(0.25)
    # stale cleared but still no fresh data: stays in HOLD
    assert s.update(0.3, 2 * DT, 0.25, fresh=False, stale=False).hold
    assert not s.update(0.3, 3 * DT, 0.25, fresh=True).hold


def test_loop_holds_when_a_recording_ends():
    src = CsvSource(np.linspace(0.0, 0.5, 10))
    loop = TeleopLoop(SimpleNamespace(act=lambda obs: np.zeros(20)), src, env=FakeEnv())
    loop.run(1.0)
    a = loop.arrays()
    assert not a["hold"][1:10].any() and a["hold"][10:].all()
    assert loop.metrics()["hold_events"] == 1


def test_wrap_around_never_jumps_two_pi():
    s = SafetyLayer(max_rate=None, blend_s=0.0)
    seq = [3.0, 3.1, -3.1, -3.0, 3.1, -3.13, 3.13]  # wrapped readings crossing +-pi
    goals = [s.update(v, k * DT, 0.0).goal for k, v in enumerate(seq)]
    steps = np.abs(np.diff(goals))
    assert steps.max() < 0.3
    assert goals[2] == pytest.approx(-3.1 + 2 * math.pi)  # continued past +pi
    assert goals[-1] == pytest.approx(3.13)


def test_goal_rate_limit():
    s = SafetyLayer(max_rate=2.0, blend_s=0.0)
    s.update(0.0, 0.0, 0.0)
    goals = [s.update(1.0, k * DT, 0.0).goal for k in range(1, 30)]
    steps = np.diff([0.0, *goals])
    assert steps.max() <= 2.0 * DT + 1e-12
    assert goals[11] == pytest.approx(0.96) and goals[12] == pytest.approx(1.0)
    assert s.limited_steps == 12


def test_command_prediction_leads_a_ramp_by_its_velocity_and_is_off_by_default():
    v = 1.2  # rad/s
    plain, lead = SafetyLayer(max_rate=None, blend_s=0.0), SafetyLayer(max_rate=None, blend_s=0.0, lead_s=0.16)
    outs = [(plain.update(v * k * DT, k * DT, 0.0), lead.update(v * k * DT, k * DT, 0.0)) for k in range(20)]
    assert all(p.lead == 0.0 and p.goal == pytest.approx(v * k * DT) for k, (p, _) in enumerate(outs))
    assert outs[0][1].lead == 0.0  # one command: no velocity yet
    for k, (_, o) in enumerate(outs[5:], start=5):
        assert o.lead == pytest.approx(v * 0.16) and o.goal == pytest.approx(v * k * DT + v * 0.16)
    # a held command: the prediction dies out as the line through the last commands flattens
    still = [lead.update(v * 19 * DT, (20 + k) * DT, 0.0) for k in range(6)]
    assert still[-1].lead == pytest.approx(0.0, abs=1e-12) and still[-1].goal == pytest.approx(v * 19 * DT)
    # the cap and the rate limit still hold
    capped = SafetyLayer(max_rate=None, blend_s=0.0, lead_s=1.0, max_lead=0.3)
    assert [capped.update(2.0 * k * DT, k * DT, 0.0).lead for k in range(6)][-1] == pytest.approx(0.3)
    limited = SafetyLayer(max_rate=2.0, blend_s=0.0, lead_s=0.5)
    goals = [limited.update(1.9 * k * DT, k * DT, 0.0).goal for k in range(30)]
    assert np.abs(np.diff(goals)).max() <= 2.0 * DT + 1e-12


def test_command_prediction_is_off_in_hold_and_restarts_after_it():
    s = SafetyLayer(max_rate=None, blend_s=0.0, lead_s=0.2)
    for k in range(10):
        o = s.update(1.0 * k * DT, k * DT, 0.0)
    assert o.lead == pytest.approx(0.2)
    held = [s.update(None, (10 + k) * DT, 0.3, fresh=False) for k in range(5)]
    assert [h.hold for h in held] == [False, False, True, True, True]  # HOLD after 0.12 s without fresh data
    assert held[0].lead == pytest.approx(0.2)  # a missed reading keeps the prediction until HOLD
    assert all(h.lead == 0.0 for h in held[2:])
    back = s.update(2.0, 15 * DT, 0.3)  # fresh data, far from the old ramp: no velocity across the gap
    assert not back.hold and back.lead == 0.0
    assert s.update(2.0, 16 * DT, 0.3).lead == pytest.approx(0.0)


@pytest.mark.parametrize(
    "bad",
    [
        dict(lead_s=-0.1),
        dict(lead_s=math.nan),
        dict(lead_s="0.1"),
        dict(lead_window=1),
        dict(lead_window=2.5),
        dict(lead_window=True),
        dict(max_lead=-1.0),
        dict(max_lead=math.inf),
    ],
)
def test_command_prediction_settings_are_checked(bad):
    with pytest.raises(ValueError, match="lead"):
        SafetyLayer(**bad)


def test_goal_leash_keeps_the_goal_near_the_block_on_the_operator_side():
    s = SafetyLayer(max_rate=None, blend_s=0.0, leash=1.0)
    assert s.update(0.0, 0.0, 0.0).goal == 0.0
    far = s.update(3.0, DT, 0.2)  # the operator ran 3 rad ahead of a block at 0.2
    assert far.leashed and far.goal == pytest.approx(1.2)
    near = s.update(0.5, 2 * DT, 0.2)
    assert not near.leashed and near.goal == pytest.approx(0.5)
    behind = s.update(-2.0, 3 * DT, 0.2)  # and now far the other way
    assert behind.leashed and behind.goal == pytest.approx(-0.8)
    assert s.leashed_steps == 2 and s.summary()["leashed_steps"] == 2
    # unwrapped: the operator turns a full turn while the block stays at 2 pi + 0.1; wrapped they agree again at
    # the end, but the leash keeps pulling the block forward, the way the operator went, not back
    w = SafetyLayer(max_rate=None, blend_s=0.0, leash=0.5)
    w.reset(2 * math.pi)
    ramp = [w.update(2 * math.pi * k / 40, (k + 1) * DT, 2 * math.pi + 0.1) for k in range(1, 41)]
    assert ramp[-1].leashed and ramp[-1].goal == pytest.approx(2 * math.pi + 0.6)
    # the rate limit bounds the leashed goal too, and HOLD sits on the block whatever the leash
    r = SafetyLayer(max_rate=2.0, blend_s=0.0, leash=0.3)
    goals = [r.update(2.5, k * DT, 1.0 * k * DT).goal for k in range(40)]
    assert np.abs(np.diff(goals)).max() <= 2.0 * DT + 1e-12
    assert goals[-1] == pytest.approx(39 * DT + 0.3)
    held = [r.update(None, (40 + k) * DT, 3.0, fresh=False) for k in range(4)]
    assert held[-1].hold and held[-1].goal == 3.0
    assert SafetyLayer(blend_s=0.0).update(4.0, 0.0, 0.0).leashed is False  # off by default


def test_stall_release_acts_only_after_a_stall_and_ends_when_the_goal_is_close():
    """The operator jumps 2.5 rad ahead of a block that does not move: with the release the goal sent stays where
    the operator is for the stall's 25 steps, then comes back within the release's radius of the block, and the
    release ends once the operator's goal is that close again. Without it the goal stays 2.5 rad away."""
    from efold_lib.metrics import STALL_MIN_STEPS

    plain = SafetyLayer(max_rate=None, blend_s=0.0)
    s = SafetyLayer(max_rate=None, blend_s=0.0, stall_release=0.8)
    for layer in (plain, s):
        layer.update(0.0, 0.0, 0.0)
    outs = [s.update(2.5, k * DT, 0.0) for k in range(1, 40)]
    ref = [plain.update(2.5, k * DT, 0.0) for k in range(1, 40)]
    assert all(o.goal == pytest.approx(2.5) and not o.released for o in ref)
    # the watch sees the goals sent from step 1 on: the window is full, and the release starts, at step 26
    first = next(i for i, o in enumerate(outs) if o.released)
    assert first == STALL_MIN_STEPS and all(o.goal == pytest.approx(2.5) for o in outs[:first])
    assert all(o.released and o.goal == pytest.approx(0.8) for o in outs[first:])
    assert any("stall release" in e for e in outs[first].events)
    assert s.stall_releases == 1 and s.released_steps == len(outs) - first
    assert s.summary()["stall_releases"] == 1
    # the block turns to 0.5 and the operator comes back to 1.0: within 0.8 of the block, the release ends
    back = s.update(1.0, 40 * DT, 0.5)
    assert not back.released and back.goal == pytest.approx(1.0) and s.stall_releases == 1
    # a block that follows its goal never stalls, however far the operator went
    f = SafetyLayer(max_rate=3.0, blend_s=0.0, stall_release=0.8)
    goal = 0.0
    for k in range(100):
        goal = f.update(3.0 * math.sin(0.5 * k * DT) + 2.0 * (k > 10), k * DT, goal).goal
    assert f.stall_releases == 0 and f.released_steps == 0


def test_stall_release_rate_limit_hold_and_wraparound():
    # the rate limit bounds the goal's way back to the block
    r = SafetyLayer(max_rate=2.0, blend_s=0.0, stall_release=0.5)
    r.update(0.0, 0.0, 0.0)
    goals = [r.update(3.0, k * DT, 0.0).goal for k in range(1, 80)]
    assert np.abs(np.diff(goals)).max() <= 2.0 * DT + 1e-12
    assert r.stall_releases == 1 and goals[-1] == pytest.approx(0.5)
    # HOLD forgets the watched steps: a stale gap in the middle of a would-be stall starts the count again
    h = SafetyLayer(max_rate=None, blend_s=0.0, stall_release=0.8)
    h.update(0.0, 0.0, 0.0)
    for k in range(1, 20):
        h.update(2.5, k * DT, 0.0)
    for k in range(20, 25):
        h.update(None, k * DT, 0.0, fresh=False)
    outs = [h.update(2.5, k * DT, 0.0) for k in range(25, 50)]
    assert not any(o.released for o in outs) and h.stall_releases == 0
    # the gap is wrapped: an operator a full turn ahead of a still block is not far from it
    w = SafetyLayer(max_rate=None, blend_s=0.0, stall_release=0.8)
    w.update(0.0, 0.0, 0.0)
    for k in range(1, 60):
        w.update(2 * math.pi * min(1.0, k / 10), k * DT, 0.05)
    assert w.stall_releases == 0


@pytest.mark.parametrize("bad", [-0.5, math.nan, math.inf, "1"])
def test_stall_release_setting_is_checked(bad):
    with pytest.raises(ValueError, match="stall_release"):
        SafetyLayer(stall_release=bad)


@pytest.mark.parametrize("bad", [-0.5, math.nan, math.inf, "1"])
def test_goal_leash_setting_is_checked(bad):
    with pytest.raises(ValueError, match="leash"):
        SafetyLayer(leash=bad)


def test_bumpless_source_switch():
    a, b = SimpleNamespace(value=1.0), SimpleNamespace(value=-0.5)
    fake = FakeEnv()
    safety = SafetyLayer(max_rate=None, blend_s=0.5)
    loop = TeleopLoop(SimpleNamespace(act=lambda obs: np.zeros(20)), SliderSource(a, "a"), env=fake, safety=safety)
    loop.run(1.0)
    assert loop.records[-1].goal == pytest.approx(1.0)
    loop.switch_source(SliderSource(b, "b"))
    loop.run(1.0)
    g = np.array([r.goal for r in loop.records])
    jumps = np.abs(np.diff(g))
    assert jumps.max() <= 1.5 / (0.5 / DT) + 1e-9  # the 1.5 rad difference is spread over the 0.5 s blend
    assert g[-1] == pytest.approx(-0.5)
    assert loop.metrics()["switches"] == 1
    assert any("switch: a -> b" in e for r in loop.records for e in r.events)


def test_switch_to_a_source_without_data_keeps_the_goal_then_holds():
    s = SafetyLayer(max_rate=None, blend_s=0.0)
    for k in range(5):
        s.update(0.7, k * DT, 0.6)
    s.switch_source("camera")
    outs = [s.update(0.0, (5 + j) * DT, 0.6, fresh=False, source="camera") for j in range(4)]
    assert [o.goal for o in outs[:2]] == [pytest.approx(0.7)] * 2 and not outs[0].hold
    assert outs[-1].hold


def test_estop_latches_until_reset():
    fake = FakeEnv()
    slider = SimpleNamespace(value=0.5)
    loop = TeleopLoop(SimpleNamespace(act=lambda obs: np.zeros(20)), SliderSource(slider), env=fake)
    loop.run(0.4)
    n = fake.steps
    loop.estop()
    slider.value = 1.5
    for _ in range(5):
        rec = loop.step()
        assert rec.estop and rec.hold
    assert fake.steps == n  # frozen: no policy, no physics
    assert loop.safety.update(1.0, 1.0, 0.0).estop  # latched, fresh data or not
    loop.reset()
    assert not loop.estopped
    loop.run(0.4)
    assert fake.steps == 10


def test_drop_stops_the_loop_and_reports():
    loop = TeleopLoop(
        SimpleNamespace(act=lambda obs: np.zeros(20)), SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(drop_at=7)
    )
    m = loop.run(2.0)
    assert m["steps"] == 7 and m["dropped"]
    assert "drop" in m["stopped_reason"] and "Reset" in m["stopped_reason"]
    loop.reset()
    assert loop.running and loop.stopped_reason is None


def test_a_block_turned_over_on_the_palm_stops_the_loop_a_brief_tilt_does_not():
    act = SimpleNamespace(act=lambda obs: np.zeros(20))
    brief = {k: 1.2 for k in range(3, 7)}  # 4 steps above 60 degrees: a wobble
    over = {k: 1.5 for k in range(10, 40)}  # turned over from step 10
    m = TeleopLoop(act, SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(tilts={**brief, **over})).run(2.0)
    assert m["tipped"] and not m["dropped"] and m["steps"] == 14  # the 5th step above the threshold ends it
    assert "tipped" in m["stopped_reason"] and "Reset" in m["stopped_reason"]
    m = TeleopLoop(act, SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(tilts=brief)).run(2.0)
    assert not m["tipped"] and m["steps"] == 50
    loose = TeleopLoop(act, SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(tilts=over), tip_tilt=1.55)
    assert not loose.run(2.0)["tipped"]  # 1.5 rad is under a 1.55 rad threshold
    for bad in (dict(tip_tilt=0.0), dict(tip_tilt=4.0), dict(tip_tilt=True), dict(tip_steps=0), dict(tip_steps=2.5)):
        with pytest.raises(ValueError, match="tip_"):
            TeleopLoop(act, SliderSource(SimpleNamespace(value=0.1)), env=FakeEnv(), **bad)


def test_the_env_reports_the_blocks_tilt(env):
    from efold_lib.env import _tilt_scalar, z_quat

    assert _tilt_scalar(z_quat(1.3)) == pytest.approx(0.0, abs=1e-7)  # a pure z rotation does not tilt
    on_side = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])  # 90 deg about x
    assert _tilt_scalar(on_side) == pytest.approx(math.pi / 2)
    assert _tilt_scalar(np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(math.pi)  # upside down
    assert _tilt_scalar(np.zeros(4)) == 0.0
    env.reset(seed=0, options={"initial_angle": 0.0, "goal_angle": 0.0})
    *_, info = env.step(np.zeros(20))
    assert 0.0 <= info["tilt"] < 0.35  # lying on its face in the palm


# ---------------------------------------------------------------------------- stand-in operator
def test_stand_in_operator_is_seeded_smooth_and_human_like():
    a = StandInOperator(seed=5).values(1500)
    b = StandInOperator(seed=5).values(1500)
    c = StandInOperator(seed=6).values(1500)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(np.isfinite(a)) and a.min() > -2.2 and a.max() < 2.2
    speed = np.abs(np.diff(a)) / DT
    assert speed.max() < 3.2  # planned peak speed <= 2.5 rad/s plus tremor
    still = np.abs(np.diff(StandInOperator(seed=5, tremor_rad=0.0, sway_rad=0.0).values(1500))) < 1e-9
    assert 0.2 < still.mean() < 0.8  # it holds now and then, and moves the rest of the time
    assert np.ptp(a) > 1.5


def test_stand_in_reacts_to_a_target_after_about_200_ms():
    op = StandInOperator(seed=1, tremor_rad=0.0, sway_rad=0.0, pause_rate=0.0)
    op.target = 0.0
    t = np.arange(0, 60) * DT
    out = []
    for tt in t:
        if abs(tt - 0.8) < 1e-9:
            op.set_target(1.0, tt)
        out.append(op.angle(tt))
    out = np.array(out)
    moved = np.flatnonzero(np.abs(out - out[0]) > 1e-3)
    assert moved.size and 0.12 <= t[moved[0]] - 0.8 <= 0.32
    assert out[-1] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError):
        op.angle(0.0)  # time must not go backwards


# ---------------------------------------------------------------------------- run log
@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_run_log_flushes_and_replays(tmp_path: Path, suffix: str):
    path = tmp_path / f"run{suffix}"
    wall = FakeClock()
    log = RunLog(path, meta={"source": "test"}, flush_s=1.0, flush_steps=1000, clock=wall.now)
    size0 = path.stat().st_size
    log.write_step(0, 0.0, "s", 0.1, 0.1, 0.0, 0.1, 0.05, False, False, 1.5)
    assert path.stat().st_size == size0  # buffered
    wall.advance(1.0)
    log.write_step(1, DT, "s", float("nan"), 0.1, 0.05, None, 0.0, False, False, 1.2, ["reject: not finite"])
    assert path.stat().st_size > size0  # flushed (an event, and a second passed)
    size1 = path.stat().st_size
    log.write_step(2, 2 * DT, "s", "left", 0.1, 0.07, None, 0.0, True, False, 1.1)
    assert path.stat().st_size == size1
    wall.advance(1.01)
    log.write_step(3, 3 * DT, "s", 0.2, 0.15, 0.09, 0.2, 0.1, False, False, 1.0)
    assert path.stat().st_size > size1  # at least every second
    log.write_event(3 * DT, ["estop"])
    data = load_run_log(path)  # read while the log is still open
    assert data["step"].tolist() == [0, 1, 2, 3]
    assert np.isnan(data["raw"][1]) and np.isnan(data["raw"][2]) and data["raw"][3] == 0.2
    assert data["raw_text"][2] == "left"
    assert data["hold"].tolist() == [False, False, True, False]
    assert np.allclose(data["angle"], [0.0, 0.05, 0.07, 0.09])
    assert [e for _, e in data["events"]] == ["reject: not finite", "estop"]
    assert data["runs"][log.run_id]["source"] == "test"
    log.close()
    # a second run appends; a torn last line (a crash mid-write) is skipped
    with RunLog(path, meta={"source": "second"}) as log2:
        log2.write_step(0, 0.0, "s", 1.0, 1.0, 0.9)
    with open(path, "a") as fh:
        fh.write('{"type": "step", "run": "x", "ste' if suffix == ".jsonl" else "x,step,1,0.04,s")
    last = load_run_log(path)
    assert last["step"].tolist() == [0] and last["goal"].tolist() == [1.0]
    both = load_run_log(path, run=None)
    assert len(both["step"]) == 5 and len(both["runs"]) == 2


def test_loop_writes_a_replayable_log(tmp_path: Path):
    path = tmp_path / "loop.jsonl"
    slider = SimpleNamespace(value=0.4)
    log = RunLog(path, meta={"what": "loop"})
    loop = TeleopLoop(SimpleNamespace(act=lambda obs: np.full(20, 0.995)), SliderSource(slider), env=FakeEnv(), log=log)
    loop.run(0.4)
    slider.value = "oops"
    loop.step()
    loop.switch_source(SliderSource(SimpleNamespace(value=0.5), "knob"))
    loop.step()
    loop.estop()
    loop.step()
    loop.close()
    data = load_run_log(path)
    a = loop.arrays()
    assert np.allclose(data["goal"][: len(a["goal"])], a["goal"])
    assert np.allclose(data["saturation"][:10], 1.0)
    assert data["estop"][-1]
    texts = [e for _, e in data["events"]]
    assert "reset" in texts and any(t.startswith("reject") for t in texts)
    assert texts.count("estop") == 1 and texts.count("switch: slider -> knob") == 1  # logged once each


# ---------------------------------------------------------------------------- metrics and sources
def test_session_metrics_latency_of_a_delayed_sine():
    k = np.arange(400)
    goal = np.sin(0.1 * k)
    angle = np.sin(0.1 * (k - 3))
    m = session_metrics(goal, angle, np.zeros((400, 20)), true_angle=goal)
    assert m["latency_steps"] == pytest.approx(3.0, abs=0.05)
    assert m["latency_s"] == pytest.approx(0.12, abs=0.002)
    assert m["saturation_pct"] == 0.0 and m["mse"] > 0
    assert (m["stalls"], m["stall_s"]) == (0, 0.0)  # a lag of 3 steps on a 1 rad sine never stalls
    held, jumped = angle.copy(), goal.copy()
    jumped[100:160] += 2.0  # the goal jumps 2 rad away for 2.4 s ...
    held[100:160] = held[100]  # ... and the block holds still
    m = session_metrics(jumped, held, np.zeros((400, 20)), true_angle=jumped)
    assert m["stalls"] == 1 and m["stall_s"] == pytest.approx(2.4)
    assert 0.8 * m["mse_operator"] < m["mse_operator_stalled"] < m["mse_operator"]  # the stall is most of the error


def test_sensor_sources_on_the_stand_in():
    for kind in ("imu", "camera"):
        op = StandInOperator(seed=2)
        src = make_source(kind, op, seed=2)
        cmds = [src.read(k * DT) for k in range(40)]
        true = np.array([c.true_angle for c in cmds])
        got = np.array([c.value for c in cmds], dtype=float)
        assert sum(c.fresh for c in cmds) >= 35
        assert np.max(np.abs(got - true)[2:]) < 0.05, kind


def test_csv_source_and_bad_kinds(tmp_path: Path):
    from efold_lib.teleop import SourceError

    p = tmp_path / "g.csv"
    p.write_text("step,goal_rad\n0,0.0\n1,0.5\n")
    src = make_source("csv", csv=p)
    assert src.read(DT).value == 0.5 and src.read(2 * DT).stale
    with pytest.raises(SourceError):
        make_source("csv")
    with pytest.raises(SourceError):
        make_source("telepathy")
    p.write_text("step,goal_rad\n0,nan\n")
    with pytest.raises(SourceError, match="not finite"):
        make_source("csv", csv=p)


# ---------------------------------------------------------------------------- real runs
@pytest.mark.functional
def test_short_headless_run_with_the_stand_in(authors, env, tmp_path: Path):
    m = run_session("script", authors, seconds=15.0, seed=3, env=env, log=tmp_path / "r.csv")
    assert m["steps"] == 375 and not m["dropped"] and not m["diverged"]
    for key in ("loop_ms_p50", "loop_ms_p99", "mse", "mse_operator", "saturation_pct", "latency_steps", "latency_s"):
        assert math.isfinite(m[key]), key
    assert m["mse"] < 0.5 and 0.0 <= m["saturation_pct"] <= 100.0
    assert 0.0 < m["latency_s"] < 1.0
    assert m["loop_ms_p50"] < 40.0
    log = load_run_log(m["log"])
    assert len(log["step"]) == 375


@pytest.mark.functional
def test_headless_run_through_the_simulated_camera(authors, env):
    m = run_session("camera", authors, seconds=6.0, seed=4, env=env)
    assert not m["dropped"] and math.isfinite(m["mse"]) and m["hold_events"] == 0


# ---------------------------------------------------------------------------- CLI
def test_cli_exits_2_with_one_line_on_a_bad_csv(tmp_path: Path, capsys):
    from efold_lib.cli import main

    bad = tmp_path / "bad.csv"
    bad.write_text("step,goal_rad\n0,0.1\n1,abc\n")
    rc = main(
        ["teleop", "--source", "csv", "--csv", str(bad), "--fast", "--seconds", "1", "--json", str(tmp_path / "o.json")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "line 3" in err
    assert not (tmp_path / "o.json").exists()
    assert main(["teleop", "--source", "csv", "--fast", "--seconds", "1"]) == 2
    assert main(["teleop", "--source", "csv", "--csv", str(tmp_path / "missing.csv"), "--seconds", "1"]) == 2
    assert main(["teleop", "--source", "script", "--policy", "no-such-policy", "--seconds", "1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 3


def test_cli_csv_replay_writes_the_measurements(tmp_path: Path, capsys):
    from efold_lib import goals
    from efold_lib.cli import main

    csv = tmp_path / "g.csv"
    goals.save_csv(csv, goals.Sinusoid(0.5, 0.15), n=60)
    out = tmp_path / "m.json"
    rc = main(
        [
            "teleop",
            "--source",
            "csv",
            "--csv",
            str(csv),
            "--policy",
            "zero",
            "--fast",
            "--seconds",
            "2",
            "--json",
            str(out),
            "--log",
            str(tmp_path / "l.jsonl"),
        ]
    )
    assert rc == 0
    m = json.loads(out.read_text())
    for key in (
        "loop_ms_p50",
        "loop_ms_p99",
        "overruns",
        "mse",
        "saturation_pct",
        "dropped",
        "hold_events",
        "latency_steps",
        "latency_s",
    ):
        assert key in m
    assert m["steps"] == 50 and m["source"] == "csv"
    assert json.loads(capsys.readouterr().out)["steps"] == 50


def test_cli_lead_runs_the_goal_ahead_of_a_replayed_ramp(tmp_path: Path, capsys):
    from efold_lib import goals
    from efold_lib.cli import main
    from efold_lib.teleop.measure import table_iv_path

    csv = tmp_path / "ramp.csv"
    goals.save_csv(csv, np.arange(80) * 0.04, n=80)  # 1 rad/s
    logs = {}
    for lead in ("0", "0.2"):
        log = tmp_path / f"l{lead}.jsonl"
        assert (
            main(
                [
                    "teleop",
                    "--source",
                    "csv",
                    "--csv",
                    str(csv),
                    "--policy",
                    "zero",
                    "--fast",
                    "--seconds",
                    "2",
                    "--lead",
                    lead,
                    "--log",
                    str(log),
                ]
            )
            == 0
        )
        logs[lead] = load_run_log(log)
    capsys.readouterr()
    ahead = np.asarray(logs["0.2"]["goal"]) - np.asarray(logs["0"]["goal"])
    assert np.allclose(ahead[30:], 0.2, atol=1e-6)  # past the start blend: 0.2 s x 1 rad/s ahead
    assert table_iv_path(0.0).name == "table4_telemanipulation.json"
    assert table_iv_path(0.16).name == "table4_telemanipulation_lead0.16.json"
    assert table_iv_path(0.16, 1.5).name == "table4_telemanipulation_lead0.16_leash1.5.json"
    assert table_iv_path(0.0, 2.0).name == "table4_telemanipulation_leash2.json"


def test_cli_leash_holds_a_replayed_jump_near_the_block(tmp_path: Path, capsys):
    from efold_lib import goals
    from efold_lib.cli import main

    csv = tmp_path / "jump.csv"
    goals.save_csv(csv, np.r_[np.zeros(30), np.full(50, 2.5)], n=80)
    log = tmp_path / "j.jsonl"
    out = tmp_path / "j.json"
    assert (
        main(
            [
                "teleop",
                "--source",
                "csv",
                "--csv",
                str(csv),
                "--policy",
                "zero",
                "--fast",
                "--seconds",
                "3",
                "--leash",
                "0.4",
                "--max-rate",
                "100",
                "--log",
                str(log),
                "--json",
                str(out),
            ]
        )
        == 0
    )
    capsys.readouterr()
    run = load_run_log(log)
    gap = np.abs(np.asarray(run["goal"]) - np.asarray(run["angle"]))
    assert gap.max() <= 0.4 + 0.2  # the leash bounds the goal to 0.4 rad from the block of the step before
    assert json.loads(out.read_text())["leashed_steps"] > 0
    assert main(["teleop", "--source", "script", "--policy", "zero", "--leash", "-1"]) == 2


def test_table_iv_with_and_without_a_lead_renders_one_markdown_table(tmp_path: Path):
    from efold_lib.teleop.measure import table_iv, write_table_iv_markdown

    paths = []
    for lead in (0.0, 0.16):
        out = tmp_path / f"t{lead}.json"
        res = table_iv(
            tests=2, seconds=1.0, sensors=("imu",), policies=("zero", "no-such-policy"), out=out, lead_s=lead
        )
        assert res["config"]["lead_s"] == lead and list(res["cells"]) == ["imu/zero"]
        assert "no-such-policy" in res["missing_policies"]
        assert [t["seed"] for t in res["cells"]["imu/zero"]["tests"]] == [0, 1]
        paths.append(out)
    md = write_table_iv_markdown(tmp_path / "t.md", paths).read_text()
    table, effect = md.split("Effect of the lead")
    rows = [line for line in table.splitlines() if line.startswith("| imu | zero |")]
    assert [r.split(" | ")[2] for r in rows] == ["0", "0.16"]
    assert "--lead 0.16" in md and "0.03" in md and "| tipped |" in md
    assert "95 % CI of the mean" in table and "paired by operator seed" in effect
    assert [line.split(" | ")[4] for line in effect.splitlines() if line.startswith("| imu | zero |")] == ["2"]
    with pytest.raises(ValueError, match="lead"):
        table_iv(tests=1, seconds=1.0, policies=("zero",), out=None, lead_s=-1.0)


def test_table_iv_merge_re_measures_one_policy_and_keeps_the_other_rows(tmp_path: Path, capsys):
    from efold_lib.cli import main
    from efold_lib.teleop.measure import table_iv, table_iv_markdown

    out = tmp_path / "t.json"
    first = table_iv(tests=1, seconds=0.4, sensors=("imu",), policies=("zero", "random"), out=out)
    merged = table_iv(tests=1, seconds=0.4, sensors=("imu",), policies=("random",), out=out, merge=True)
    on_disk = json.loads(out.read_text())
    assert list(on_disk["cells"]) == ["imu/zero", "imu/random"] and on_disk["config"]["policies"] == ["zero", "random"]
    # kept as it was (in strict JSON: a session's NaN, such as the tilt inside stalls it did not have, is null)
    assert on_disk["cells"]["imu/zero"] == json.loads(json_text(first["cells"]["imu/zero"]))
    assert on_disk["created"] == first["created"] and list(on_disk["remeasured"]) == ["random"]
    # the file keeps the first run's machine; the re-measured rows name their own
    assert on_disk["machine"] == first["machine"] and on_disk["remeasured"]["random"]["machine"]["platform"]
    previous = {**on_disk, "machine": {"cpus": 2, "python": "3.11.7", "platform": "Linux-first-run"}}
    out.write_text(json.dumps(previous))
    again = table_iv(tests=1, seconds=0.4, sensors=("imu",), policies=("random",), out=out, merge=True)
    assert again["machine"]["platform"] == "Linux-first-run"
    header = table_iv_markdown([again]).splitlines()[2]
    assert "on Linux-first-run (2 CPUs)" in header
    this = machine_label(machine_info())
    assert f"re-measured {again['remeasured']['random']['created']} on {this}" in header
    out.write_text(json.dumps(on_disk))
    assert merged["cells"]["imu/random"]["tests"][0]["seed"] == 0
    assert "Rows of `random` re-measured" in table_iv_markdown([on_disk])
    with pytest.raises(ValueError, match=r"cannot merge.*tests 1 .asked 2"):
        table_iv(tests=2, seconds=0.4, sensors=("imu",), policies=("zero",), out=out, merge=True)
    with pytest.raises(FileNotFoundError, match="nothing to merge"):
        table_iv(tests=1, seconds=0.4, sensors=("imu",), policies=("zero",), out=tmp_path / "none.json", merge=True)
    assert json.loads(out.read_text()) == on_disk  # a refused merge leaves the file alone
    assert (
        main(
            [
                "teleop-table",
                "--tests",
                "1",
                "--seconds",
                "0.4",
                "--sensors",
                "imu",
                "--policies",
                "zero",
                "--lead",
                "0.1",
                "--merge",
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "cannot merge" in capsys.readouterr().err


def test_lead_effect_pairs_tests_by_seed_and_skips_unmatched_cells():
    from efold_lib.teleop.measure import lead_effect

    def res(lead, cells):
        return {
            "config": {"lead_s": lead},
            "cells": {k: {"tests": [{"seed": s, "mse_operator": m} for s, m in v]} for k, v in cells.items()},
        }

    base = res(0.0, {"imu/a": [(0, 0.10), (1, 0.20), (2, 0.30), (3, 0.40)], "camera/a": [(0, 0.1)]})
    led = res(
        0.16,
        {
            "imu/a": [(3, 0.30), (1, 0.15), (2, 0.35), (0, 0.05), (9, 5.0)],  # seed 9: no partner
            "imu/b": [(0, 0.1), (1, 0.2)],
        },
    )  # no lead-0 cell: skipped
    rows = lead_effect([base, led])
    assert len(rows) == 1
    r = rows[0]
    assert (r["sensor"], r["policy"], r["lead_s"], r["tests"]) == ("imu", "a", 0.16, 4)
    assert r["mean_change"] == pytest.approx((-0.05 - 0.05 + 0.05 - 0.10) / 4)
    assert (r["better"], r["worse"]) == (3, 1)
    lo, hi = r["ci"]
    assert -0.10 <= lo <= r["mean_change"] <= hi <= 0.05
    assert lead_effect([base]) == []


# ---------------------------------------------------------------------------- app
def test_app_runs_as_an_asyncio_task_driven_by_the_stand_in():
    pytest.importorskip("ipywidgets")
    from efold_lib.teleop.ui import StripChart, TeleopApp

    app = TeleopApp(policy="zero", render=False, sources=("slider", "imu"))

    async def main():
        task = app.start(driver=StandInOperator(seed=1, reaction_s=0.0, hold_s=(0.0, 0.1), long_hold_prob=0.0))
        assert not task.done()  # start() returns at once: the loop is a task
        await app.wait(0.6)
        app.dropdown.value = "imu"  # switching from the widget
        await app.wait(0.4)
        app.estop_button.click()
        await app.wait(0.2)
        app.stop()
        await asyncio.sleep(0.05)

    asyncio.run(main())
    m = app.metrics()
    assert m["steps"] >= 10 and m["switches"] == 1 and m["estop"]
    assert np.ptp([r.raw for r in app.loop.records if isinstance(r.raw, float)]) > 0  # the slider moved
    assert "E-STOP" in app.status.value and app.chart_image.value[:4] == b"\x89PNG"
    app.reset_button.click()
    assert not app.loop.estopped and app.loop.records == []
    assert app.loop.safety.config.lead_s == 0.0
    app.lead_slider.value = 0.2  # the command prediction from the widget
    assert app.loop.safety.config.lead_s == pytest.approx(0.2)
    assert app.loop.safety.config.leash == 0.0
    app.leash_slider.value = 1.5  # the goal leash from the widget
    assert app.loop.safety.config.leash == pytest.approx(1.5)
    assert app.loop.safety.lag is None and "lead auto" not in app.status.value
    app.auto_lead_box.value = True  # the self-tuning lead, starting from the slider's 0.2 s
    assert app.loop.safety.config.auto_lead and app.loop.safety.lag.lag_s == pytest.approx(0.2)
    assert "lead auto 0.20 s" in app.status.value
    app.auto_lead_box.value = False
    assert app.loop.safety.lag is None and not app.loop.safety.config.auto_lead
    app.close()
    chart = StripChart(seconds=2.0, width=100, height=40)
    for k in range(80):
        chart.append(math.sin(0.1 * k), math.sin(0.1 * (k - 3)), hold=k > 70)
    img = chart.image()
    assert img.shape == (40, 100, 3) and (img != 255).any()


def test_app_live_view_renders_frames(env):
    pytest.importorskip("ipywidgets")
    from efold_lib.teleop.ui import TeleopApp

    app = TeleopApp(policy="zero", env=env, sources=("slider",))
    if app.render_error:
        pytest.skip(f"no OpenGL context: {app.render_error}")
    asyncio.run(app.run_for(1.0, driver=StandInOperator(seed=2)))
    m = app.metrics()
    assert m["frames"] >= 5 and app.image.value[:2] == b"\xff\xd8"  # JPEG frames reached the Image widget
    assert env.model.vis.quality.offsamples > 0  # the fast renderer did not change the env's own setting
    app.close()


def test_imu_stream_device_source_holds_when_the_stream_stops():
    import socket
    import time

    from efold_lib.sensors import ImuStreamSource
    from efold_lib.teleop import DeviceSource

    imu = ImuStreamSource.udp(host="127.0.0.1", port=0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        loop = TeleopLoop(
            SimpleNamespace(act=lambda obs: np.zeros(20)),
            DeviceSource(imu, name="imu-stream"),
            env=FakeEnv(),
            safety=SafetyLayer(max_rate=None, blend_s=0.0),
        )
        for k in range(10):
            tx.sendto(f"t={k * DT:.2f} angle={0.05 * k:.3f}\n".encode(), imu.address)
            time.sleep(0.005)
            loop.step()
        assert not loop.safety.hold and loop.safety.goal == pytest.approx(0.45)
        holds = [loop.step().hold for _ in range(4)]
        assert holds == [False, False, True, True]  # the stream went quiet: HOLD on the third step
    finally:
        tx.close()
        imu.close()
