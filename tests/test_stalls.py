"""Stalls in teleoperation sessions: the per-session fields of Table IV and their summary."""

from __future__ import annotations

import json
import math

import pytest

from efold_lib.teleop.stalls import lead_label, stall_markdown, stall_rows, write_stall_summary


def _result(tests, seed=100, auto=False, lead=0.0):
    return {
        "config": {"tests": len(tests), "seed": seed, "auto_lead": auto, "lead_s": lead, "leash": 0.0},
        "cells": {"imu/best": {"tests": tests}},
    }


def _session(mse, stalls=0, stall_s=0.0, stalled_part=0.0):
    return {"mse_operator": mse, "stalls": stalls, "stall_s": stall_s, "mse_operator_stalled": stalled_part}


def test_the_summary_counts_stalled_sessions_and_their_share_of_the_error():
    tests = [_session(0.02)] * 8 + [_session(0.40, 1, 1.7, 0.30), _session(0.10, 2, 2.5, 0.05)]
    (row,) = stall_rows(_result(tests, auto=True), "x.json")
    assert (row["sensor"], row["policy"], row["lead"], row["operators"]) == ("imu", "best", "auto", "100-109")
    assert (row["sessions"], row["stalled_sessions"], row["stalls"]) == (10, 2, 3)
    assert row["stall_s"] == pytest.approx(4.2)
    assert row["mse_operator_mean"] == pytest.approx((8 * 0.02 + 0.5) / 10)
    assert row["mse_operator_mean_unstalled"] == pytest.approx(0.02)
    assert row["squared_error_share_in_stalls"] == pytest.approx(0.35 / 0.66)
    assert row["worst_mse_operator"] == pytest.approx(0.40) and row["worst_session_stalled"]
    lo, hi = row["stalled_share_ci95"]
    assert 0.05 < lo < 0.2 < hi < 0.55  # Wilson interval around 2 of 10
    md = stall_markdown([row], "cmd")
    assert "| x.json | imu | best | auto | 100-109 | 2 / 10 |" in md and "`cmd`" in md and "53 %" in md


def test_lead_labels_and_files_without_stall_fields():
    assert lead_label({"auto_lead": True}) == "auto"
    assert lead_label({"lead_s": 0.16}) == "0.16 s" and lead_label({"lead_s": 0.0}) == "0"
    assert lead_label({"lead_s": 0.16, "leash": 1.5}) == "0.16 s, leash 1.5 rad"
    old = _result([{"mse_operator": 0.1}])
    with pytest.raises(ValueError, match="without stall fields"):
        stall_rows(old, "old.json")


def test_write_stall_summary_renders_a_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_stall_summary(tmp_path)
    (tmp_path / "a.json").write_text(json.dumps(_result([_session(0.03), _session(0.05)], lead=0.16)))
    path = write_stall_summary(tmp_path)
    text = path.read_text()
    assert path.name == "stalls.md" and "| a.json | imu | best | 0.16 s | 100-101 | 0 / 2 | 0-66 % |" in text


def test_every_table_iv_session_records_its_stalls():
    """A real (short) Table IV run: each session has the stall fields, consistent with each other."""
    from efold_lib.teleop.measure import table_iv

    res = table_iv(tests=2, seconds=4.0, sensors=("imu",), policies=("best",), seed=0, out=None)
    for t in res["cells"]["imu/best"]["tests"]:
        assert isinstance(t["stalls"], int) and t["stall_s"] >= 0.0
        assert (t["stalls"] == 0) == (t["stall_s"] == 0.0)
        assert 0.0 <= t["mse_operator_stalled"] <= t["mse_operator"] and not math.isnan(t["mse_operator"])
        assert 0.0 <= t["tilt_max_deg"] < 60.0  # the block's tilt is recorded; over 60 deg the session would stop
        assert (t["stalls"] == 0) == math.isnan(t["tilt_stall_max_deg"])
    (row,) = stall_rows(res)
    assert row["sessions"] == 2


def _run(mses, seed=100, remedy=None, extra=None):
    cfg = {"tests": len(mses), "seed": seed, "seconds": 30.0, "sensors": ["imu"], "auto_lead": True, "lead_s": 0.0}
    cfg.update(remedy or {})
    tests = [
        {**_session(m), "seed": seed + i, "dropped": False, "tipped": False, **(extra or {}).get(i, {})}
        for i, m in enumerate(mses)
    ]
    return {"config": cfg, "cells": {"imu/best": {"tests": tests}}}


