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
    (row,) = stall_rows(res)
    assert row["sessions"] == 2
