"""One trainer per run folder (the lock file), and where every run stands across sittings (``runs``)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from efold_lib.cli import main
from efold_lib.staged import run_statuses, snapshot_run, status_markdown, train_recipe
from efold_lib.training.config import STOP
from efold_lib.training.runlock import LOCK, RunLockedError, _start_time, lock_holder, read_lock, run_lock


@pytest.fixture
def other_process():
    """A live process that is not this one (a sleeping Python)."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    yield proc
    proc.kill()
    proc.wait()


def _lock_for(run_dir, pid, host=None, start="auto"):
    run_dir.mkdir(parents=True, exist_ok=True)
    rec = {
        "pid": pid,
        "host": host or socket.gethostname(),
        "process_start": _start_time(pid) if start == "auto" else start,
        "since": "2026-12-25T07:00:00Z",
    }
    (run_dir / LOCK).write_text(json.dumps(rec))


def test_a_live_trainer_keeps_a_second_one_out_before_it_touches_the_folder(tmp_path, other_process):
    run = tmp_path / "paper-sparse-seed3"
    _lock_for(run, other_process.pid)
    assert lock_holder(run)["pid"] == other_process.pid
    with pytest.raises(RunLockedError, match=f"process {other_process.pid} .*touch .*STOP"):
        with run_lock(run):
            pass
    assert sorted(p.name for p in run.iterdir()) == [LOCK]  # nothing else was written
    assert read_lock(run)["pid"] == other_process.pid  # and the holder's lock is left alone


