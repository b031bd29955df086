"""Tests of efold_lib.bench: the measurements run and report finite numbers; a 60-second real-time soak.

No timing thresholds here (these machines are noisy): the bench's numbers go to the README, the tests check
that every measurement runs, returns the documented keys with finite values, and that memory stays bounded.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from efold_lib import bench
from efold_lib.paths import DATA_DIR as DATA


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_quick_bench_subset_in_fresh_processes(tmp_path):
    res = bench.run_bench(quick=True, only=["physics", "env_step", "reward", "policy", "teleop_camera"])
    r = res["results"]
    assert all("error" not in v for v in r.values()), r
    for name in ("physics", "env_step"):
        assert _finite(r[name]["steps_per_s"]) and r[name]["steps_per_s"] > 0
        assert _finite(r[name]["peak_rss_mb"]) and r[name]["peak_rss_mb"] > 10
    assert _finite(res["ratios"]["env_step_vs_physics"])
    assert r["reward"]["speedup"] > 0
    p = r["policy"]["efold-authors"]
    assert _finite(p["numpy_us"]) and _finite(p["torch_us"]) and p["max_abs_diff"] < 1e-4  # same actions both ways
    t = r["teleop_camera"]
    assert t["steps"] >= 25 and _finite(t["compute_ms_p99"]) and t["compute_ms_p50"] <= t["compute_ms_p99"]
    md = bench.bench_markdown(res)
    assert "| physics |" in md and "| teleop_camera |" in md


def test_bench_training_measurement_reports_throughput():
    out = bench.run_measurement("train_ddpg", 0.5)
    assert out["env_steps"] >= 200 and out["env_steps_per_s"] > 0
    assert out["gradient_steps_per_env_step"] == pytest.approx(0.2, rel=0.05)  # 40 per 2 x 100-step episodes
    assert out["core_s_per_10k_steps"] > 0
    assert out["learner"] == "eager-fp32"  # the eager path before the speed work


def test_bench_bf16_row_names_the_learner_that_ran():
    # on a CPU without bf16 units the bf16 row runs in fp32: the row must say so, not pass it off as bf16
    from efold_lib.learner import cpu_bf16_units

    out = bench.run_measurement("train_ddpg_compiled_bf16", 0.5)
    assert out["learner"].endswith("-bf16" if cpu_bf16_units() else "-fp32"), out["learner"]
    results = {"train_ddpg_compiled_bf16": out}
    res = {"results": results, "ratios": bench.ratios(results), "machine": {}, "created": "", "quick": True}
    assert f"learner {out['learner']}" in bench.bench_markdown(res)


def test_bench_collector_measurement_counts_the_workers_core_seconds():
    # the rollouts run in the collector's process: its CPU must be in the row, or the row would undercount
    out = bench.run_measurement("train_ddpg_collector", 0.5)
    assert out["env_steps"] >= 200 and out["gradient_steps_per_env_step"] == pytest.approx(0.2, rel=0.05)
    # the worker stepped the env: 10,000 env steps cost at least their physics (~6 core-s at 0.6 ms per step here)
    assert out["collector_core_s_per_10k_steps"] > 3.0
    assert out["core_s_per_10k_steps"] > out["collector_core_s_per_10k_steps"]
    assert 0.0 <= out["learner_wait_s"] < out["seconds"] and 0.0 <= out["collector_idle_s"] < out["seconds"]


def test_bench_her_sample_compares_the_same_batches_on_a_full_buffer():
    out = bench.run_measurement("her_sample", 0.5)
    assert out["same"] is True  # the cached sampler's batches are SB3's, from the same random state
    assert out["sb3_us"] > 0 and out["cached_us"] > 0
    shipped = json.loads((DATA / "results" / "bench.json").read_text())  # a whole bench, with this row added
    shipped["results"]["her_sample"] = out
    md = bench.bench_markdown(shipped)
    assert "| her_sample |" in md and "the same batches" in md


def _tiny_profile_config(cycles: int):
    """The paper's recipe on a tiny budget: ``cycles`` cycles, as many validation trials, the eager learner."""
    from efold_lib.train import TrainConfig

    return TrainConfig(
        reward="sparse",
        cycles_per_epoch=cycles,
        val_trials=cycles,
        val_standard_episodes=cycles,
        compile=False,
        learning_starts=200,
        buffer_size=5_000,
    )


