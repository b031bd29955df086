"""The selection rule in one command: a run's kept epochs and last epoch, screened, shortlisted, ranked, shipped."""

from __future__ import annotations

import json

import numpy as np
import pytest

from efold_lib import recipes
from efold_lib.cli import main
from efold_lib.env import make_env
from efold_lib.evaluation.selection import shortlist
from efold_lib.policies import load_policy
from efold_lib.staged import snapshot_run, train_recipe
from efold_lib.training.checkpoints import policy_from_checkpoint
from efold_lib.training.select_run import RULE, ship_selected


def test_ship_selected_screens_the_snapshot_ranks_the_shortlist_and_ships_rank_1(tmp_path, tiny_recipe_settings):
    base = recipes.load_recipe("paper-sparse")
    tiny = dict(tiny_recipe_settings, epochs=3, keep_top=2)
    rec = recipes.Recipe("tiny-sparse", "a 3-epoch paper-sparse", {**base.settings, **tiny})
    runs, ckpt, training, policies, results = (tmp_path / d for d in ("runs", "ckpt", "training", "pol", "res"))
    train_recipe(rec, 0, runs_root=runs, progress=False, checkpoints=ckpt)
    snap = snapshot_run("tiny-sparse-seed0", runs, ckpt, training)
    kept = sorted(p.name for p in (snap / "top").glob("epoch_*"))
    assert len(kept) == 2

    dest, sel = ship_selected(
        "tiny-sparse-seed0",
        "tiny-pick",
        reference=None,
        checkpoints=ckpt,
        policies=policies,
        results=results,
        trials=2,
        sinusoid_trials=1,
        step_trials=2,
    )
    # the candidates: both kept epochs, and the checkpoint's epoch 3 unless it is one of them
    last_kept = "epoch_0003" in kept
    assert len(sel.candidates) == 2 + (not last_kept)
    assert [c for c in sel.candidates if "top" in c] == [str(snap / "top" / k) for k in kept]
    assert last_kept or sel.candidates[-1].endswith("checkpoint.pt (epoch 3)")
    # the shortlist is the screen's (all of them here: fewer than 4), the pick the ranking's first
    screen = json.loads((results / "screen_tiny-pick.json").read_text())
    assert sel.shortlist == shortlist(screen, 4) and sorted(sel.shortlist) == sorted(sel.candidates)
    ranking = json.loads((results / "rank_tiny-pick.json").read_text())["ranking"]
    assert [r["policy"] for r in ranking] == [r["policy"] for r in sel.ranking] and ranking[0]["rank"] == 1
    keys = [(r["success_rate_0.1"], r["success_rate_0.05"], -r["drops"]) for r in ranking]
    assert keys == sorted(keys, reverse=True)
    # the shipped files are the pick's weights, bit for bit
    pick_epoch = sel.pick_epoch
    assert pick_epoch in (1, 2, 3)
    source = snap / "top" / f"epoch_{pick_epoch:04d}"
    shipped = load_policy(dest)
    reference = load_policy(source) if source.exists() else policy_from_checkpoint(snap / "checkpoint.pt")[0]
    env = make_env("sparse")
    for s in range(3):
        obs, _ = env.reset(seed=s)
        np.testing.assert_array_equal(shipped.act(obs), reference.act(obs))
    env.close()
    meta = json.loads((dest / "policy.json").read_text())["metadata"]
    assert meta["epoch"] == pick_epoch and meta["run"] == "tiny-sparse-seed0" and meta["name"] == "tiny-pick"
    assert meta["selection"]["rule"] == RULE and meta["selection"]["pick"] == sel.pick
    assert meta["command"] == "python -m efold_lib train --recipe tiny-sparse --seed 0"
    src = f"top/epoch_{pick_epoch:04d}" if source.exists() else "checkpoint.pt"
    assert meta["checkpoint"].startswith(f"data/checkpoints/tiny-sparse-seed0/{src} (the policy exported at epoch")
    assert meta["ship_command"] == (
        "python -m efold_lib ship-selected --run tiny-sparse-seed0 --name tiny-pick --reference none "
        "--trials 2 --sinusoid-trials 1 --step-trials 2"
    )
    with pytest.raises(ValueError, match="policy name"):
        ship_selected("tiny-sparse-seed0", "../x", checkpoints=ckpt, policies=policies, results=results)
    with pytest.raises(FileNotFoundError, match="snapshot"):
        ship_selected("no-such-run", "x", checkpoints=ckpt, policies=policies, results=results)


@pytest.mark.parametrize(
    "argv",
    [
        ["ship-selected", "--run", "no-such-run-seed0", "--name", "x"],
        ["ship-selected", "--run", "../etc", "--name", "x"],
        ["ship-selected", "--run", "paper-sparse-seed0", "--name", "x", "--trials", "0"],
        ["ship-selected", "--name", "x"],
    ],
)
def test_ship_selected_cli_bad_input_exits_2_with_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
