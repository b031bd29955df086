"""The self-tuning command prediction: the hand's lag estimated online (:mod:`efold_lib.teleop.lag`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from efold_lib.goals import DT
from efold_lib.teleop.lag import LagEstimator
from efold_lib.teleop.safety import SafetyConfig, SafetyLayer


def _wrap(x):
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


def _delayed(signal_fn, delay_s: float, n: int):
    t = np.arange(n) * DT
    return signal_fn(t), signal_fn(t - delay_s)


@pytest.mark.parametrize("delay_s", [0.0, 0.08, 0.176, 0.3])
def test_measure_recovers_a_known_delay_between_steps(delay_s):
    rng = np.random.default_rng(0)

    def swing(t):  # an operator-like mix of two swings, crossing +-pi
        return 2.5 * np.sin(2 * np.pi * 0.35 * t) + 0.8 * np.sin(2 * np.pi * 0.9 * t + 1.0) + 3.0

    goal, block = _delayed(swing, delay_s, 100)
    block = _wrap(block + rng.normal(0, 0.01, block.shape))  # the block's angle as the sim reports it: wrapped
    got = LagEstimator().measure(goal, block)
    assert got == pytest.approx(delay_s, abs=0.012)  # within a third of a control step


def test_a_goal_that_barely_moves_says_nothing_and_the_estimate_stays():
    est = LagEstimator(initial_s=0.12)
    for k in range(300):
        assert est.update(0.3 + 0.001 * math.sin(k / 7), 0.3) == 0.12
    assert est.updates == 0 and est.last_measured_s is None


def test_update_moves_the_estimate_half_way_per_window_towards_the_measured_lag():
    goal, block = _delayed(lambda t: 1.5 * np.sin(2 * np.pi * 0.5 * t), 0.2, 400)
    est = LagEstimator(initial_s=0.0)
    seen = [est.update(g, b) for g, b in zip(goal, block, strict=True)]
    # the first window is full at step 100; then one estimate every 25 steps, each half way to 0.2 s
    assert seen[98] == 0.0 and seen[99] == pytest.approx(0.1, abs=0.01)
    assert est.updates == 13 and est.lag_s == pytest.approx(0.2, abs=0.01)
    est.update(float("nan"), 0.0)  # a bad reading empties the window, keeps the estimate
    assert len(est._goal) == 0 and est.lag_s == pytest.approx(0.2, abs=0.01)


@pytest.mark.parametrize(
    "bad",
    [
        dict(initial_s=-0.1),
        dict(max_lag_s=0),
        dict(gain=0),
        dict(gain=1.5),
        dict(window=10),
        dict(every=0),
        dict(min_motion=float("nan")),
        dict(window=True),
    ],
)
def test_bad_estimator_settings_raise(bad):
    with pytest.raises(ValueError, match="LagEstimator"):
        LagEstimator(**bad)


def test_safety_layer_leads_by_the_lag_of_a_plant_it_was_not_told():
    # a plant that follows the goal 5 steps (0.2 s) late; the operator swings; nothing tells the layer the delay
    safety = SafetyLayer(auto_lead=True, max_rate=None)
    assert SafetyConfig(auto_lead=True).lead_s == 0.0 and safety.lag is not None
    goals: list[float] = []
    leads = []
    for k in range(600):
        t = k * DT
        block = goals[k - 5] if k >= 5 else 0.0
        out = safety.update(1.2 * math.sin(2 * math.pi * 0.4 * t), t, _wrap(block).item())
        goals.append(out.goal)
        leads.append(out.lead)
    # the goal sent carries the lead, so the plant's lag behind it stays 0.2 s: the estimate does not chase itself
    assert safety.lag.lag_s == pytest.approx(0.2, abs=0.015) and safety.lag.updates >= 15
    assert max(abs(x) for x in leads[-100:]) > 0.2  # it leads: about v * 0.2 s at 3 rad/s peak
    # the lead cancels the plant's delay: the block now follows the operator with little lag
    t = np.arange(600) * DT
    op = 1.2 * np.sin(2 * np.pi * 0.4 * t)
    block = np.r_[np.zeros(5), goals[:-5]]
    errs = [np.mean(_wrap(block[400:] - np.roll(op, d)[400:]) ** 2) for d in range(8)]
    assert int(np.argmin(errs)) <= 1


def test_hold_empties_the_window_and_a_fixed_lead_is_the_default():
    safety = SafetyLayer(auto_lead=True, lead_s=0.1)
    assert safety.lag.lag_s == 0.1
    for k in range(50):
        safety.update(0.01 * k, k * DT, 0.0)
    assert len(safety.lag._goal) > 0
    safety.update(None, 50 * DT, 0.0, fresh=False)
    safety.update(None, 60 * DT, 0.0, fresh=False)  # 0.4 s without data: HOLD
    assert safety.hold and len(safety.lag._goal) == 0
    assert SafetyLayer().lag is None
    with pytest.raises(ValueError, match="auto_lead"):
        SafetyConfig(auto_lead="yes")


def test_in_a_real_session_the_estimate_lands_on_the_policys_lag():
    from efold_lib.env import make_env
    from efold_lib.teleop import TeleopLoop
    from efold_lib.teleop.measure import _load_policy
    from efold_lib.teleop.operator import StandInOperator
    from efold_lib.teleop.sources import make_source

    env = make_env(reward="dense", max_steps=None, goal_rate=True)
    try:
        pol = _load_policy("best")[0]
        safety = SafetyLayer(auto_lead=True)
        loop = TeleopLoop(pol, make_source("camera", StandInOperator(seed=3), seed=3), env=env, seed=3, safety=safety)
        m = loop.run(20.0, realtime=False)
    finally:
        env.close()
    # best lags its goal by about 0.17 s in Table IV; the window gives estimates from 4 s on
    assert safety.lag.updates >= 10 and 0.08 <= safety.lag.lag_s <= 0.35
    assert np.isfinite(m["mse_operator"])


def test_table_iv_with_the_auto_lead_records_its_estimates_and_renders_them(tmp_path: Path, capsys):
    from efold_lib.cli import main
    from efold_lib.teleop.measure import table_iv, table_iv_path, write_table_iv_markdown

    assert table_iv_path(0.0, 0.0, True).name == "table4_telemanipulation_leadauto.json"
    assert table_iv_path(0.1, 1.5, True).name == "table4_telemanipulation_leadauto_leash1.5.json"
    base, auto = tmp_path / "base.json", tmp_path / "auto.json"
    table_iv(tests=2, seconds=5.0, sensors=("imu",), policies=("efold-authors",), out=base)
    res = table_iv(tests=2, seconds=5.0, sensors=("imu",), policies=("efold-authors",), out=auto, auto_lead=True)
    assert res["config"]["auto_lead"] is True
    assert all("auto_lead_s" in t for t in res["cells"]["imu/efold-authors"]["tests"])
    md = write_table_iv_markdown(tmp_path / "t.md", [base, auto]).read_text()
    rows = [line for line in md.splitlines() if line.startswith("| imu | efold-authors |")]
    assert rows[0].split(" | ")[2] == "0" and rows[1].split(" | ")[2].startswith("auto (")
    assert "--auto-lead" in md and rows[2].split(" | ")[2].startswith("auto (")  # the paired effect's row
    with pytest.raises(ValueError, match=r"cannot merge.*auto_lead False .asked True"):
        table_iv(
            tests=2, seconds=5.0, sensors=("imu",), policies=("efold-authors",), out=base, merge=True, auto_lead=True
        )
    out = tmp_path / "cli.json"
    args = ["teleop-table", "--tests", "1", "--seconds", "0.4", "--sensors", "imu", "--policies", "zero"]
    assert main([*args, "--auto-lead", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["config"]["auto_lead"] is True
    capsys.readouterr()