def test_epoch_profile_can_time_sb3s_own_her_sampler(monkeypatch):
    from stable_baselines3 import HerReplayBuffer

    from efold_lib.profiling import profile_epoch

    calls = []
    real = HerReplayBuffer.sample
    monkeypatch.setattr(HerReplayBuffer, "sample", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    prof = profile_epoch(_tiny_profile_config(1), validate=False, sb3_her=True)
    assert prof["parts"]["her_sample"]["calls"] == 40 and len(calls) >= 40  # SB3's sample ran for every batch


def test_unknown_measurement_is_refused():
    with pytest.raises(ValueError, match="unknown measurement"):
        bench.run_bench(only=["warp"])


def test_soak_60_seconds_real_time_memory_bounded():
    res = bench.soak(60.0, source="camera", realtime=True, sample_s=5.0, max_records=500)
    assert res["steps"] == 1500 and res["drops"] == 0 and len(res["samples"]) == 12
    assert res["rss_growth_after_window_mb"] is not None  # the 500-record window filled up after 20 s
    # stated bound: less than 20 MB of growth after the first sample (a leak of one camera frame per step,
    # 240 x 240 x 3 bytes, would be 2.4 GB)
    assert res["rss_growth_mb"] < 20.0, res["samples"]
    assert all(_finite(s["p50"]) for s in res["samples"]) and _finite(res["p50_drift"])


def test_cli_bench_only_and_soak_fast(tmp_path):
    out = tmp_path / "b.json"
    r = subprocess.run(
        [sys.executable, "-m", "efold_lib", "bench", "--quick", "--only", "physics", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["results"]["physics"]["steps_per_s"] > 0
    r = subprocess.run(
        [sys.executable, "-m", "efold_lib", "soak", "--seconds", "2", "--fast", "--sample", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert line["steps"] == 50 and line["dropped"] is False


class _Dropper:
    def act(self, obs):
        import numpy as np

        return -np.ones(20)


def test_soak_counts_a_drop_resets_and_goes_on():
    res = bench.soak(12.0, source="script", policy=_Dropper(), realtime=False, sample_s=1.0, max_records=None)
    assert res["drops"] >= 2 and res["dropped"]  # the dropper tips the block off in about 3 s, every time
    assert res["steps"] < 300 + 1 and len(res["samples"]) == 12
    stop = bench.soak(12.0, source="script", policy=_Dropper(), realtime=False, sample_s=1.0, reset_on_drop=False)
    assert stop["drops"] == 0 and stop["dropped"] and stop["steps"] < 150 and "drop" in stop["stopped_reason"]


def test_epoch_profile_accounts_for_the_whole_epoch():
    from efold_lib.profiling import PARTS, profile_epoch, profile_markdown

    prof = profile_epoch(_tiny_profile_config(2))
    parts = prof["parts"]
    assert prof["env_steps"] == 2 * 2 * 100 and prof["gradient_steps"] == 2 * 40
    assert parts["env_step"]["calls"] == 400 and parts["her_sample"]["calls"] == 80
    assert parts["target_update"]["calls"] == 2 * 2  # critic and actor, once per cycle
    assert all(parts[p]["s"] > 0 for p in PARTS if p != "rollout_other")
    assert sum(parts[p]["s"] for p in PARTS) == pytest.approx(prof["epoch_s"], rel=1e-6)
    assert sum(parts[p]["pct"] for p in PARTS) == pytest.approx(100.0)
    assert prof["learner"] == "eager-fp32"
    table = profile_markdown({"eager": prof})
    assert all(f"| {p} |" in table for p in PARTS)


def test_the_learner_budget_is_what_the_target_leaves_for_the_gradient_steps():
    from efold_lib.profiling import learner_budget

    base = {"epoch_cpu_s": 100.0}
    fast = {"epoch_cpu_s": 80.0, "gradient_steps": 2000, "parts": {"gradient_steps": {"s": 31.0, "cpu_s": 30.0}}}
    b = learner_budget(base, fast, target=0.6)
    assert b["ratio"] == pytest.approx(0.8) and b["floor_ratio"] == pytest.approx(0.5)
    assert b["budget_s"] == pytest.approx(10.0) and b["budget_ms_per_step"] == pytest.approx(5.0)
    assert b["gradient_ms_per_step"] == pytest.approx(15.0)
    none_left = learner_budget(base, fast, target=0.4)  # the rest alone costs more than 0.4 x base
    assert none_left["budget_s"] == pytest.approx(-10.0) and none_left["budget_ms_per_step"] == 0.0
    with pytest.raises(ValueError, match="target"):
        learner_budget(base, fast, target=float("nan"))


def test_the_recipe_epoch_pays_the_validation_once_per_eval_every_epochs():
    from efold_lib import recipes
    from efold_lib.bench import RECIPE_EVAL_EVERY, ratios, recipe_epoch_cpu_s

    def prof(train: float, val: float) -> dict:
        parts = {"validation": {"cpu_s": val}, "checkpoint": {"cpu_s": 1.0}}
        return {
            "train_s": train,
            "train_cpu_s": train,
            "epoch_cpu_s": train + val + 1.0,
            "env_steps": 10_000,
            "parts": parts,
        }

    eager, fast = prof(30.0, 12.0), prof(17.0, 12.0)
    assert recipe_epoch_cpu_s(eager) == pytest.approx(30.0 + 6.0 + 1.0)
    assert recipe_epoch_cpu_s(eager, eval_every=1) == pytest.approx(eager["epoch_cpu_s"])
    r = ratios({"train_profile_eager": eager, "train_profile_compiled_bf16": fast, "env_step": {"steps_per_s": 1.0}})
    assert r["profile_compiled_bf16_epoch_core_s_vs_eager"] == pytest.approx(30.0 / 43.0)
    assert r["profile_compiled_bf16_recipe_epoch_core_s_vs_eager"] == pytest.approx(24.0 / 37.0)
    with pytest.raises(ValueError, match="eval_every"):
        recipe_epoch_cpu_s(eager, eval_every=0)
    # the constant is what every recipe file states
    assert {recipes.load_recipe(n).settings["eval_every"] for n in recipes.available()} == {RECIPE_EVAL_EVERY}