def test_remedies_pair_with_the_same_operators_without_one():
    from efold_lib.teleop.stalls import remedy_markdown, remedy_rows

    ref = _run([0.02, 0.30, 0.04, 0.05], extra={3: {"dropped": True}})
    rel = _run([0.02, 0.05, 0.03, 0.05], remedy={"stall_release": 0.8}, extra={1: {"stall_releases": 2}})
    leash = _run([0.03, 0.25, 0.04, 0.06], remedy={"leash": 1.5}, extra={0: {"leashed_steps": 4}, 2: {"tipped": True}})
    other = _run([0.9, 0.9, 0.9, 0.9], seed=0, remedy={"leash": 1.5})  # other operators: no reference, skipped
    rows = remedy_rows({"ref.json": ref, "rel.json": rel, "leash.json": leash, "other.json": other})
    by = {r["source"]: r for r in rows}
    assert set(by) == {"rel.json", "leash.json"} and by["rel.json"]["reference"] == "ref.json"
    r = by["rel.json"]
    assert r["setting"] == "auto, release 0.8 rad" and r["sessions"] == 4
    assert r["mean_change"] == pytest.approx((0.0 - 0.25 - 0.01 + 0.0) / 4)
    assert (r["better"], r["worse"], r["failures"], r["failures_reference"]) == (2, 0, 0, 1)
    assert (r["acted"], r["stall_releases"]) == (1, 2)
    lo, hi = r["ci"]
    assert lo < r["mean_change"] < hi <= 0.0  # no resample can rise above no change
    assert (by["leash.json"]["acted"], by["leash.json"]["failures"]) == (1, 1)
    assert by["leash.json"]["setting"] == "auto, leash 1.5 rad"
    md = remedy_markdown(rows)
    assert "| rel.json | ref.json | imu | best | auto, release 0.8 rad | 4 | -0.0650 |" in md


