"""Seeds: the median-seed rule that picks the paper methods' policies for Tables II-IV, shipping its choice, and the
spread across seeds."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from efold_lib import recipes
from efold_lib.cli import main
from efold_lib.env import make_env
from efold_lib.policies import load_policy
from efold_lib.staged import snapshot_run, train_recipe
from efold_lib.training.checkpoints import policy_from_checkpoint
from efold_lib.training.median_seed import median_seed, seed_finals, ship_median


def _curve(path, finals_by_epoch):
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, ["epoch", "success_01"])
        w.writeheader()
        for epoch, s in finals_by_epoch:
            w.writerow({"epoch": epoch, "success_01": s})


def test_the_median_seed_is_the_middle_final_validation_of_the_finished_seeds(tmp_path):
    # paper-sparse runs 200 epochs; seed 3 stops early, seed 9's last row has no validation (its epoch is odd)
    _curve(tmp_path / "paper-sparse-seed0.csv", [(100, 0.95), (200, 0.70)])  # final, not best, counts
    _curve(tmp_path / "paper-sparse-seed1.csv", [(200, 0.90)])
    _curve(tmp_path / "paper-sparse-seed2.csv", [(200, 0.60)])
    _curve(tmp_path / "paper-sparse-seed3.csv", [(120, 0.99)])
    _curve(tmp_path / "paper-sparse-precisionbf16-seed4.csv", [(200, 0.65)])  # a labelled variant: not a seed
    finals, unfinished, epochs = seed_finals("paper-sparse", tmp_path)
    assert finals == {0: 0.70, 1: 0.90, 2: 0.60} and unfinished == {3: 120} and epochs == 200
    choice = median_seed("paper-sparse", tmp_path)
    assert choice.seed == 0 and not choice.provisional and choice.run == "paper-sparse-seed0"
    assert choice.to_json()["final_validation"] == {"0": 0.7, "1": 0.9, "2": 0.6}
    _curve(tmp_path / "paper-sparse-seed5.csv", [(200, 0.80)])  # four seeds: the lower middle one
    assert median_seed("paper-sparse", tmp_path).seed == 0
    _curve(tmp_path / "paper-sparse-seed6.csv", [(200, 0.70)])  # a tie: the lower seed ranks first
    assert median_seed("paper-sparse", tmp_path).seed == 6  # ranked 2(.6) 0(.7) 6(.7) 5(.8) 1(.9)


def test_fewer_than_three_finished_seeds_need_consent_and_are_provisional(tmp_path):
    _curve(tmp_path / "paper-dense-seed0.csv", [(200, 0.24)])
    _curve(tmp_path / "paper-dense-seed1.csv", [(150, 0.30)])
    with pytest.raises(ValueError, match="1 of the 3 seeds of paper-dense have finished"):
        median_seed("paper-dense", tmp_path)
    choice = median_seed("paper-dense", tmp_path, allow_fewer=True)
    assert choice.seed == 0 and choice.provisional and choice.to_json()["unfinished_seeds"] == {"1": 150}
    with pytest.raises(ValueError, match="no seed of paper-dense"):
        median_seed("paper-dense", tmp_path / "empty")


def test_the_shipped_median_is_the_runs_last_epoch_actor_from_its_checkpoint(tmp_path, tiny_recipe_settings):
    base = recipes.load_recipe("paper-sparse")
    tiny = dict(tiny_recipe_settings, epochs=2)
    rec = recipes.Recipe("tiny-sparse", "a 2-epoch paper-sparse", {**base.settings, **tiny})
    runs, ckpt, training, policies = (tmp_path / d for d in ("runs", "ckpt", "training", "policies"))
    train_recipe(rec, 0, runs_root=runs, progress=False, checkpoints=ckpt)
    snapshot_run("tiny-sparse-seed0", runs, ckpt, training)
    dest, choice = ship_median(rec, "tiny", training, ckpt, policies, allow_fewer=True)
    assert choice.seed == 0 and choice.provisional
    shipped, latest = load_policy(dest), load_policy(runs / "tiny-sparse-seed0" / "policy")
    env = make_env("sparse")
    for s in range(3):
        obs, _ = env.reset(seed=s)
        np.testing.assert_array_equal(shipped.act(obs), latest.act(obs))  # bit for bit: the same weights
    meta = json.loads((dest / "policy.json").read_text())["metadata"]
    assert meta["run"] == "tiny-sparse-seed0" and meta["epoch"] == 2 and meta["recipe"] == "tiny-sparse"
    assert meta["selection"]["provisional"] is True and meta["selection"]["final_validation"].keys() == {"0"}
    assert meta["command"] == "python -m efold_lib train --recipe tiny-sparse --seed 0"
    assert meta["ship_command"] == "python -m efold_lib ship-median --recipe tiny-sparse --name tiny --allow-fewer"
    policy, state = policy_from_checkpoint(ckpt / "tiny-sparse-seed0" / "checkpoint.pt")
    assert state["epoch"] == 2
    with pytest.raises(ValueError, match="policy name"):
        ship_median(rec, "../elsewhere", training, ckpt, policies, allow_fewer=True)


@pytest.mark.parametrize(
    "argv",
    [
        ["ship-median", "--recipe", "no-such-recipe"],
        ["ship-median", "--recipe", "paper-sparse", "--name", "a/b", "--allow-fewer"],
        ["ship-median"],
    ],
)
def test_ship_median_cli_bad_input_exits_2_with_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err


def test_a_policys_origin_line_names_its_run_epoch_and_a_provisional_median(tmp_path, monkeypatch):
    import efold_lib.policies as policies
    from efold_lib.policies import MLPActor, NormalizedMLPPolicy, policy_origin, save_policy

    rng = np.random.default_rng(0)
    pol = NormalizedMLPPolicy(
        MLPActor(68, 20, hidden=(8,)), rng.standard_normal(61), np.ones(61), np.zeros(7), np.ones(7)
    )
    sel = {"final_validation": {"0": 0.85}, "provisional": True, "min_seeds": 3}
    save_policy(pol, tmp_path / "median", {"run": "paper-sparse-seed0", "epoch": 200, "selection": sel})
    save_policy(
        pol, tmp_path / "final", {"run": "paper-sparse-seed1", "epoch": 200, "selection": {**sel, "provisional": False}}
    )
    picked = {"ranking": [{"rank": 1}, {"rank": 2}], "reference": "efold-authors", "passed": ["a"]}
    picked["candidates"] = ["a", "b", "c"]
    save_policy(pol, tmp_path / "picked", {"run": "efold-best-seed2", "epoch": 308, "selection": picked})
    save_policy(pol, tmp_path / "bare", {"name": "bare"})
    monkeypatch.setattr(policies, "POLICIES_DIR", tmp_path)
    assert policy_origin("median") == (
        "paper-sparse-seed0 at epoch 200, the median of 1 finished seed(s) by final validation (provisional: 3 needed)"
    )
    assert policy_origin("final").endswith("by final validation")
    # a run's selection rule (screen, then ranking) is not a median choice
    assert policy_origin("picked") == (
        "efold-best-seed2 at epoch 308, rank 1 of 2 on the selection trials after the screen against efold-authors "
        "(1 of 3 candidates passed it)"
    )
    assert policy_origin("bare") == "" and policy_origin("absent") == ""


def test_the_seed_spread_reports_mean_and_range_never_one_seed():
    from efold_lib.evaluation.reporting import seed_spread, seed_spread_markdown

    def res(val, std, mses):
        conds = [{"alpha": a, "omega": w, "mse": {"mean": m}} for (a, w), m in zip([(0.5, 0.1), (1, 0.05)], mses)]
        return {
            "protocols": {
                "validation": {"success_rate_0.1": val},
                "standard": {"success_rate_0.1": std},
                "sinusoid": {"conditions": conds},
            }
        }

    results = {"best": res(0.93, 0.94, [0.015, 0.018]), "best-seed2": res(0.87, 0.90, [0.021, 0.030])}
    results["best-seed3"] = res(0.90, 0.92, [0.018, 0.024])
    spread = seed_spread(results)
    assert spread["validation success@0.1"] == pytest.approx({"mean": 0.9, "min": 0.87, "max": 0.93, "seeds": 3})
    assert spread["Table II MSE (1, 0.05)"] == pytest.approx({"mean": 0.024, "min": 0.018, "max": 0.030, "seeds": 3})
    md = seed_spread_markdown(results)
    assert (
        "Across 3 seeds (best, best-seed2, best-seed3)" in md
        and "| standard success@0.1 | 0.92 | 0.90 | 0.94 | 3 |" in md
    )
    with pytest.raises(ValueError, match="at least two"):
        seed_spread({"best": results["best"]})


def test_the_readmes_seed_spread_is_the_committed_results_spread():
    """The README's `best` across seeds paragraph quotes the spread of the committed per-seed results, every
    shipped `best-seed<S>` included."""
    from efold_lib.evaluation.reporting import load_results, seed_spread
    from efold_lib.paths import POLICIES_DIR, REPO_DIR

    names = ["best"] + sorted(p.name for p in POLICIES_DIR.iterdir() if p.name.startswith("best-seed"))
    results = load_results(policies=names)
    assert list(results) == names and len(names) >= 5
    spread = seed_spread(results)
    readme = (REPO_DIR / "README.md").read_text(encoding="utf-8")
    para = readme[readme.index("**`best` across seeds**") :].split("\n\n")[0].replace("\n", " ")
    v, s = spread["validation success@0.1"], spread["standard success@0.1"]
    assert f"validation {v['mean']:.2f} ({v['min']:.2f}-{v['max']:.2f})" in para
    assert f"standard success {s['mean']:.2f} ({s['min']:.2f}-{s['max']:.2f})" in para
    for cell in ("(0.5, 0.1)", "(0.5, 0.05)", "(1, 0.1)", "(1, 0.05)"):
        m = spread[f"Table II MSE {cell}"]
        assert f"{m['mean']:.4f} ({m['min']:.4f}-{m['max']:.4f})" in para, cell