def test_the_train_cli_refuses_a_locked_run_with_one_line(tmp_path, capsys, other_process, tiny_recipe_settings):
    from efold_lib import recipes
    from efold_lib.train import run_name

    ov = dict(tiny_recipe_settings, epochs=1)
    name = run_name(recipes.config(recipes.load_recipe("paper-sparse"), 3, 1, ov))
    _lock_for(tmp_path / name, other_process.pid)
    flags = [
        f"--{k.replace('_', '-')}={','.join(map(str, v)) if isinstance(v, tuple) else ('off' if v is False else v)}"
        for k, v in ov.items()
    ]
    assert main(["train", "--recipe", "paper-sparse", "--seed", "3", "--out", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"being trained by process {other_process.pid}" in err, err
    assert not (tmp_path / name / "checkpoint.pt").exists() and not (tmp_path / name / "config.json").exists()


def test_a_stale_lock_is_taken_over_and_a_released_lock_is_gone(tmp_path):
    run = tmp_path / "r"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _lock_for(run, dead.pid, start="1")
    assert lock_holder(run) is None
    with run_lock(run) as me:
        assert me["pid"] == os.getpid() and read_lock(run)["pid"] == os.getpid()
        with run_lock(run):  # re-entrant: a recipe's stages in one process
            assert lock_holder(run)["pid"] == os.getpid()
        assert (run / LOCK).exists()  # the inner block does not release the outer one's lock
    assert not (run / LOCK).exists()


def test_a_reused_pid_is_not_the_trainer_but_another_hosts_lock_counts(tmp_path, other_process):
    run = tmp_path / "r"
    _lock_for(run, other_process.pid, start="12345")  # the PID is alive, but started at another time
    if _start_time(other_process.pid) is not None:
        assert lock_holder(run) is None
    _lock_for(run, 1, host="another-host")
    assert lock_holder(run)["host"] == "another-host"
    with pytest.raises(RunLockedError, match=r"another-host.*if that process is gone, delete"):
        with run_lock(run):
            pass


def test_runs_says_where_each_run_stands_and_what_to_run_next(tmp_path, capsys, tiny_recipe_settings):
    runs, ckpt, training = tmp_path / "runs", tmp_path / "ckpt", tmp_path / "training"
    ov = dict(tiny_recipe_settings, epochs=2)
    res = train_recipe("paper-sparse", 7, dict(ov, epochs=1), runs_root=runs, progress=False, checkpoints=ckpt)
    name = res.run_dir.name
    assert not (runs / name / LOCK).exists()  # released at the end
    (st,) = run_statuses(None, runs, ckpt)
    assert (st.name, st.recipe, st.seed, st.target_epochs) == (name, "paper-sparse", 7, 1)
    assert (st.committed_epoch, st.local_epoch, st.finished, st.trainer) == (0, 1, True, None)
    assert st.state == "finished" and st.next_step.startswith("commit epochs 1-1: python -m efold_lib train")
    assert st.next_step.endswith("--snapshot") and "--recipe paper-sparse --seed 7" in st.next_step
    snapshot_run(name, runs, ckpt, training)
    (st,) = run_statuses(None, runs, ckpt)
    assert (st.committed_epoch, st.next_step) == (1, "-")

    # a second run stopped by STOP after its first of two epochs keeps its replay buffer for the resume here
    from efold_lib import recipes
    from efold_lib.train import run_name

    (runs / "x").mkdir()  # a folder without a checkpoint is not a run
    name2 = run_name(recipes.config(recipes.load_recipe("paper-sparse"), 8, 1, ov))
    (runs / name2).mkdir()
    (runs / name2 / STOP).touch()
    res2 = train_recipe("paper-sparse", 8, ov, runs_root=runs, progress=False, checkpoints=ckpt)
    assert res2.epochs == 1 and not (runs / name2 / STOP).exists()
    st2 = {s.name: s for s in run_statuses(None, runs, ckpt)}[name2]
    assert (st2.local_epoch, st2.target_epochs, st2.finished) == (1, 2, False)
    assert st2.buffer_transitions == 100 and st2.stale_buffer_step is None  # 2 episodes x 50 steps
    assert st2.state == "resumes here with its replay buffer"
    assert st2.next_step.startswith("commit epochs 1-1")
    snapshot_run(name2, runs, ckpt, training)
    st2 = run_statuses([name2], runs, ckpt)[0]
    assert st2.next_step == st2.command and "--recipe paper-sparse --seed 8" in st2.command
    # from the repository alone (a fresh machine): no local run, no buffer
    st3 = run_statuses([name2], tmp_path / "elsewhere", ckpt)[0]
    assert (st3.local_epoch, st3.committed_epoch, st3.buffer_transitions) == (0, 1, None)
    assert st3.state == "resumes from the repository with an empty buffer"
    table = status_markdown(run_statuses(None, runs, ckpt))
    assert table.count("\n") == 3 and f"| {name2} | 1 / 2 | 1 | 1 | 100 |" in table, table
    (runs / name2 / STOP).touch()
    _lock_for(runs / name2, os.getpid())
    assert run_statuses([name2], runs, ckpt)[0].state == f"training (process {os.getpid()}), STOP pending"


def test_runs_cli_prints_the_table_and_json_and_refuses_an_unknown_run(tmp_path, capsys):
    assert main(["runs", "--out", str(tmp_path), "--json", "-"]) == 0
    rows = json.loads(capsys.readouterr().out)
    by = {r["name"]: r for r in rows}
    assert by["paper-sparse-seed0"]["finished"] and by["paper-sparse-seed0"]["target_epochs"] == 200
    assert by["paper-sparse-seed0"]["local_epoch"] == 0 and by["paper-sparse-seed0"]["committed_epoch"] == 200
    assert main(["runs", "no-such-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no-such-run" in err


def test_a_local_run_behind_the_repository_says_to_move_it_aside():
    from efold_lib.staged import RunStatus

    cmd = "python -m efold_lib train --recipe paper-sparse --seed 3"
    base = dict(
        name="paper-sparse-seed3",
        recipe="paper-sparse",
        seed=3,
        target_epochs=200,
        buffer_transitions=None,
        stale_buffer_step=None,
        trainer=None,
        stop_pending=False,
        minutes_since_write=None,
        command=cmd,
    )
    behind = RunStatus(committed_epoch=95, local_epoch=62, **base)
    assert behind.state.startswith("behind the repository here (epoch 62)")
    assert behind.next_step == f"mv runs/paper-sparse-seed3 runs/paper-sparse-seed3.old && {cmd}"
    fresh = RunStatus(committed_epoch=95, local_epoch=0, **base)
    assert fresh.state == "resumes from the repository with an empty buffer" and fresh.next_step == cmd
    done = RunStatus(committed_epoch=200, local_epoch=200, **base)
    assert done.finished and done.state == "finished" and done.next_step == "-"
