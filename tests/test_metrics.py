"""Tests of efold_lib.metrics on signals with known answers (no simulation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efold_lib import metrics as M

T = np.arange(400)


def delayed_sinusoid(alpha: float, omega: float, k: int, n: int = 400, offset: float = 0.0) -> np.ndarray:
    """``alpha * sin(omega * (t - k))`` for t >= k, the initial value 0 before (a block that waits k steps)."""
    t = np.arange(n)
    return offset + np.where(t >= k, alpha * np.sin(omega * (t - k)), 0.0)


# --------------------------------------------------------------------------- wrapped MSE
def test_wrapped_mse_forgives_whole_turns() -> None:
    goal = 0.5 * np.sin(0.1 * T)
    assert M.wrapped_mse(goal + 2 * np.pi, goal) == pytest.approx(0.0, abs=1e-20)
    assert M.wrapped_mse(goal - 4 * np.pi + 0.1, goal) == pytest.approx(0.01)
    # just across +-pi: 3.1 vs -3.1 is 0.0832 rad apart, not 6.2
    assert M.wrapped_mse(np.array([3.1]), np.array([-3.1])) == pytest.approx((2 * np.pi - 6.2) ** 2)


def test_wrapped_error_range() -> None:
    e = M.wrapped_error(np.linspace(-20, 20, 1001), 0.0)
    assert np.all(e > -np.pi) and np.all(e <= np.pi)
    assert M.wrapped_error(np.pi, 0.0) == pytest.approx(np.pi)
    assert M.wrapped_error(-np.pi, 0.0) == pytest.approx(np.pi)


def test_wrapped_mse_is_vectorised_over_trials() -> None:
    goal = np.stack([np.sin(0.1 * T), np.sin(0.05 * T)])
    angle = goal + np.array([[0.1], [0.2]])
    np.testing.assert_allclose(M.wrapped_mse(angle, goal), [0.01, 0.04])
    with pytest.raises(ValueError):
        M.wrapped_mse(1.0, 1.0)


# --------------------------------------------------------------------------- latency
@pytest.mark.parametrize("omega", [0.1, 0.05, 0.2])
@pytest.mark.parametrize("k", [0, 1, 3, 7])
def test_pure_delay_of_k_steps_gives_latency_minus_k(omega: float, k: int) -> None:
    goal = 0.5 * np.sin(omega * T)
    angle = delayed_sinusoid(0.5, omega, k, offset=0.3)  # an offset does not matter
    assert M.latency_steps(angle, goal) == pytest.approx(-k, abs=0.02)
    assert M.latency_seconds(angle, goal) == pytest.approx(-k * 0.04, abs=0.02 * 0.04)


def test_lead_is_positive_and_amplitude_does_not_matter() -> None:
    goal = np.sin(0.1 * T)
    lead = 0.3 * np.sin(0.1 * (T + 2))
    assert M.latency_steps(lead, goal) == pytest.approx(2.0, abs=0.02)


def test_dominant_frequency_and_constant_goal() -> None:
    assert M.dominant_frequency(np.sin(0.1 * T)) == pytest.approx(0.1, abs=1e-3)
    assert M.dominant_frequency(0.2 + np.sin(0.05 * T) + 0.1 * np.sin(0.3 * T)) == pytest.approx(0.05, abs=1e-3)
    assert np.isnan(M.dominant_frequency(np.full(100, 0.7)))
    assert np.isnan(M.latency_steps(np.zeros(100), np.full(100, 0.7)))


def test_latency_is_vectorised_and_takes_a_given_frequency() -> None:
    goal = np.stack([np.sin(0.1 * T), np.sin(0.05 * T)])
    angle = np.stack([delayed_sinusoid(1, 0.1, 2), delayed_sinusoid(1, 0.05, 5)])
    lat = M.latency_steps(angle, goal)
    assert lat.shape == (2,)
    np.testing.assert_allclose(lat, [-2, -5], atol=0.03)
    assert M.latency_steps(angle[0], goal[0], omega=0.1) == pytest.approx(-2, abs=0.02)


def test_phase_difference_of_a_quarter_period() -> None:
    # cos leads sin by pi/2
    assert M.phase_difference(np.cos(0.1 * T), np.sin(0.1 * T)) == pytest.approx(np.pi / 2, abs=0.01)


# --------------------------------------------------------------------------- actions
def test_saturation_and_energy_on_hand_made_actions() -> None:
    a = np.zeros((4, 20))
    a[0, 0] = 1.0
    a[1, 1] = -1.0
    a[2, 2] = 0.995  # counts (>= 0.99)
    a[3, 3] = -0.98  # does not
    a[3, 4] = 0.5
    assert M.saturation_pct(a) == pytest.approx(100 * 3 / 80)
    assert M.total_energy(a) == pytest.approx(1 + 1 + 0.995 + 0.98 + 0.5)
    assert M.energy_per_100_steps(a) == pytest.approx((1 + 1 + 0.995 + 0.98 + 0.5) * 100 / 4)


def test_energy_bounds_and_batches() -> None:
    ones = np.ones((2, 50, 20))
    np.testing.assert_allclose(M.energy_per_100_steps(ones), [2000.0, 2000.0])
    np.testing.assert_allclose(M.saturation_pct(ones), [100.0, 100.0])
    assert M.energy_per_100_steps(np.zeros((10, 20))) == 0.0
    assert M.saturation_pct(np.full((10, 20), 0.5)) == 0.0
    with pytest.raises(ValueError):
        M.saturation_pct(np.zeros(20))


# --------------------------------------------------------------------------- step responses
ONSET = 50


def first_order(tau: float, n_after: int = 250, onset: int = ONSET) -> np.ndarray:
    """Discrete first-order lag y[j+1] = y[j] + (1 - a) (1 - y[j]), a = exp(-1/tau), from 0 at the onset."""
    y = np.zeros(onset + n_after)
    a = math.exp(-1.0 / tau)
    for i in range(onset, y.size - 1):
        y[i + 1] = y[i] + (1 - a) * (1.0 - y[i])
    return y


def second_order(zeta: float, wn: float, n_after: int = 700, onset: int = ONSET) -> np.ndarray:
    """The underdamped unit step response of a standard second-order system, sampled once per step."""
    j = np.arange(n_after, dtype=np.float64)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * j) * (np.cos(wd * j) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * j))
    return np.concatenate([np.zeros(onset), y])


@pytest.mark.parametrize("tau", [2.3, 4.3, 7.9])
def test_first_order_lag_settles_at_tau_ln20(tau: float) -> None:
    y = first_order(tau)
    expected = math.ceil(tau * math.log(20.0))  # 1 - exp(-j / tau) >= 0.95
    assert M.settling_time(y, ONSET) == expected
    m = M.step_metrics(y, ONSET)
    assert m["tst_steps"] == expected and bool(m["settled"])
    assert m["overshoot_pct"] <= 0.0  # never above the goal
    assert m["ess_pct"] == pytest.approx(0.0, abs=1e-6)
    assert y[ONSET + m["tp_steps"]] == y.max()  # monotone: the peak is where it reaches its final value
    assert m["tp_steps"] > expected


@pytest.mark.parametrize("zeta", [0.2, 0.4, 0.6])
def test_second_order_overshoot_matches_the_analytic_value(zeta: float) -> None:
    wn = 0.05  # rad/step: the peak is ~60 steps after the onset, well sampled
    y = second_order(zeta, wn)
    analytic = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert M.overshoot_pct(y, ONSET) == pytest.approx(analytic, abs=0.02)
    tp = math.pi / (wn * math.sqrt(1 - zeta**2))
    assert M.peak_time(y, ONSET) in (math.floor(tp), math.ceil(tp))


def test_settling_time_against_brute_force_and_not_settled() -> None:
    y = second_order(0.3, 0.1, n_after=400)
    r = y[ONSET:]
    inside = np.abs(r - 1) <= 0.05
    brute = next(j for j in range(r.size) if inside[j:].all())
    assert M.settling_time(y, ONSET) == brute
    never = np.concatenate([np.zeros(ONSET), np.full(100, 0.5)])
    assert np.isnan(M.settling_time(never, ONSET))
    assert not M.step_metrics(never, ONSET)["settled"]
    assert M.overshoot_pct(never, ONSET) == pytest.approx(-50.0)


def test_steady_state_error_and_scaling() -> None:
    y = np.concatenate([np.zeros(ONSET), np.full(100, 0.99)])
    assert M.steady_state_error_pct(y) == pytest.approx(-1.0)
    # a 0.5 -> 1.5 rad step of the same shape gives the same percentages
    y2 = 0.5 + first_order(3.0)
    assert M.settling_time(y2, ONSET, target=1.5, initial=0.5) == M.settling_time(first_order(3.0), ONSET)
    # a downward step
    down = 1.0 - first_order(3.0)
    assert M.settling_time(down, ONSET, target=0.0, initial=1.0) == M.settling_time(first_order(3.0), ONSET)


def test_step_metrics_are_vectorised() -> None:
    batch = np.stack([first_order(2.3), first_order(4.3)])
    np.testing.assert_array_equal(
        M.settling_time(batch, ONSET), [math.ceil(2.3 * math.log(20)), math.ceil(4.3 * math.log(20))]
    )
    assert M.step_metrics(batch, ONSET)["overshoot_pct"].shape == (2,)


def test_step_metric_arguments_are_checked() -> None:
    y = first_order(3.0)
    with pytest.raises(ValueError):
        M.settling_time(y, y.size)  # onset past the record
    with pytest.raises(ValueError):
        M.overshoot_pct(y, ONSET, target=0.0, initial=0.0)  # zero step
    with pytest.raises(ValueError):
        M.steady_state_error_pct(y, window=0)


# --------------------------------------------------------------------------- drops
def test_drop_counting() -> None:
    assert M.count_drops([False, True, True, False]) == 2
    assert M.drop_rate([False, True, True, False]) == 0.5
    assert M.count_drops([]) == 0
    assert math.isnan(M.drop_rate([]))


def test_tracking_metrics_dict() -> None:
    goal = 0.5 * np.sin(0.1 * T)
    angle = delayed_sinusoid(0.5, 0.1, 3)
    actions = np.full((400, 20), 0.25)
    m = M.tracking_metrics(angle, goal, actions)
    assert m["latency_steps"] == pytest.approx(-3, abs=0.02)
    assert m["latency_s"] == pytest.approx(-0.12, abs=1e-3)
    assert m["energy_per_100_steps"] == pytest.approx(500.0)
    assert m["saturation_pct"] == 0.0
    assert m["mse"] == pytest.approx(M.wrapped_mse(angle, goal))


def test_motion_error_split_charges_a_lag_to_the_moving_steps() -> None:
    # the reference holds at 0, ramps to 1 rad at 1 rad/s, holds; the block follows 3 steps late
    ref = np.concatenate([np.zeros(50), np.arange(1, 26) * 0.04, np.ones(50)])
    block = np.concatenate([np.zeros(3), ref[:-3]])
    s = M.motion_error_split(block, ref)
    assert s["mse"] == pytest.approx(M.wrapped_mse(block, ref))
    assert s["mse_moving"] + s["mse_holding"] == pytest.approx(s["mse"])
    assert s["moving_fraction"] == pytest.approx(26 / 125)  # 25 ramp steps + the central difference at its end
    # on the ramp the error is 0.12 rad; after it, two steps of the tail are held steps with error 0.08 and 0.04
    assert s["mse_holding"] == pytest.approx((0.08**2 + 0.04**2) / 125)
    assert s["moving_share"] == pytest.approx(1 - s["mse_holding"] / s["mse"])
    assert math.isnan(M.motion_error_split(ref, ref)["moving_share"])
    wrapped = M.motion_error_split(M.wrap_angle(block + 3.1), M.wrap_angle(ref + 3.1))  # crossing +-pi
    assert wrapped["mse"] == pytest.approx(s["mse"]) and wrapped["moving_fraction"] == s["moving_fraction"]
    with pytest.raises(ValueError):
        M.motion_error_split(block, ref[:-1])
    with pytest.raises(ValueError):
        M.motion_error_split(block, ref, speed_threshold=-1.0)


def test_bootstrap_mean_ci_covers_the_mean_and_narrows_with_more_tests():
    rng = np.random.default_rng(3)
    few, many = rng.exponential(0.05, 10), rng.exponential(0.05, 1000)
    lo, hi = M.bootstrap_mean_ci(few)
    assert lo < few.mean() < hi
    lo2, hi2 = M.bootstrap_mean_ci(many)
    assert lo2 < 0.05 < hi2  # the true mean of the exponential
    assert hi2 - lo2 < (hi - lo) / 3  # ~ 1/sqrt(n): 10x the tests, ~3x narrower
    assert M.bootstrap_mean_ci(few) == (lo, hi)  # seeded: a table renders the same numbers
    assert M.bootstrap_mean_ci([0.2, 0.2, 0.2]) == pytest.approx((0.2, 0.2))
    assert all(math.isnan(x) for x in M.bootstrap_mean_ci([0.1]))
    with pytest.raises(ValueError, match="finite"):
        M.bootstrap_mean_ci([0.1, math.nan])
    with pytest.raises(ValueError, match="level"):
        M.bootstrap_mean_ci([0.1, 0.2], level=1.0)


def _stall_session(hold_steps: int, start: int = 50, n: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """A goal that jumps 2 rad at ``start``; the block holds still for ``hold_steps`` steps, then follows."""
    goal = np.where(np.arange(n) >= start, 2.0, 0.0)
    block = np.zeros(n)
    block[start + hold_steps :] = 2.0
    block[start : start + hold_steps] = 0.01 * np.sin(np.arange(hold_steps))  # jitter well under 0.25 rad
    return block, goal


def test_a_block_held_still_far_from_its_goal_for_a_second_is_one_stall() -> None:
    block, goal = _stall_session(40)
    mask = M.stall_mask(block, goal)
    assert M.stall_count(mask) == 1 and int(mask.sum()) == 40
    assert mask[50] and mask[89] and not mask[49] and not mask[90]
    short = M.stall_mask(*_stall_session(24))  # under 1 s: not a stall
    assert M.stall_count(short) == 0 and not short.any()


def test_a_lagging_but_turning_block_and_a_whole_turn_away_are_not_stalls() -> None:
    t = np.arange(300)
    goal = 0.1 * t  # 2.5 rad/s
    assert not M.stall_mask(goal - 1.5, goal).any()  # 1.5 rad behind, but turning: not still
    assert not M.stall_mask(np.zeros(300), np.full(300, 2 * np.pi)).any()  # the same angle a turn away
    assert M.stall_mask(np.zeros(300), np.full(300, 2 * np.pi + 1.2)).all()  # 1.2 rad away, wrapped


def test_stalls_are_counted_separately_and_batched() -> None:
    b1, g1 = _stall_session(30, start=20)
    b2, g2 = _stall_session(30, start=150)
    block = np.where(np.arange(250) < 120, b1, b2 - 2.0 + b1)
    goal = np.where(np.arange(250) < 120, g1, g2 - 2.0 + g1)
    assert M.stall_count(M.stall_mask(block, goal)) == 2
    batch = M.stall_mask(np.stack([block, goal]), np.stack([goal, goal]))
    assert batch.shape == (2, 250) and M.stall_count(batch).tolist() == [2, 0]
    assert not M.stall_mask(block[:10], goal[:10]).any()  # shorter than a window
    with pytest.raises(ValueError):
        M.stall_mask(block, goal, min_steps=1)


def test_wilson_interval_matches_known_values() -> None:
    assert M.wilson_interval(0, 20) == pytest.approx((0.0, 0.16112), abs=1e-5)
    assert M.wilson_interval(10, 20) == pytest.approx((0.29930, 0.70070), abs=1e-5)
    assert M.wilson_interval(20, 20)[1] == 1.0
    assert all(math.isnan(x) for x in M.wilson_interval(0, 0))
    with pytest.raises(ValueError):
        M.wilson_interval(3, 2)
