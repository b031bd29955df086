"""The block-speed measurement: its arithmetic on made-up records, and a real run."""

from __future__ import annotations

import numpy as np
import pytest

from efold_lib.evaluation.speed import FASTEST, block_speed, turn_speed


def test_turn_speed_on_a_ramp_that_settles():
    onset, amp = 5, 2.0
    # 0.125 rad per step (exact in binary) from the step after the onset: 0.125 k at step onset + k
    ramp = np.concatenate([np.zeros(onset + 1), np.linspace(0.125, 2.0, 16), np.full(30, 2.0)])
    r = turn_speed(ramp, onset, amp)
    assert r["sustained_rad_per_step"] == pytest.approx(0.125, abs=1e-12)
    assert r["peak_rad_per_step"] == pytest.approx(0.125, abs=1e-12)
    # within 5 % (0.1 rad) of 2 rad only from 2.0 on (1.875 is 0.125 short): the 16th step after the onset
    assert r["settling_steps"] == 16
    # its phases: 5 % turned (0.1 rad) at the first step, inside the band at the 16th, no overshoot
    assert (r["start_steps"], r["reach_steps"], r["overshoot_pct"]) == (1, 16, 0.0)
    down = turn_speed(-ramp, onset, -amp)  # a step the other way has the same speeds and phases
    assert down == r


def test_step_phases_of_a_record_that_overshoots_and_rings():
    from efold_lib.evaluation.speed import step_phases

    onset, amp = 2, 1.0
    # still for 3 steps after the onset, 0.25 rad per step up to 1.25 (25 % past), back to 1.0 at step 9
    rec = np.array([0.0] * (onset + 4) + [0.25, 0.5, 0.75, 1.0, 1.25, 1.0] + [1.0] * 20)
    p = step_phases(rec, onset, amp)
    assert p == {"start_steps": 4, "reach_steps": 7, "overshoot_pct": pytest.approx(25.0)}
    r = turn_speed(rec, onset, amp)
    assert r["settling_steps"] == 9 and r["settling_steps"] - r["reach_steps"] == 2  # the stop: 2 steps
    # a block that never moves has neither a start nor a reach
    assert step_phases(np.zeros(30), onset, amp) == {"start_steps": None, "reach_steps": None, "overshoot_pct": 0.0}


def test_a_record_that_never_settles_says_so_and_bad_input_is_refused():
    assert turn_speed(np.linspace(0, 1.0, 60), 5, 2.0)["settling_steps"] is None
    for bad in (dict(amplitude=0.0), dict(amplitude=float("nan"))):
        with pytest.raises(ValueError, match="amplitude"):
            turn_speed(np.zeros(60), 5, **bad)
    with pytest.raises(ValueError, match="record"):
        turn_speed(np.zeros(5 + FASTEST), 5, 1.0)
    with pytest.raises(ValueError, match="record"):
        turn_speed(np.array([0.0] * 30 + [np.nan] * 30), 5, 1.0)


def test_block_speed_of_a_real_policy_and_of_zero_actions():
    r = block_speed("efold-authors", amplitudes=(2.0,), trials=2, steps=80)
    s = r["amplitudes"]["2"]
    assert s["drops"] == 0 and len(s["rows"]) == 2
    assert 0.05 < s["sustained_rad_per_step_mean"] < 0.5  # it turns the block towards the goal
    assert s["sustained_rad_per_s_mean"] == pytest.approx(s["sustained_rad_per_step_mean"] / 0.04)
    done = [x for x in s["rows"] if x["settling_steps"] is not None]
    for x in done:  # a settled trial starts, then reaches the band, then stays in it
        assert 0 < x["start_steps"] < x["reach_steps"] <= x["settling_steps"]
    if done:
        assert s["stop_steps_mean"] == pytest.approx(
            np.mean([x["settling_steps"] for x in done]) - np.mean([x["reach_steps"] for x in done])
        )
        assert s["start_steps_mean"] == pytest.approx(np.mean([x["start_steps"] for x in done]))
    else:
        assert s["stop_steps_mean"] is None
    z = block_speed("zero", amplitudes=(2.0,), trials=1, steps=40)["amplitudes"]["2"]
    assert z["drops"] == 1 or z["sustained_rad_per_step_mean"] < s["sustained_rad_per_step_mean"] / 3


def test_the_large_step_screen_reports_the_worst_trial_and_marks_a_policy_that_never_settles():
    from efold_lib.evaluation.speed import large_step_markdown, large_step_screen

    res = large_step_screen({"authors": "efold-authors", "still": "zero"}, trials=2)
    a = res["policies"]["authors"]
    for amp in ("2", "3"):
        s = [r["settling_steps"] for r in a[amp]["rows"]]
        assert a[amp]["all_settled"] == all(x is not None for x in s)
        assert a[amp]["settling_steps_max"] == (max(s) if a[amp]["all_settled"] else None)
    z = res["policies"]["still"]["2"]
    assert not z["all_settled"] and z["settling_steps_max"] is None
    from efold_lib.evaluation.speed import censored_settling

    assert res["record_steps"] == 170 and censored_settling(res, "still") == 170.0  # never settles: the cap
    t = [r["settling_steps"] for amp in ("2", "3") for r in a[amp]["rows"]]
    assert censored_settling(res, "authors") == pytest.approx(np.mean([170 if x is None else x for x in t]))
    md = large_step_markdown(res).splitlines()
    assert [line.split(" | ")[0] for line in md[2:]] == ["| authors", "| still"]
    assert md[3].split(" | ")[1].split(" / ")[2] == "-"  # no worst settling for a record that never settles
    from efold_lib.evaluation.speed import large_step_phase_markdown

    ph = large_step_phase_markdown(res).splitlines()
    assert [line.split(" | ")[0] for line in ph[2:]] == ["| authors", "| still"]
    assert ph[3].split(" | ")[1] == "- / - / - / -"  # no phases for a policy with no settled trial
    if a["2"]["settled"]:
        assert ph[2].split(" | ")[1].split(" / ")[0] == f"{a['2']['start_steps_mean']:.1f}"
    with pytest.raises(ValueError, match="at least one"):
        large_step_screen({})


