"""Recipes as files, the training CLI generated from TrainConfig, one naming scheme, and staged recipe runs."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from efold_lib import recipes
from efold_lib.staged import seed_from_data, snapshot_run, train_recipe
from efold_lib.train import TrainConfig, curve_file_name, curve_name, run_name
from efold_lib.train_cli import SPECIAL, field_docs


def test_every_recipe_states_every_setting_with_a_comment():
    names = recipes.available()
    assert {"paper-sparse", "paper-dense", "efold-best"} <= set(names)
    settable = {f.name for f in dataclasses.fields(TrainConfig)} - set(recipes.NOT_IN_RECIPES)
    for name in names:
        r = recipes.load_recipe(name)
        assert set(r.settings) == settable, name
        text = r.path.read_text()
        for key in r.settings:
            line = next(ln for ln in text.splitlines() if ln.startswith(f"{key} ="))
            assert "#" in line and len(line.split("#", 1)[1].strip()) > 10, (name, key)


def test_the_paper_recipes_are_the_papers_method_at_200_epochs():
    for name, reward in (("paper-sparse", "sparse"), ("paper-dense", "dense")):
        c = recipes.config(recipes.load_recipe(name), seed=3)
        assert (c.reward, c.epochs, c.algo, c.human_goals, c.human_fraction, c.her_k) == (
            reward,
            200,
            "ddpg",
            True,
            1.0,
            4,
        )
        assert (c.learning_rate, c.batch_size, c.gamma, c.polyak, c.action_l2, c.drop_fails) == (
            1e-3,
            256,
            0.98,
            0.95,
            1.0,
            False,
        )
        assert (c.val_trials, c.seed, c.recipe) == (50, 3, name)


def test_efold_best_schedules_its_settings_by_epoch_like_the_shipped_lineage():
    r = recipes.load_recipe("efold-best")
    at = {e: recipes.config(r, 1, e) for e in (1, 62, 63, 160, 161, 192, 193, 234, 235, 273, 274, 336)}
    assert [at[e].drop_fails for e in (62, 63)] == [False, True]
    assert [(at[e].human_goals, at[e].human_fraction, at[e].sparse_threshold) for e in (160, 161)] == [
        (False, 1.0, 0.1),
        (True, 0.5, 0.05),
    ]
    assert [at[e].learning_rate for e in (1, 192, 193, 234, 235, 336)] == [1e-3, 1e-3, 3e-4, 3e-4, 1e-4, 1e-4]
    assert [at[e].action_l2 for e in (273, 274)] == [1.0, 1.5]
    assert r.boundaries() == [62, 160, 192, 234, 273, 336]
    # the shipped best's sidecar: its settings at its epoch are the recipe's
    side = json.loads((recipes.RECIPES_DIR.parents[1] / "data/policies/best/policy.json").read_text())
    shipped = (side.get("metadata") or side)["config"]
    for k in ("learning_rate", "action_l2", "sparse_threshold", "human_fraction", "drop_fails", "goal_stats"):
        assert getattr(at[336], k) == shipped[k], k


def test_a_broken_recipe_is_refused_with_the_reason(tmp_path):
    good = (recipes.RECIPES_DIR / "paper-sparse.toml").read_text()
    cases = {
        "unknown": good.replace("[settings]", "[settings]\nlearnin_rate = 1.0"),
        "left out": good.replace("gamma = 0.98", ""),
        "TOML": good + "\n[[[",
        "from_epoch": good + "\n[[stage]]\nlearning_rate = 1e-4\n",
        "names": good + "\n[[stage]]\nfrom_epoch = 5\nseed = 3\n",
        "must be": good.replace("gamma = 0.98", "gamma = -1.0"),
    }
    for word, text in cases.items():
        p = tmp_path / f"r-{word.replace(' ', '')}.toml"
        p.write_text(text)
        with pytest.raises(recipes.RecipeError if word != "must be" else ValueError, match=word):
            recipes.load_recipe(p)
    with pytest.raises(recipes.RecipeError, match="available"):
        recipes.load_recipe("no-such-recipe")


def test_one_name_for_folder_curve_and_checkpoint():
    r = recipes.load_recipe("paper-sparse")
    assert run_name(recipes.config(r, 2)) == "paper-sparse-seed2"
    c = recipes.config(r, 0, overrides={"precision": "bf16", "epochs": 36, "threads": 2})
    assert run_name(c) == "paper-sparse-precisionbf16-seed0"  # epochs and threads do not change what it learns
    assert c.overrides == {"precision": "bf16", "epochs": 36, "threads": 2} and c.epochs == 36
    assert curve_file_name(c) == run_name(c) == run_name(c.to_json())
    old = TrainConfig(reward="sparse", seed=1, compile=False).to_json()
    old.pop("recipe")
    assert run_name(old) == "ddpg-sparse-seed1" and curve_file_name(old) == curve_name(old)


def test_the_train_flags_are_generated_from_every_config_field(capsys):
    from efold_lib.cli import build_parser

    docs = field_docs()
    fields = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in SPECIAL]
    assert set(fields) <= set(docs)
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    train = sub.choices["train"]
    flags = {a.dest: a for a in train._actions}
    for name in fields:
        assert name in flags, name
        assert docs[name][:40] in " ".join(flags[name].help.split()), name


def test_cli_recipe_errors_exit_2_with_one_line(capsys, tmp_path):
    from efold_lib.cli import main

    assert main(["train", "--list-recipes"]) == 0
    out = capsys.readouterr().out
    assert "paper-sparse: 200 epochs" in out and "efold-best: 336 epochs" in out
    for argv in (
        ["--recipe", "nope"],
        ["--recipe", "paper-sparse", "--action-l2", "-1"],
        ["--recipe", "paper-sparse", "--reward", "dense"],
        ["--recipe", "paper-sparse", "--precision", "fp8"],
        ["--recipe", "paper-sparse", "--compile", "maybe"],
        ["--snapshot", "--out", str(tmp_path)],
    ):
        assert main(["train", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, (argv, err)


def test_a_recipe_runs_through_its_stages_and_resumes_from_data(tmp_path, capsys, tiny_recipe_settings):
    base = recipes.load_recipe("efold-best")
    r = recipes.Recipe(
        base.name,
        base.description,
        base.settings,
        (recipes.Stage(2, {"drop_fails": True}), recipes.Stage(3, {"learning_rate": 1e-4})),
    )
    ov = dict(tiny_recipe_settings, epochs=3)
    res = train_recipe(r, 4, ov, runs_root=tmp_path / "runs", progress=False, checkpoints=tmp_path / "ckpt")
    name = run_name(recipes.config(r, 4, 1, ov))
    assert res.epochs == 3 and name.startswith("efold-best-") and name.endswith("-seed4")
    out = capsys.readouterr().out
    assert "drop_fails False -> True" in out and "learning_rate 0.001 -> 0.0001" in out
    assert out.count("transitions restored") == 2  # the buffer goes on across the stages
    saved = json.loads((tmp_path / "runs" / name / "config.json").read_text())
    assert (saved["drop_fails"], saved["learning_rate"], saved["recipe"]) == (True, 1e-4, "efold-best")
    dest = snapshot_run(name, tmp_path / "runs", tmp_path / "ckpt", tmp_path / "training")
    assert (dest / "checkpoint.pt").exists() and (tmp_path / "training" / f"{name}.csv").exists()
    assert seed_from_data(tmp_path / "fresh" / name, name, tmp_path / "ckpt")
    assert not seed_from_data(tmp_path / "fresh" / name, name, tmp_path / "ckpt")  # never over a checkpoint
    ov["epochs"] = 4
    res = train_recipe(r, 4, ov, runs_root=tmp_path / "fresh", progress=False, checkpoints=tmp_path / "ckpt")
    assert res.epochs == 4
    assert "replay buffer: empty" in capsys.readouterr().out  # from the repository alone: no buffer there
    # an override that changes learning names a new run: it says so where the recipe's own run of the seed exists
    from efold_lib.training.names import OPERATIONAL

    base = run_name(recipes.config(r, 4, 1, None))
    (tmp_path / "ckpt" / base).mkdir()
    shutil.copy2(dest / "checkpoint.pt", tmp_path / "ckpt" / base / "checkpoint.pt")  # the recipe's run, epoch 3
    ov2 = dict(ov, epochs=1, action_l2=1.25)
    train_recipe(r, 4, ov2, runs_root=tmp_path / "other", progress=False, checkpoints=tmp_path / "ckpt")
    out = capsys.readouterr().out
    changed = ", ".join(sorted(k for k in ov2 if k not in OPERATIONAL))
    assert "action_l2" in changed and "epochs" not in changed
    assert f"starts at epoch 1: {changed} change what a run learns" in out, out
    assert f"does not go on with {base} (epoch 3 in" in out, out
    train_recipe(r, 4, ov2, runs_root=tmp_path / "other", progress=False, checkpoints=tmp_path / "ckpt")
    assert "starts at epoch 1" not in capsys.readouterr().out  # going on with its own run: no note


def test_a_recipe_trained_twice_with_one_seed_gives_the_same_weights(tmp_path, tiny_recipe_settings):
    """The sidecar's one command regenerates a policy: the same recipe and seed on the same machine give the same
    weights byte for byte, and another seed does not."""
    ov = dict(tiny_recipe_settings, epochs=2)
    files = {}
    for tag, seed in (("a", 5), ("b", 5), ("c", 6)):
        res = train_recipe("paper-sparse", seed, ov, runs_root=tmp_path / tag, progress=False, checkpoints=tmp_path)
        files[tag] = (res.run_dir / "policy" / "policy.safetensors").read_bytes()
    assert files["a"] == files["b"] and files["a"] != files["c"]


def test_a_sidecar_names_its_recipe_commit_checkpoint_and_command():
    from efold_lib.training.loop import regenerate_command, sidecar_meta

    c = recipes.config(recipes.load_recipe("paper-dense"), 2, overrides={"precision": "bf16"})
    state = {"epoch": 4, "env_steps": 40_000, "gradient_steps": 7_800, "wall_clock_s": 360.0, "stages": 1}
    meta = sidecar_meta(c, state, {"success_01": 0.2, "learner": "compiled-bf16"})
    assert meta["recipe"] == "paper-dense" and meta["run"] == "paper-dense-precisionbf16-seed2"
    assert meta["command"] == "python -m efold_lib train --recipe paper-dense --seed 2 --precision bf16"
    assert meta["checkpoint"].startswith("data/checkpoints/paper-dense-precisionbf16-seed2/checkpoint.pt")
    assert len(meta["git_commit"].split("+")[0]) == 40 and meta["config"]["overrides"] == {"precision": "bf16"}
    old = TrainConfig(reward="sparse", seed=1, learning_rate=1e-4, drop_fails=False)
    assert regenerate_command(old) == (
        "python -m efold_lib train --reward sparse --seed 1 --out runs --drop-fails off --learning-rate 0.0001"
    )


def test_the_papers_fig5_levels_are_read_from_its_tables_file(tmp_path):
    import json as _json

    from efold_lib.paper import load_paper_tables
    from efold_lib.paths import PAPER_TABLES_JSON

    if PAPER_TABLES_JSON.exists():
        want = _json.loads(PAPER_TABLES_JSON.read_text())["training_success_final"]
        assert load_paper_tables().training_final == {k.lower(): float(v) for k, v in want.items()}
    missing = load_paper_tables(tmp_path / "absent.json")
    assert missing.training_final == {} and "not in this checkout" in missing.missing


def test_every_shipped_policy_says_how_to_regenerate_it():
    """Each trained policy in data/policies/ names the command that trains its run and the one that picks its epoch,
    and names a recipe that exists; a policy that no command recreates (an old hand-forked lineage) says so."""
    from efold_lib.paths import POLICIES_DIR

    sidecars = sorted(POLICIES_DIR.glob("*/policy.json"))
    assert len(sidecars) >= 10  # the shipped set, not an empty folder
    for path in sidecars:
        meta = json.loads(path.read_text())["metadata"]
        if "regenerate" in meta:
            assert meta["regenerate"].startswith("no single command") and "--recipe efold-best" in meta["regenerate"]
            assert "command" not in meta
            continue
        train, pick = meta["command"].split(), (meta.get("ship_command") or meta.get("average_command") or "").split()
        assert train[:4] == ["python", "-m", "efold_lib", "train"], path
        assert pick[:3] == ["python", "-m", "efold_lib"] and pick[3] in ("ship-selected", "ship-median", "average"), (
            path
        )
        recipe = train[train.index("--recipe") + 1]
        assert recipe == meta["recipe"] and recipes.load_recipe(recipe).name == recipe, path


def test_efold_best_jumps_is_bests_last_stage_plus_jumping_held_goals():
    """The jump A/B's recipe is the parent run's own settings (its committed config) except the fine-tune's length,
    the parent it starts from and jump_fraction, so `--jump-fraction 0` is the same fine-tune without jumps."""
    from efold_lib.staged import CHECKPOINTS_DIR

    rec = recipes.load_recipe("efold-best-jumps")
    cfg = dataclasses.asdict(recipes.config(rec, 1, 1, None))
    parent = json.loads((CHECKPOINTS_DIR / cfg["init_from"] / "config.json").read_text())
    newer = {"jump_fraction", "init_from", "recipe", "overrides"}  # fields the parent's config predates or differs in
    differ = {
        k
        for k, v in cfg.items()
        if k in parent and k not in newer and (list(v) if isinstance(v, tuple) else v) != parent[k]
    }
    assert differ == {"epochs"} and cfg["epochs"] == 16 and cfg["jump_fraction"] == 0.5
    defaults = TrainConfig()
    for k in set(cfg) - set(parent) - newer:  # settings added after the parent ran are at their defaults
        assert cfg[k] == getattr(defaults, k) or k in ("precision", "compile", "collector", "async_validation"), k
    control = recipes.config(rec, 1, 1, {"jump_fraction": 0.0})
    assert run_name(control) == "efold-best-jumps-jumpfraction0-seed1" and control.jump_fraction == 0.0


def test_efold_best_tight_is_the_jump_control_with_half_the_success_edge():
    """The tight-edge A/B's recipe is `efold-best-jumps --jump-fraction 0` (its control, already trained) with the
    sparse reward's success edge halved, and nothing else changed."""
    tight_cfg = recipes.config(recipes.load_recipe("efold-best-tight"), 1, 1, None)
    tight = dataclasses.asdict(tight_cfg)
    control = dataclasses.asdict(recipes.config(recipes.load_recipe("efold-best-jumps"), 1, 1, {"jump_fraction": 0.0}))
    differ = {k for k in tight if tight[k] != control[k]} - {"recipe", "overrides"}
    assert differ == {"sparse_threshold"}
    assert tight["sparse_threshold"] == 0.025 and control["sparse_threshold"] == 0.05
    assert run_name(tight_cfg) == "efold-best-tight-seed1"
