"""Tests for efold_lib.goals (goal trajectories, CSV I/O, human-like generator)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from efold_lib import goals as G
from efold_lib.goals import (
    DT,
    Constant,
    GoalFunction,
    HumanLike,
    Recorded,
    SequentialGoals,
    Sinusoid,
    Step,
    evaluate,
    from_array,
    load_csv,
    piecewise,
    random_human_like,
    save_csv,
    sinusoid,
    step,
    validation_goals,
    wrap_angle,
)


# --------------------------------------------------------------------------- #
# analytic trajectories
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("alpha,omega", [(0.5, 0.1), (1.0, 0.05), (1.0, 0.1), (0.5, 0.05)])
def test_sinusoid_known_points(alpha: float, omega: float) -> None:
    f = sinusoid(alpha, omega)
    assert f(0) == 0.0
    for t in (1, 7, 31, 100, 999):
        assert f(t) == pytest.approx(alpha * math.sin(omega * t), abs=1e-15)
    v = f.values(200)
    assert v.shape == (200,) and v.dtype == np.float64
    np.testing.assert_allclose(v, alpha * np.sin(omega * np.arange(200)), atol=1e-15, rtol=0)
    assert np.abs(v).max() <= alpha


def test_sinusoid_offset_phase_and_types() -> None:
    f = Sinusoid(alpha=0.5, omega=0.1, offset=0.2, phase=math.pi / 2)
    assert f(0) == pytest.approx(0.7)
    assert f(10) == pytest.approx(0.2 + 0.5 * math.cos(1.0))
    assert isinstance(f(3), float)
    assert f(np.int64(3)) == f(3)
    assert f.max_speed == pytest.approx(0.5 * 0.1 * 25.0)
    assert f.values(5, start=10)[0] == f(10)
    assert isinstance(f, GoalFunction)
    with pytest.raises(ValueError):
        f(-1)
    with pytest.raises(TypeError):
        f(1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Sinusoid(float("nan"), 0.1)


def test_step_before_after() -> None:
    f = step(50, 1.2)
    assert f(0) == 0.0 and f(49) == 0.0
    assert f(50) == 1.2 and f(51) == 1.2 and f(10_000) == 1.2
    v = f.values(100)
    assert np.all(v[:50] == 0.0) and np.all(v[50:] == 1.2)
    g = Step(3, -0.5, initial=0.25)
    np.testing.assert_array_equal(g.values(6), [0.25, 0.25, 0.25, -0.5, -0.5, -0.5])


def test_constant() -> None:
    c = Constant(0.3)
    assert c(0) == 0.3 and c(12345) == 0.3
    np.testing.assert_array_equal(c.values(4), [0.3] * 4)
    np.testing.assert_array_equal(c.at([[0, 5], [9, 2]]), [[0.3, 0.3], [0.3, 0.3]])


def test_sequential_goals() -> None:
    f = SequentialGoals([0.5, -1.0, 2.0], hold_steps=100)
    assert f.total_steps == 300
    np.testing.assert_array_equal(f.switch_steps, [0, 100, 200])
    assert f(0) == 0.5 and f(99) == 0.5
    assert f(100) == -1.0 and f(199) == -1.0
    assert f(200) == 2.0 and f(299) == 2.0
    assert f(300) == 2.0 and f(5000) == 2.0  # hold the last
    v = f.values(310)
    assert np.all(v[:100] == 0.5) and np.all(v[100:200] == -1.0) and np.all(v[200:] == 2.0)

    g = piecewise([1.0, 2.0], [2, 3])
    np.testing.assert_array_equal(g.values(7), [1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0])
    with pytest.raises(ValueError):
        SequentialGoals([1.0, 2.0], [1, 2, 3])
    with pytest.raises(ValueError):
        SequentialGoals([1.0], 0)
    with pytest.raises(ValueError):
        SequentialGoals([], 5)


def test_validation_goals() -> None:
    f = validation_goals(123)
    assert isinstance(f, SequentialGoals)
    assert f.angles.shape == (3,) and f.total_steps == 300
    assert np.all(f.angles > -math.pi) and np.all(f.angles < math.pi)
    np.testing.assert_array_equal(f.angles, validation_goals(123).angles)
    assert not np.array_equal(f.angles, validation_goals(124).angles)
    v = f.values(300)
    assert len(np.unique(v[:100])) == 1 and v[150] == f.angles[1]


def test_recorded_holds_last() -> None:
    r = from_array([0.1, 0.2, 0.3])
    assert len(r) == 3
    assert r(0) == 0.1 and r(2) == 0.3 and r(3) == 0.3 and r(100) == 0.3
    np.testing.assert_array_equal(r.values(5), [0.1, 0.2, 0.3, 0.3, 0.3])
    with pytest.raises(ValueError):
        Recorded([0.0, float("nan")])
    with pytest.raises(ValueError):
        Recorded([])
    with pytest.raises(ValueError):
        Recorded(np.zeros((2, 2)))


def test_evaluate_plain_callable() -> None:
    class Lin:
        def __call__(self, t: int) -> float:
            return 0.01 * t

    np.testing.assert_allclose(evaluate(Lin(), 4), [0.0, 0.01, 0.02, 0.03])
    np.testing.assert_array_equal(evaluate(step(1, 2.0), 3), [0.0, 2.0, 2.0])


# --------------------------------------------------------------------------- #
# wrap_angle
# --------------------------------------------------------------------------- #
def test_wrap_angle_known_values() -> None:
    pi = math.pi
    assert wrap_angle(3 * pi / 2) == pytest.approx(-pi / 2, abs=1e-12)
    assert wrap_angle(pi) == pi
    assert wrap_angle(-pi) == pi
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(2 * pi) == pytest.approx(0.0, abs=1e-12)
    assert wrap_angle(-3 * pi / 2) == pytest.approx(pi / 2, abs=1e-12)
    assert isinstance(wrap_angle(1.0), float)
    x = np.linspace(-20, 20, 4001)
    y = wrap_angle(x)
    assert isinstance(y, np.ndarray) and y.shape == x.shape
    assert np.all(y > -pi) and np.all(y <= pi)
    np.testing.assert_allclose(np.sin(y), np.sin(x), atol=1e-12)
    np.testing.assert_allclose(np.cos(y), np.cos(x), atol=1e-12)


# --------------------------------------------------------------------------- #
# CSV
# --------------------------------------------------------------------------- #
def test_csv_round_trip_array(tmp_path) -> None:
    rng = np.random.default_rng(0)
    vals = rng.uniform(-math.pi, math.pi, size=257)
    p = save_csv(tmp_path / "goals.csv", vals)
    lines = p.read_text().splitlines()
    assert lines[0] == "step,goal_rad" and lines[1].startswith("0,") and len(lines) == 258
    r = load_csv(p)
    assert isinstance(r, Recorded)
    np.testing.assert_allclose(r.samples, vals, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(r.samples, vals)  # repr round-trips exactly


def test_csv_round_trip_trajectory(tmp_path) -> None:
    f = sinusoid(1.0, 0.05)
    save_csv(tmp_path / "s.csv", f, n=300)
    np.testing.assert_allclose(load_csv(tmp_path / "s.csv").values(300), f.values(300), atol=1e-12, rtol=0)
    h = HumanLike(5, horizon=400)
    save_csv(tmp_path / "h.csv", h)  # n defaults to the horizon
    r = load_csv(tmp_path / "h.csv")
    assert len(r) == 400
    np.testing.assert_allclose(r.samples, h.values(400), atol=1e-12, rtol=0)
    with pytest.raises(ValueError):
        save_csv(tmp_path / "x.csv", f)  # infinite trajectory needs n
    with pytest.raises(ValueError):
        save_csv(tmp_path / "x.csv", [0.0, float("inf")])


def test_csv_other_layouts(tmp_path) -> None:
    p = tmp_path / "single.csv"
    p.write_text("0.5\n-0.25\n1e-3\n")
    np.testing.assert_array_equal(load_csv(p).samples, [0.5, -0.25, 1e-3])
    p = tmp_path / "single_hdr.csv"
    p.write_text("goal_rad\n0.5\n\n-0.25\n")
    np.testing.assert_array_equal(load_csv(p).samples, [0.5, -0.25])
    p = tmp_path / "two.csv"
    p.write_text("0,0.1\n1,0.2\n2,0.3\n")
    np.testing.assert_array_equal(load_csv(p).samples, [0.1, 0.2, 0.3])
    p = tmp_path / "two_hdr.csv"
    p.write_text("step,goal\n0, 0.1\n1, 0.2\n")
    np.testing.assert_array_equal(load_csv(p).samples, [0.1, 0.2])


@pytest.mark.parametrize(
    "content,line,fragment",
    [
        ("step,goal_rad\n0,0.1\n1,nan\n2,0.3\n", 3, "not finite"),
        ("step,goal_rad\n0,0.1\n1,inf\n", 3, "not finite"),
        ("step,goal_rad\n0,0.1\n1,abc\n", 3, "not a number"),
        ("step,goal_rad\n0,0.1\n2,0.2\n", 3, "consecutive"),
        ("step,goal_rad\n0,0.1\n1,0.2\n0,0.3\n", 4, "consecutive"),
        ("step,goal_rad\n1,0.1\n", 2, "consecutive"),
        ("step,goal_rad\n0,0.1\nx,0.2\n", 3, "not an integer"),
        ("step,goal_rad\n0,0.1\n1,0.2,7\n", 3, "column"),
        ("0.1\nNaN\n", 2, "not finite"),
        ("0.1\n0.2\nhello\n", 3, "not a number"),
    ],
)
def test_csv_bad_input(tmp_path, content: str, line: int, fragment: str) -> None:
    p = tmp_path / "bad_goals.csv"
    p.write_text(content)
    with pytest.raises(ValueError) as exc:
        load_csv(p)
    msg = str(exc.value)
    assert "bad_goals.csv" in msg
    assert f"line {line}" in msg
    assert fragment in msg


@pytest.mark.parametrize("content", ["", "\n\n", "step,goal_rad\n"])
def test_csv_empty(tmp_path, content: str) -> None:
    p = tmp_path / "empty_goals.csv"
    p.write_text(content)
    with pytest.raises(ValueError, match=r"empty_goals\.csv"):
        load_csv(p)


# --------------------------------------------------------------------------- #
# HumanLike
# --------------------------------------------------------------------------- #
def test_humanlike_deterministic_and_seed_dependent() -> None:
    a = HumanLike(7).values(1000)
    b = HumanLike(7).values(1000)
    np.testing.assert_array_equal(a, b)
    c = HumanLike(8).values(1000)
    assert not np.allclose(a, c)
    # query order does not matter, also past the horizon
    h1 = HumanLike(7, horizon=100)
    _ = h1(1500)
    h2 = HumanLike(7, horizon=100)
    np.testing.assert_array_equal(h1.values(2000), h2.values(2000))
    assert h1(0) == h1.start


def test_humanlike_bounds_speed_continuity() -> None:
    max_speed = 2.0
    bound = max_speed * DT + 1e-9
    any_hold = any_motion = 0
    for seed in range(20):
        h = HumanLike(seed, horizon=2000, max_speed=max_speed)
        v = h.values(2000)
        assert np.all(np.isfinite(v))
        assert v.min() >= -math.pi and v.max() <= math.pi
        d = np.abs(np.diff(v))
        assert d.max() <= bound
        any_hold += int(np.sum(d == 0.0))
        any_motion += int(np.sum(d > 1e-6))
        # every seed shows both holds and motion over 80 s
        assert np.any(d == 0.0) and np.any(d > 1e-3)
        kinds = {k for k, _, _ in h.segments}
        assert "hold" in kinds
    assert any_hold > 1000 and any_motion > 10000


def test_humanlike_custom_range_speed_and_start() -> None:
    for seed in range(10):
        h = HumanLike(seed, horizon=1500, angle_range=(-0.5, 1.0), max_speed=0.5, start=0.2)
        v = h.values(1500)
        assert v[0] == 0.2
        assert v.min() >= -0.5 and v.max() <= 1.0
        assert np.abs(np.diff(v)).max() <= 0.5 * DT + 1e-9
        assert h.max_step_change == pytest.approx(0.02)
    with pytest.raises(ValueError):
        HumanLike(0, start=4.0)
    with pytest.raises(ValueError):
        HumanLike(0, weights={"jump": 1.0})


@pytest.mark.parametrize("kind", G.SEGMENT_KINDS)
def test_humanlike_single_kind(kind: str) -> None:
    h = HumanLike(3, horizon=1500, weights={kind: 1.0})
    v = h.values(1500)
    d = np.abs(np.diff(v))
    assert v.min() >= -math.pi and v.max() <= math.pi
    assert d.max() <= 2.0 * DT + 1e-9
    assert {k for k, _, _ in h.segments} == {kind}
    if kind == "hold":
        assert np.all(v == v[0])
    else:
        assert d.max() > 1e-3


def test_humanlike_min_jerk_profile_shape() -> None:
    h = HumanLike(11, horizon=600, weights={"min_jerk": 1.0}, move_steps=(40, 40))
    _, s0, n = h.segments[0]
    v = h.values(s0 + n)
    a, b = v[0], v[s0 + n - 1]
    s = np.arange(0, n + 1) / n
    expected = a + (b - a) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    np.testing.assert_allclose(v[: n + 1], expected, atol=1e-12)


def test_humanlike_after_horizon_hold() -> None:
    h = HumanLike(2, horizon=300, after_horizon="hold")
    v = h.values(600)
    assert np.all(v[299:] == v[299])
    np.testing.assert_array_equal(v[:300], HumanLike(2, horizon=300).values(300))


def test_pickle_round_trip() -> None:
    objs = [
        sinusoid(0.5, 0.1),
        step(10, 1.0),
        Constant(0.4),
        SequentialGoals([0.1, 0.2], 5),
        Recorded([0.1, 0.2, 0.3]),
        HumanLike(42, horizon=200),
    ]
    for f in objs:
        g = pickle.loads(pickle.dumps(f))
        assert type(g) is type(f)
        np.testing.assert_array_equal(g.values(500), f.values(500))
    # a pickled HumanLike keeps generating the same continuation
    h = HumanLike(9, horizon=100)
    h2 = pickle.loads(pickle.dumps(h))
    np.testing.assert_array_equal(h2.values(3000), HumanLike(9, horizon=100).values(3000))


def test_random_human_like() -> None:
    h = random_human_like(5, horizon=300)
    assert isinstance(h, HumanLike) and h.seed == 5 and h.horizon == 300
    r1 = random_human_like(np.random.default_rng(1))
    r2 = random_human_like(np.random.default_rng(1))
    np.testing.assert_array_equal(r1.values(1000), r2.values(1000))
    rng = np.random.default_rng(1)
    x, y = random_human_like(rng), random_human_like(rng)
    assert x.seed != y.seed
    np.testing.assert_array_equal(HumanLike(x.seed).values(1000), x.values(1000))


def test_held_jumps_hold_each_goal_20_to_50_steps_and_cover_the_horizon():
    from efold_lib.goal_moves import held_jumps

    g = held_jumps(7, horizon=101)
    assert g.total_steps >= 101 and g.total_steps - int(g.hold_steps[-1]) < 101  # just enough segments
    assert np.all((g.hold_steps >= 20) & (g.hold_steps <= 50)) and np.all(np.abs(g.angles) <= math.pi)
    values = G.evaluate(g, 101)
    assert len(np.unique(values)) == len(g.angles)  # held, then a jump to a new goal at each switch
    assert np.array_equal(G.evaluate(held_jumps(7, horizon=101), 101), values)  # seeded
    assert not np.array_equal(G.evaluate(held_jumps(8, horizon=101), 101), values)
    for bad in (dict(horizon=0), dict(horizon=10, hold_steps=(0, 5)), dict(horizon=10, hold_steps=(9, 5))):
        with pytest.raises(ValueError, match="hold_steps"):
            held_jumps(1, **bad)