def test_table_iv_with_the_stall_release_records_it(tmp_path):
    from efold_lib.cli import main
    from efold_lib.teleop.measure import table_iv, table_iv_path

    assert table_iv_path(0.0, 0.0, True, 0.8).name == "table4_telemanipulation_leadauto_release0.8.json"
    assert table_iv_path(0.0, 1.5, False, 0.8).name == "table4_telemanipulation_leash1.5_release0.8.json"
    out = tmp_path / "rel.json"
    args = ["teleop-table", "--tests", "2", "--seconds", "2", "--sensors", "imu", "--policies", "zero"]
    assert main([*args, "--auto-lead", "--stall-release", "0.8", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["stall_release"] == 0.8
    assert all(isinstance(t["stall_releases"], int) for t in res["cells"]["imu/zero"]["tests"])
    with pytest.raises(ValueError, match=r"cannot merge.*stall_release 0.8 .asked 0.0"):
        table_iv(tests=2, seconds=2.0, sensors=("imu",), policies=("zero",), out=out, merge=True, auto_lead=True)
    with pytest.raises(ValueError, match="stall_release"):
        table_iv(tests=1, seconds=1.0, sensors=("imu",), policies=("zero",), out=None, stall_release=-1.0)


def test_session_metrics_report_the_tilt_inside_stalls():
    """A goal jump of 2 rad at step 20 that the block does not follow for 40 steps, while it tips up to 30 degrees
    from step 30 on (45 degrees once it turns again): the tilt inside the stall is the largest tilt of the stalled
    steps, not of the session."""
    import numpy as np

    from efold_lib.teleop.loop import session_metrics

    goal = np.r_[np.zeros(20), np.full(60, 2.0)]
    angle = np.r_[np.zeros(60), np.linspace(0.0, 2.0, 20)]
    tilt = np.radians(np.r_[np.zeros(30), np.full(35, 30.0), np.full(15, 45.0)])
    m = session_metrics(goal, angle, np.zeros((80, 20)), goal, tilt=tilt)
    assert m["stalls"] == 1 and m["tilt_max_deg"] == pytest.approx(45.0)
    assert m["tilt_stall_max_deg"] == pytest.approx(30.0)
    # tipped (over 20 degrees) from step 30 to the end: one spell of 50 steps, and it overlaps the stall
    assert m["tipped_longest_s"] == pytest.approx(50 * 0.04) and m["tipped_stall_longest_s"] == pytest.approx(2.0)
    still = session_metrics(goal, goal, np.zeros((80, 20)), goal, tilt=tilt)
    assert still["stalls"] == 0 and math.isnan(still["tilt_stall_max_deg"])
    assert math.isnan(still["tipped_stall_longest_s"]) and still["tipped_longest_s"] == pytest.approx(2.0)
    assert "tilt_max_deg" not in session_metrics(goal, goal, np.zeros((80, 20)), goal)  # no tilt given


def test_tilt_rows_ask_whether_the_stalled_sessions_tipped_the_block(tmp_path):
    from efold_lib.teleop.stalls import tilt_rows, write_tilt_summary

    def session(seed, mse, stalls, tilt, in_stall=math.nan):
        return {**_session(mse, stalls), "seed": seed, "tilt_max_deg": tilt, "tilt_stall_max_deg": in_stall}

    tests = [session(100 + i, 0.02, 0, 2.0 + 0.1 * i) for i in range(20)] + [session(120, 0.3, 1, 40.0, 33.0)]
    res = {"config": {"tests": 21, "seed": 100}, "cells": {"imu/best": {"tests": tests}}}
    before = json.loads(json.dumps(res))
    before["cells"]["imu/best"]["tests"][3]["mse_operator"] = 0.025
    (row,) = tilt_rows(res, "t.json", before)
    assert row["stalled"] == [{"seed": 120, "tilt_in_stall_deg": 33.0}] and row["tipped_stalls"]
    assert row["unstalled_tilt_median_deg"] == pytest.approx(2.95)
    assert 3.7 < row["unstalled_tilt_p95_deg"] < 3.9 and row["max_mse_difference"] == pytest.approx(0.005)
    tests[-1]["tilt_stall_max_deg"] = 3.0  # a stall with the block flat: not a tipped-block stall
    assert not tilt_rows(res)[0]["tipped_stalls"]
    with pytest.raises(ValueError, match="tilt fields"):
        tilt_rows(_result([_session(0.1)]))
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "t.json").write_text(json.dumps(res))
    text = write_tilt_summary(tmp_path / "new", tmp_path / "none").read_text()
    assert "| t.json | imu | best | 21 | 120 (3) |" in text and "| no | nan |" in text


def test_a_live_teleop_session_takes_the_stall_release(capsys, tmp_path, monkeypatch):
    from efold_lib.cli import main

    monkeypatch.chdir(tmp_path)
    args = ["teleop", "--source", "script", "--seconds", "1", "--fast", "--stall-release", "0.8", "--json", "-"]
    assert main(args) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["steps"] == 25 and data["stall_releases"] == 0 and data["released_steps"] == 0


def test_longest_run_and_the_runs_that_overlap_a_mask():
    from efold_lib.metrics import longest_run

    m = [0, 1, 1, 0, 1, 1, 1, 0, 1]
    assert longest_run(m) == 3 and longest_run([]) == 0 and longest_run([0, 0]) == 0 and longest_run([1, 1]) == 2
    assert longest_run(m, [0, 1, 0, 0, 0, 0, 0, 0, 0]) == 2  # only the first run touches it
    assert longest_run(m, [0, 0, 0, 0, 0, 0, 0, 0, 1]) == 1  # a run at the very end
    assert longest_run(m, [0] * 9) == 0
    with pytest.raises(ValueError, match="masks of"):
        longest_run(m, [1, 0])


def test_tilt_rows_report_how_long_the_stalled_block_stayed_tipped():
    from efold_lib.teleop.stalls import tilt_markdown, tilt_rows

    def session(seed, stalls, spell, stall_spell=math.nan):
        return {
            **_session(0.05, stalls),
            "seed": seed,
            "tilt_max_deg": 30.0,
            "tilt_stall_max_deg": 30.0 if stalls else math.nan,
            "tipped_longest_s": spell,
            "tipped_stall_longest_s": stall_spell,
        }

    tests = [session(i, 0, 0.1 * (i % 5)) for i in range(20)] + [session(20, 1, 1.5, 1.2), session(21, 2, 0.9, 0.9)]
    (row,) = tilt_rows({"config": {"tests": 22, "seed": 0}, "cells": {"camera/best": {"tests": tests}}}, "k.json")
    assert [e["tipped_s"] for e in row["stalled"]] == [1.2, 0.9]
    assert row["unstalled_tipped_median_s"] == pytest.approx(0.2)
    assert row["unstalled_tipped_p95_s"] == pytest.approx(0.4)
    assert row["long_tipped_stalls"]
    assert "| k.json | camera | best | 20 (1.20), 21 (0.90) | 0.20 / 0.40 | yes |" in tilt_markdown([row])
    tests[-1]["tipped_stall_longest_s"] = 0.3  # one stall with a short spell: the reading fails
    assert not tilt_rows({"config": {"tests": 22, "seed": 0}, "cells": {"camera/best": {"tests": tests}}})[0][
        "long_tipped_stalls"
    ]