def test_the_large_steps_command_refuses_bad_input_with_one_line(capsys):
    from efold_lib.cli import main

    for argv in (
        ["--policies", "best", "--trials", "0"],
        [],
        ["--kept", "/no/such/run/top"],
        ["--policies", "best", "--step-rate", "gyro"],
        ["--policies", "best+leash0"],
        ["--policies", "no-such-policy+autolead"],
    ):
        assert main(["large-steps", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:")


def test_the_large_steps_command_takes_the_comparisons_policy_specs(tmp_path):
    """``large-steps --policies best+leash1.5``: the same wrappers as ``anticipation``, on the same trials."""
    import json

    from efold_lib.cli import main

    out = tmp_path / "steps.json"
    assert main(["large-steps", "--policies", "best", "best+leash1.5", "--trials", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["policies"]
    plain, leashed = (res[k]["3"]["rows"][0] for k in ("best", "best+leash1.5"))
    assert plain["seed"] == leashed["seed"] == 60000 and plain != leashed  # the leash acts on a 3 rad step


def test_a_step_with_a_given_rate_reaches_the_goal_rate_input_and_nothing_else():
    from efold_lib.env import make_env
    from efold_lib.goals import GivenRate, Step

    seen = {}
    for name, goal in (("difference", Step(3, 2.0)), ("zero", GivenRate(Step(3, 2.0), 0.0))):
        env = make_env(reward="sparse", max_steps=None, goal_rate=True)
        obs, _ = env.reset(seed=1, options={"goal_source": goal, "initial_angle": 0.0})
        rates, angles = [obs["desired_goal"][7]], []
        for _ in range(6):
            obs, _, _, _, info = env.step(np.zeros(20))
            rates.append(obs["desired_goal"][7])
            angles.append(info["step_goal_angle"])
        env.close()
        seen[name] = (np.array(rates), angles)
    d, z = seen["difference"], seen["zero"]
    assert d[1] == z[1] == [0.0, 0.0, 0.0, 2.0, 2.0, 2.0]  # the same goals; step 3 runs with the new one
    assert d[0][3] == pytest.approx(2.0 / 0.04) and np.count_nonzero(d[0]) == 1  # the jump, for one step
    assert np.all(z[0] == 0.0)
    with pytest.raises(ValueError, match="rate"):
        GivenRate(Step(3, 2.0), float("nan"))
    with pytest.raises(TypeError, match="GoalTrajectory"):
        GivenRate(lambda t: 0.0)


def test_the_step_rate_changes_only_what_policies_with_the_rate_input_see():
    from efold_lib.evaluation.speed import large_step_screen

    specs = {"authors": "efold-authors", "anticipate": "anticipate"}
    d = large_step_screen(specs, trials=1, step_rate="difference")
    z = large_step_screen(specs, trials=1, step_rate="zero")
    assert d["step_rate"] == "difference" and z["step_rate"] == "zero"
    assert d["policies"]["authors"] == z["policies"]["authors"]  # 7-entry goals: the rate never reaches it
    assert d["policies"]["anticipate"] != z["policies"]["anticipate"]  # it reads the rate: the spike changes it
    with pytest.raises(ValueError, match="step_rate"):
        block_speed("efold-authors", trials=1, step_rate="gyro")


def test_the_censored_window_averages_a_runs_kept_epochs_in_the_span():
    from efold_lib.evaluation.speed import censored_settling_window

    def trials(*settle):
        return {"2": {"rows": [{"settling_steps": x} for x in settle]}}

    screen = {
        "record_steps": 170,
        "policies": {
            "best": trials(10, 10),
            "r epoch 2": trials(20, None),  # (20 + 170) / 2 = 95
            "r epoch 8": trials(30, 40),  # 35
            "r epoch 10": trials(50, 50),  # 50
            "r2 epoch 8": trials(1, 1),  # another run: never counted for "r"
        },
    }
    assert censored_settling_window(screen, "r", 8, 16) == {"mean": 42.5, "epochs": [8, 10]}
    assert censored_settling_window(screen, "r", 2, 8) == {"mean": 65.0, "epochs": [2, 8]}
    with pytest.raises(ValueError, match="no kept epoch"):
        censored_settling_window(screen, "r", 12, 16)


def test_the_implied_lead_window_averages_a_runs_kept_epochs_in_the_span():
    from efold_lib.training.diagnostics import implied_lead_window

    def row(label, lead):
        return {"policy": label, "lead": {"median_s": lead}}

    result = {
        "rows": [
            row("anticipate", 0.5),
            row("r epoch 2", 0.01),
            row("r epoch 8", 0.06),
            row("r epoch 10", 0.10),
            row("r epoch 10 (checkpoint)", 9.0),  # the last checkpoint's row: not a kept epoch
            row("r2 epoch 8", 1.0),  # another run
        ]
    }
    got = implied_lead_window(result, "r", 8, 24)
    assert got["epochs"] == [8, 10] and got["mean"] == pytest.approx(0.08)
    assert implied_lead_window(result, "r", 2, 2) == {"mean": 0.01, "epochs": [2]}
    with pytest.raises(ValueError, match="no kept epoch"):
        implied_lead_window(result, "r", 12, 16)
