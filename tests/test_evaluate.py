"""Tests of efold_lib.evaluate: the paper's test protocols, their JSON, the evaluate/track/tables CLIs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from efold_lib import evaluate as ev
from efold_lib import metrics
from efold_lib.cli import main
from efold_lib.goals import Sinusoid, save_csv
from efold_lib.policies import load_policy

AUTHORS = "efold-authors"


@pytest.fixture(scope="module")
def authors():
    return load_policy(AUTHORS)


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- trials and protocols
def test_sinusoid_trial_matches_rollout_metrics(authors) -> None:
    row = ev.sinusoid_trial(authors, 0.5, 0.1, seed=3, steps=120)
    r = ev.rollout(authors, Sinusoid(0.5, 0.1), 120, seed=3, initial_angle=0.0)
    assert row["steps"] == 120 and not row["dropped"]
    assert row["mse"] == pytest.approx(float(metrics.wrapped_mse(r.angle, r.goal)))
    assert row["latency_steps"] == pytest.approx(float(metrics.latency_steps(r.angle, r.goal)))
    assert row["latency_s"] == pytest.approx(row["latency_steps"] * 0.04)
    assert -10 < row["latency_steps"] < 0  # the authors' actor lags a few steps
    assert 0 <= row["saturation_pct"] <= 100 and 0 < row["energy_per_100_steps"] < 2000


def test_sinusoid_protocol_is_deterministic_per_seed(authors) -> None:
    conds = ((0.5, 0.1), (1.0, 0.05))
    a = ev.sinusoid_protocol(authors, trials=2, seed=5, conditions=conds, steps=80, progress=False)
    b = ev.sinusoid_protocol(AUTHORS, trials=2, seed=5, conditions=conds, steps=80, progress=False)
    assert [c.per_trial for c in a.conditions] == [c.per_trial for c in b.conditions]
    c = a.condition(0.5, 0.1)
    assert c.trials == 2 and c.completed + c.drops <= 2 and [t["seed"] for t in c.per_trial] == [5, 6]
    assert c.mse["n"] == c.completed and c.mse["mean"] == pytest.approx(np.mean([t["mse"] for t in c.per_trial]))
    j = a.to_json()
    json.dumps(j, allow_nan=False)
    keys = {"alpha", "omega", "trials", "mse", "latency_steps", "saturation_pct", "energy_per_100_steps", "drops"}
    assert keys <= set(j["conditions"][0])
    assert set(j["conditions"][0]["mse"]) == {"mean", "std", "n"}


def test_step_trial_times_count_from_the_onset(authors) -> None:
    row = ev.step_trial(authors, seed=0, steps=150)
    r = ev.rollout(authors, ev.Step(50, 1.0, 0.0), 150, seed=0, initial_angle=0.0)
    y = ev.step_response(r)
    assert y[0] == r.reset_angle and abs(r.reset_angle) < 0.3 and y.size == 151  # the reset settles the block a little
    assert row["tp_steps"] == int(np.argmax(y[50:]))
    assert row["settled"] and 0 < row["tst_steps"] < 100
    assert abs(row["ess_pct"]) < 10


def test_zero_policy_never_settles() -> None:
    res = ev.step_protocol("zero", trials=1, steps=120, progress=False)
    assert res.settled_fraction == 0.0 and res.tst_steps["n"] == 0 and res.tst_steps["mean"] is None
    assert res.per_trial[0]["tst_steps"] is None and res.best_seed is None
    j = res.to_json()
    json.dumps(j, allow_nan=False)
    assert {"trials", "tp_steps", "tst_steps", "overshoot_pct", "ess_pct", "settled_fraction", "drops"} <= set(j)


def test_validation_and_standard_protocols_agree_with_the_training_functions(authors) -> None:
    v = ev.validation_protocol(authors, trials=1, seed=10_001, progress=False)
    ref = ev.sequential_validation(authors, n_trials=1, seed=10_001)
    np.testing.assert_allclose(np.array(v["final_errors"], dtype=float), ref.final_errors)
    assert v["success_rate_0.1"] == ref.success_01 and v["success_rate_0.05"] == ref.success_005
    assert v["drops"] == ref.drops and v["trials"] == 1 and len(v["final_errors"]) == 3
    s = ev.standard_protocol(authors, trials=3, seed=0, progress=False)
    ref_s = ev.standard_episodes(authors, n_episodes=3, seed=0)
    assert s["success_rate_0.1"] == ref_s.success and s["success_rate_0.05"] == ref_s.success_005
    assert len(ref_s.final_errors) == 3 and ref_s.dropped == [False] * 3


def test_parallel_workers_give_the_same_trials(authors) -> None:
    specs = [{"seed": 7 + i, "steps": 60, "onset": 20, "target": 1.0} for i in range(2)]
    here = ev.run_trials(AUTHORS, "step", specs, workers=1, progress=False)
    there = ev.run_trials(AUTHORS, "step", specs, workers=2, progress=False)  # by name
    assert here == there
    pickled = ev.run_trials(authors, "step", specs[:1], workers=2, progress=False)  # object, pickled
    assert pickled == here[:1]


def test_ray_engine_gives_the_same_trials_on_one_local_node() -> None:
    pytest.importorskip("ray")
    specs = [{"seed": 3 + i} for i in range(3)]
    here = ev.run_trials(AUTHORS, "standard", specs, workers=1, progress=False)
    there = ev.run_trials(AUTHORS, "standard", specs, workers=2, engine="ray", progress=False)
    assert there == here


def test_unpicklable_policy_and_bad_arguments_are_refused() -> None:
    class Local:
        act = staticmethod(lambda obs: np.zeros(20))

    with pytest.raises(ValueError, match="name or path"):
        ev.run_trials(
            Local(), "step", [{"seed": 0, "steps": 5, "onset": 1, "target": 1.0}] * 2, workers=2, progress=False
        )
    with pytest.raises(ValueError):
        ev.run_trials("zero", "nope", [{}], progress=False)
    with pytest.raises(ValueError):
        ev.sinusoid_protocol("zero", trials=0, progress=False)
    with pytest.raises(ValueError):
        ev.run_trials("zero", "step", [{}], workers=0, progress=False)
    with pytest.raises(ValueError, match="unknown engine"):
        ev.run_trials("zero", "step", [{}], engine="spark", progress=False)


def test_old_result_objects_still_work(authors) -> None:
    res = ev.standard_episodes(authors, n_episodes=1, seed=0)
    assert set(res.as_dict()) >= {"success", "drops", "n_episodes", "env_steps"}
    r = ev.rollout(authors, Sinusoid(0.5, 0.1), 5, seed=0)
    assert r.steps == 5 and np.isfinite(r.reset_angle)


# --------------------------------------------------------------------------- tables
def fake_results() -> dict:
    stat = {"mean": 0.02, "std": 0.001, "n": 3}
    cond = [
        {"alpha": a, "omega": w, "trials": 3, "drops": 0, **{k: stat for k in ev.TRACKING_KEYS}}
        for a, w in ev.SINUSOID_CONDITIONS
    ]
    step = {"trials": 3, "drops": 1, "settled_fraction": 2 / 3, **{k: stat for k in ev.STEP_KEYS}}
    succ = {"trials": 3, "success_rate_0.1": 0.5, "success_rate_0.05": 0.25, "drops": 0}
    return {
        "policy": "mine",
        "trials": {"sinusoid": 3},
        "paper_trials": ev.DEFAULT_TRIALS,
        "seed": 1,
        "workers": 1,
        "machine": {"cpu_count": 2, "platform": "test", "utc": "now"},
        "wall_s": 1.0,
        "protocols": {"sinusoid": {"conditions": cond}, "step": step, "validation": succ, "standard": succ},
    }


def test_tables_put_the_paper_rows_in_as_printed(tmp_path: Path) -> None:
    from efold_lib.paths import PAPER_TABLES_JSON

    if not PAPER_TABLES_JSON.is_file():
        pytest.skip(f"the paper's numbers ({PAPER_TABLES_JSON}) are not in this checkout")
    printed = json.loads(PAPER_TABLES_JSON.read_text())
    ev.write_json(fake_results(), tmp_path / "mine.json")
    md = ev.write_tables(tmp_path)
    text = md.read_text()
    assert "see paper" not in text and "issue" not in text
    assert "paper (dense)" in text and "paper (sparse)" in text
    assert "0.0200 ± 0.0010" in text and "| mine |" in text
    assert text.count("| mine |") == 6 and text.count("| 0.5 | 0.1 | mine |") == 1  # 4 conditions, step, success
    assert "| 0.5 | 0.1 | paper (dense) | | 0.01 | -1.93 | -0.077 | 6.75 | 666.92 | |" in text
    assert "| paper (sparse) | | 163 | 109 | -1.43 | -1.51 | | |" in text
    rows = json.loads((tmp_path / "tables.json").read_text())
    assert rows["policies"] == ["mine"] and rows["paper_source"] == "../shared/paper/efold-tables.json"
    paper = [r for r in rows["table2"] if r["paper"]]
    # every paper cell is the number printed in the paper, none typed here and none left out
    for src in ("Dense", "Sparse"):
        want = [r for r in printed["table_II_sinusoid_200_tests"] if r["policy"] == src]
        got = [r for r in paper if r["source"] == f"paper ({src.lower()})"]
        assert [(r["alpha"], r["omega"]) for r in got] == [tuple(c) for c in ev.SINUSOID_CONDITIONS]
        got_by_cell = {(r["alpha"], r["omega"]): r for r in got}
        for w in want:
            g = got_by_cell[(w["alpha"], w["omega"])]
            assert (g["mse"], g["latency_steps"], g["saturation_pct"], g["energy_per_100_steps"]) == (
                w["mse"],
                w["latency_steps"],
                w["sat_pct"],
                w["energy"],
            )
    step = {r["source"]: r for r in rows["table3"] if r["paper"]}
    for w in printed["table_III_step_200_tests"]:
        g = step[f"paper ({w['policy'].lower()})"]
        assert (g["tp_steps"], g["tst_steps"], g["overshoot_pct"], g["ess_pct"]) == (
            w["tp_steps"],
            w["tst_steps"],
            w["os_pct"],
            w["ess_pct"],
        )


def test_tables_without_the_paper_file_omit_its_rows_and_say_why(tmp_path: Path) -> None:
    ev.write_json(fake_results(), tmp_path / "mine.json")
    md = ev.write_tables(tmp_path, paper=tmp_path / "no-such-paper.json")
    text = md.read_text()
    assert "paper (" not in text and "see paper" not in text
    assert "No paper rows" in text and "no-such-paper.json" in text and "not in this checkout" in text
    assert text.count("| mine |") == 6  # our rows are all there
    rows = json.loads((tmp_path / "tables.json").read_text())
    assert not any(r["paper"] for r in rows["table2"] + rows["table3"]) and rows["paper_source"] is None
    assert "not in this checkout" in rows["paper_note"]
    bad = tmp_path / "bad-paper.json"
    bad.write_text('{"table_II_sinusoid_200_tests": [{"policy": "Dense"}]}')
    with pytest.raises(ValueError, match=r"bad-paper\.json"):  # there but wrong: an error, never a silent gap
        ev.write_tables(tmp_path, paper=bad)


# --------------------------------------------------------------------------- CLI
def test_cli_evaluate_step_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "step.json"
    assert (
        main(
            ["evaluate", "--policy", "zero", "--protocol", "step", "--trials", "1", "--json", str(out), "--no-progress"]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["protocol"] == "step" and data["trials"] == 1 and data["trials_paper"] == 200
    assert data["machine"]["cpu_count"] >= 1


def test_cli_evaluate_standard_to_stdout(capsys) -> None:
    assert (
        main(
            ["evaluate", "--policy", AUTHORS, "--protocol", "standard", "--trials", "1", "--json", "-", "--no-progress"]
        )
        == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert {"trials", "success_rate_0.1", "success_rate_0.05", "drops"} <= set(data)


def test_rank_policies_orders_candidates_on_one_selection_set(authors, capsys) -> None:
    rows = ev.rank_policies(["zero", authors], trials=3, progress=False)
    assert [r["rank"] for r in rows] == [1, 2]
    assert rows[0]["policy"] != "zero" and rows[-1]["policy"] == "zero"
    assert rows[0]["success_rate_0.1"] >= rows[1]["success_rate_0.1"]
    assert all(r["seed"] == ev.SELECTION_SEED and r["trials"] == 3 for r in rows)
    same = ev.run_protocol(authors, "validation", trials=3, seed=ev.SELECTION_SEED, progress=False)
    assert rows[0]["success_rate_0.1"] == same["success_rate_0.1"]  # the same trials as a plain evaluate
    with pytest.raises(ValueError, match="validation or standard"):
        ev.rank_policies(["zero"], protocol="step")
    assert (
        main(["evaluate", "--rank", "zero", AUTHORS, "--protocol", "standard", "--trials", "2", "--no-progress"]) == 0
    )
    ranking = json.loads(capsys.readouterr().out)["ranking"]
    assert [r["policy"] for r in ranking][-1] == "zero" and ranking[0]["protocol"] == "standard"


def _screen_row(
    mse=(0.02, 0.01, 0.1, 0.03),
    lat=(-2.0, -2.0, -4.0, -3.0),
    sat=(2.0, 2.0, 4.0, 3.0),
    drops=0,
    tst=10.0,
    os_pct=1.0,
    ess=0.1,
    settled=1.0,
) -> dict:
    cells = [(0.5, 0.1), (0.5, 0.05), (1.0, 0.1), (1.0, 0.05)]
    return {
        "sinusoid": [
            {"alpha": a, "omega": w, "mse": m, "latency_steps": L, "saturation_pct": q, "drops": 0}
            for (a, w), m, L, q in zip(cells, mse, lat, sat)
        ],
        "step": {
            "tst_steps": tst,
            "overshoot_pct": os_pct,
            "ess_pct": ess,
            "settled_fraction": settled,
            "drops": drops,
        },
    }


def test_screen_gate_names_every_missed_limit() -> None:
    gate = ev.ScreenGate()
    ref = _screen_row(mse=(0.024, 0.011, 0.15, 0.04), lat=(-2.4, -2.4, -4.8, -4.0))
    assert ev._screen_failures(_screen_row(), ref, gate) == []
    assert ev._screen_failures(_screen_row(), None, gate) == []  # no reference: only the absolute limits
    worse = _screen_row(
        mse=(0.03, 0.01, 0.1, 0.03),
        lat=(-2.0, -3.0, -4.0, -3.0),
        sat=(2.0, 2.0, 5.01, 3.0),
        drops=1,
        tst=16.0,
        os_pct=-2.5,
        ess=1.2,
    )
    fails = ev._screen_failures(worse, ref, gate)
    assert len(fails) == 7, fails
    assert any("MSE 0.0300 >= reference 0.0240 at (0.5, 0.1)" in f for f in fails)
    assert any("|L| 3.00 >= reference 2.40 at (0.5, 0.05)" in f for f in fails)
    assert any("saturation 5.01 % > 5 % at (1, 0.1)" in f for f in fails)
    assert "1 drops" in fails and "t_st 16.0 > 15 steps" in fails
    assert "|OS| 2.50 % > 2 %" in fails and "|e_ss| 1.20 % > 1 %" in fails
    assert ev._screen_failures(_screen_row(settled=0.9), ref, gate) == ["settled 90% of step trials"]
    loose = ev.ScreenGate(
        beat_reference_mse=False,
        beat_reference_latency=False,
        saturation_max_pct=6.0,
        settle_max_steps=20.0,
        overshoot_max_pct=3.0,
        ess_max_pct=2.0,
        max_drops=1,
    )
    assert ev._screen_failures(worse, ref, loose) == []


def test_screen_policies_runs_both_protocols_on_the_screen_seeds(authors, capsys) -> None:
    res = ev.screen_policies(["zero"], reference=authors, sinusoid_trials=1, step_trials=2, progress=False)
    assert res["seed"] == ev.SCREEN_SEED and res["passed"] == []
    zero = res["candidates"][0]
    assert zero["policy"] == "zero" and not zero["passed"]
    assert any(f.startswith("MSE") for f in zero["failures"])  # zero actions do not track a sinusoid
    same = ev.step_protocol(authors, trials=2, seed=ev.SCREEN_SEED, progress=False)
    assert res["reference"]["step"]["overshoot_pct"] == pytest.approx(same.overshoot_pct["mean"])
    with pytest.raises(ValueError, match="no candidates"):
        ev.screen_policies([])
    assert (
        main(
            [
                "evaluate",
                "--screen",
                "zero",
                "--reference",
                "none",
                "--sinusoid-trials",
                "1",
                "--step-trials",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["reference"] is None and out["candidates"][0]["step"]["drops"] >= 0 and "machine" in out
    # the comparison's specs screen as themselves, on the same seeds as the wrapper run by hand
    argv = ["evaluate", "--screen", "best+err1moving0.5", "--reference", "none", "--sinusoid-trials", "1"]
    assert main([*argv, "--step-trials", "1", "--no-progress"]) == 0
    row = json.loads(capsys.readouterr().out)["candidates"][0]
    from efold_lib.evaluation.anticipation import policy_from_spec

    by_hand = ev.step_protocol(policy_from_spec("best+err1moving0.5"), trials=1, seed=ev.SCREEN_SEED, progress=False)
    assert row["policy"] == "best+err1moving0.5" and row["step"]["tst_steps"] == by_hand.tst_steps["mean"]


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["evaluate", "--screen", "zero", "--trials", "3"], "--sinusoid-trials"),
        (["evaluate", "--screen", "zero", "/no/such/policy"], "unknown policy"),
        (["evaluate", "--screen", "best+err0"], "error gain"),
        (["evaluate", "--screen", "zero", "--step-trials", "0"], "--step-trials"),
        (["evaluate", "--policy", "zero", "--reference", "zero"], "--reference goes with --screen"),
        (["evaluate", "--rank", "zero", "/no/such/policy"], "unknown policy"),
        (["evaluate", "--rank", "zero", "--protocol", "sinusoid"], "validation or standard"),
        (["evaluate", "--policy", AUTHORS, "--protocol", "bogus"], "unknown protocol"),
        (["evaluate", "--policy", "/no/such/policy.pt", "--protocol", "step"], "unknown policy"),
        (["evaluate", "--policy", "zero", "--protocol", "step", "--trials", "0"], "--trials"),
        (["evaluate", "--policy", "zero", "--protocol", "step", "--workers", "x"], "--workers"),
        (["evaluate", "--policy", "zero", "--protocol", "step", "--engine", "spark"], "--engine"),
    ],
)
def test_cli_evaluate_errors_exit_2_with_one_line(argv, fragment, capsys) -> None:
    assert main(argv) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


def test_cli_track(tmp_path: Path, capsys) -> None:
    goals = save_csv(tmp_path / "g.csv", 0.3 * np.sin(0.1 * np.arange(60)))
    out, png = tmp_path / "t.json", tmp_path / "t.png"
    assert main(["track", str(goals), "--policy", AUTHORS, "--json", str(out), "--plot", str(png)]) == 0
    data = json.loads(out.read_text())
    assert {"steps", "mse", "latency_steps", "saturation_pct", "energy_per_100_steps", "dropped"} <= set(data)
    assert data["steps"] == 60 and data["initial_angle"] == 0.0 and "goal" not in data
    assert png.stat().st_size > 1000
    assert main(["track", "--goals", str(goals), "--policy", AUTHORS, "--trace", "--initial-angle", "0.1"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert len(data["goal"]) == len(data["angle"]) == 60 and np.shape(data["actions"]) == (60, 20)
    assert data["initial_angle"] == 0.1


@pytest.mark.parametrize(
    "content, fragment",
    [
        ("goal\n0.1\nabc\n", "not a number"),
        ("goal\n0.1\nnan\n", "not finite"),
        ("", "empty"),
        ("goal\n", "no goal values"),
        (b"\xff\xfe\x00bad", "UTF-8"),
    ],
)
def test_cli_track_bad_csv_exits_2_with_one_line(tmp_path: Path, content, fragment, capsys) -> None:
    path = tmp_path / "bad.csv"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    assert main(["track", str(path), "--policy", "zero"]) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["track", "/no/such/goals.csv", "--policy", "zero"], "No such file"),
        (["track", "--policy", "zero"], "needs a goal CSV"),
        (["track", "GOOD", "--policy", "/no/such/policy.pt"], "unknown policy"),
        (["track", "GOOD", "--policy", "zero", "--initial-angle", "nan"], "--initial-angle"),
        (["track", "GOOD", "--policy", "zero", "--json", "/proc/forbidden/x.json"], "cannot write"),
    ],
)
def test_cli_track_other_errors(tmp_path: Path, argv, fragment, capsys) -> None:
    good = save_csv(tmp_path / "g.csv", np.zeros(5))
    argv = [str(good) if a == "GOOD" else a for a in argv]
    assert main(argv) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


def test_cli_tables_from_json(tmp_path: Path, capsys) -> None:
    ev.write_json(fake_results(), tmp_path / "mine.json")
    assert main(["tables", "--from-json", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "tables.md").is_file()
    (tmp_path / "broken.json").write_text("{not json")
    assert main(["tables", "--from-json", "--out", str(tmp_path)]) == 2
    assert "broken.json" in one_error_line(capsys.readouterr().err)


def test_latency_sign_convention_on_a_real_rollout(authors) -> None:
    # the measured block lags the goal: negative latency; the seconds are steps x 0.04
    row = ev.sinusoid_trial(authors, 1.0, 0.05, seed=0, steps=200)
    assert row["latency_steps"] < 0 and math.isclose(row["latency_s"], row["latency_steps"] * 0.04)
