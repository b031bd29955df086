"""Fault injection across the stack: garbage at every input, divergence, drops, killed and tampered training runs.

Each input of the project (the CLI's arguments, goal commands, the slider, sensor streams, CSV goal files,
training checkpoints) gets NaN, inf, None, strings, huge values and out-of-order timestamps; the answer must
be a clear error or a rejection that is reported, never a traceback, a corrupt file or garbage reaching MuJoCo.
Module-specific cases live in each module's test file; this file sweeps across modules.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th

from efold_lib.env import make_env

GARBAGE = [math.nan, math.inf, -math.inf, None, "abc", "1.0", 1e300, True, [0.1, 0.2], {"angle": 1}]


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "efold_lib", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )


# ---------------------------------------------------------------------------- CLI arguments
CLI_BAD = [
    ["train", "--out", "{tmp}", "--epochs", "nan"],
    ["train", "--out", "{tmp}", "--epochs", "-3"],
    ["train", "--out", "{tmp}", "--max-minutes", "nan"],
    ["train", "--out", "{tmp}", "--max-minutes", "-1"],
    ["train", "--out", "{tmp}", "--seed", "abc"],
    ["evaluate", "--policy", "efold-authors", "--trials", "nan"],
    ["evaluate", "--policy", "efold-authors", "--workers", "inf"],
    ["evaluate", "--policy", "efold-authors", "--seed", "1e309"],
    ["evaluate", "--policy", "no-such-policy"],
    ["track", "{tmp}/missing.csv", "--policy", "efold-authors"],
    ["track", "{tmp}/goals.csv", "--policy", "efold-authors", "--initial-angle", "nan"],
    ["marker", "--out", "{tmp}/m.png", "--size-mm", "inf"],
    ["marker", "--out", "{tmp}/m.png", "--id", "-1"],
    ["aruco-angle", "{tmp}/not-an-image.png"],
    ["teleop", "--seconds", "nan"],
    ["teleop", "--seconds", "1e400"],
    ["teleop", "--max-rate", "-inf"],
    ["teleop", "--source", "csv", "--csv", "{tmp}/missing.csv"],
    ["teleop", "--policy", "{tmp}/evil.pt"],
    ["teleop-table", "--tests", "None"],
    ["teleop", "--lead", "-0.1"],
    ["teleop-table", "--lead", "nan"],
    ["teleop", "--stall-release", "-0.8"],
    ["teleop-table", "--stall-release", "inf"],
    ["pong", "--ball-speed", "nan"],
    ["pong", "--paddle-size", "2"],
    ["pong", "--deadband", "nan"],
    ["pong", "--range", "abc"],
    ["pong", "--policy", "{tmp}/evil.pt"],
    ["bench", "--only", "warp-drive"],
    ["soak", "--seconds", "nan"],
    ["soak", "--sample", "-1"],
]


@pytest.fixture(scope="module")
def cli_tmp(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    (d / "not-an-image.png").write_bytes(b"\x89PNG garbage")
    (d / "goals.csv").write_text("step,goal_rad\n0,0.1\n1,0.2\n")

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {d / 'PWNED'}",))

    th.save({"x": Evil()}, d / "evil.pt")
    return d


@pytest.mark.parametrize("args", CLI_BAD, ids=lambda a: " ".join(a[:3]))
def test_bad_cli_arguments_exit_2_with_one_line(args, cli_tmp):
    argv = [a.replace("{tmp}", str(cli_tmp)) for a in args]
    r = _cli(*argv)
    assert r.returncode == 2, (argv, r.returncode, r.stderr[-500:])
    err = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr
    assert len(err) == 1 and err[0].startswith("error"), err
    assert not (cli_tmp / "PWNED").exists()  # the malicious pickle never ran


# ---------------------------------------------------------------------------- commands and streams
@pytest.mark.parametrize("bad", GARBAGE, ids=repr)
def test_garbage_goal_never_reaches_the_simulator(bad):
    env = make_env(reward="dense", max_steps=None)
    env.reset(seed=0)
    u = env.unwrapped
    goal, qpos, t = u.goal.copy(), u.data.qpos.copy(), u.data.time
    if isinstance(bad, float) and math.isfinite(bad):  # a huge but finite angle: wrapped, not refused
        env.set_goal(bad)
        assert np.all(np.isfinite(u.goal)) and abs(np.linalg.norm(u.goal[3:]) - 1) < 1e-9
    else:
        with pytest.raises((ValueError, TypeError)):
            env.set_goal(bad)
        np.testing.assert_array_equal(u.goal, goal)
    np.testing.assert_array_equal(u.data.qpos, qpos)
    assert u.data.time == t
    env.close()


@pytest.mark.parametrize("bad", GARBAGE, ids=repr)
def test_garbage_slider_values_are_rejected_by_the_loop(bad):
    from efold_lib.policies import load_policy
    from efold_lib.teleop import SliderSource, TeleopLoop

    knob = SimpleNamespace(value=0.2)
    loop = TeleopLoop(load_policy("zero"), SliderSource(knob), seed=0)
    loop.run(0.2)
    knob.value = bad
    recs = [loop.step() for _ in range(5)]
    goals = np.array([r.goal for r in recs])
    assert np.all(np.isfinite(goals)) and np.max(np.abs(goals)) < 4.0
    if not (isinstance(bad, float) and math.isfinite(bad)):
        assert loop.safety.rejected == 5
        assert recs[-1].hold  # no fresh data for 0.12 s: HOLD
    else:  # 1e300 rad is finite but absurd: rejected too
        assert loop.safety.rejected == 5
    loop.close()


def test_imu_stream_garbage_and_out_of_order_packets():
    from efold_lib.sensors import ImuStreamSource

    class Datagrams:
        """A fake UDP transport: one datagram of several lines, then silence."""

        def __init__(self, lines):
            self.queue = ["\n".join(lines).encode() + b"\n"]

        def recv(self):
            return self.queue.pop(0) if self.queue else b""

        def close(self):
            pass

    lines = [
        "t=0.00 angle=0.0",
        "t=0.04 angle=0.5",
        "garbage",
        "t=0.08 angle=nan",
        "t=0.12 angle=inf",
        "t=0.02 angle=0.9",
        "",
        "t=0.20 angle=0.6",
        '{"t": 0.24, "angle": "x"}',
        "t=0.30 angle=None",
    ]
    src = ImuStreamSource(Datagrams(lines), "fake")
    r = src.read(None, None)
    assert r.valid and r.angle == pytest.approx(0.6)  # the newest good line; the late 0.9 was dropped
    assert src.stats["accepted"] == 3 and src.stats["out_of_order"] == 1
    assert src.stats["nonfinite"] == 2 and src.stats["malformed"] == 3
    again = src.read(None, None)
    assert again.extra.get("new") is False and again.angle == pytest.approx(0.6)  # nothing new: not fresh


def test_csv_goal_files_with_garbage_are_refused(tmp_path):
    from efold_lib import goals

    cases = {
        "nan.csv": "step,goal_rad\n0,0.1\n1,nan\n",
        "inf.csv": "step,goal_rad\n0,inf\n",
        "text.csv": "step,goal_rad\n0,left\n",
        "order.csv": "step,goal_rad\n0,0.1\n2,0.2\n1,0.3\n",
        "huge.csv": "step,goal_rad\n0,1e300\n",
        "empty.csv": "",
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(ValueError) as exc:
            goals.load_csv(p)
        assert name.split(".")[0] in ("nan", "inf", "text", "order", "huge", "empty")
        assert str(exc.value).strip(), name


# ---------------------------------------------------------------------------- physics faults
def test_forced_divergence_is_detected_and_reported_not_reset():
    env = make_env(reward="dense", max_steps=None)
    env.reset(seed=0)
    u = env.unwrapped
    u.data.qvel[:] = 1e12  # an absurd state
    obs, _, terminated, _, info = env.step(np.zeros(20))
    assert info["diverged"] and terminated
    assert np.all(np.isfinite(obs["observation"]))  # the observation stays inside its space
    env.close()


def test_drop_is_reported_everywhere_it_matters():
    from efold_lib.teleop import OperatorSource, TeleopLoop

    class Dropper:
        def act(self, obs):
            return -np.ones(20)

    loop = TeleopLoop(Dropper(), OperatorSource(lambda t: 0.0), seed=0)
    m = loop.run(10.0)
    assert m["dropped"] and "drop" in m["stopped_reason"] and m["steps"] < 250
    loop.close()


# ---------------------------------------------------------------------------- training checkpoints
TINY = ["--reward", "sparse", "--cycles", "2", "--val-trials", "2", "--learning-starts", "100", "--no-progress"]


def _train_cli(out: Path, epochs: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "efold_lib", "train", "--out", str(out), "--epochs", str(epochs), *TINY],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_killed_training_run_resumes_from_the_last_good_checkpoint(tmp_path):
    from efold_lib.train import load_checkpoint, read_checkpoint

    run = tmp_path / "ddpg-sparse-seed0"
    proc = _train_cli(tmp_path, epochs=50)
    deadline = time.time() + 240
    try:
        while time.time() < deadline and not (run / "checkpoint.prev.pt").exists():
            time.sleep(0.2)
        assert (run / "checkpoint.prev.pt").exists(), "two checkpoints were never written"
        time.sleep(1.3)  # somewhere inside the next epoch (possibly while it writes)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(30)
    payload = load_checkpoint(run)
    assert payload is not None and payload["sha256"]
    epoch = __import__("json").loads(payload["state"])["epoch"]
    assert epoch >= 2
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        if (run / name).exists():
            read_checkpoint(run / name)  # no corrupt file: both verify
    r = subprocess.run(
        [sys.executable, "-m", "efold_lib", "train", "--out", str(tmp_path), "--epochs", str(epoch + 1), *TINY],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-800:]
    assert f"resumed {run} at epoch {epoch}" in r.stdout
    rows = (run / "progress.csv").read_text().strip().splitlines()[1:]
    assert [int(x.split(",")[0]) for x in rows] == list(range(1, epoch + 2))


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpt")
    p = _train_cli(out, epochs=2)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-800:]
    return out / "ddpg-sparse-seed0"


def _copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_tampered_checkpoint_reports_a_sha256_mismatch_and_falls_back(two_checkpoints, tmp_path, capsys):
    from efold_lib.train import CheckpointError, load_checkpoint, read_checkpoint

    run = _copy_run(two_checkpoints, tmp_path / "run")
    payload = th.load(run / "checkpoint.pt", weights_only=True)
    key = next(k for k in payload["policy"] if k.endswith("weight"))
    payload["policy"][key][0, 0] += 0.5  # an edited weight, the recorded digest left as it was
    th.save(payload, run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="SHA-256 mismatch"):
        read_checkpoint(run / "checkpoint.pt")
    good = load_checkpoint(run)
    assert good is not None and good["path"].endswith("checkpoint.prev.pt")
    assert "SHA-256 mismatch" in capsys.readouterr().out


def test_truncated_checkpoint_is_a_clear_error_and_falls_back(two_checkpoints, tmp_path, capsys):
    from efold_lib.train import CheckpointError, load_checkpoint, read_checkpoint

    run = _copy_run(two_checkpoints, tmp_path / "run")
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="cannot be loaded"):
        read_checkpoint(run / "checkpoint.pt")
    assert load_checkpoint(run)["path"].endswith("checkpoint.prev.pt")
    (run / "checkpoint.prev.pt").write_bytes(b"")
    assert load_checkpoint(run) is None  # nothing loadable: start over, and say why
    assert capsys.readouterr().out.count("warning") == 3


def test_a_crash_while_writing_leaves_the_old_checkpoint_intact(two_checkpoints, tmp_path, monkeypatch):
    from efold_lib import train as T

    run = _copy_run(two_checkpoints, tmp_path / "run")
    before = (run / "checkpoint.pt").read_bytes()
    payload = T.read_checkpoint(run / "checkpoint.pt")

    def crash(obj, f, *a, **k):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    cfg = T.TrainConfig.from_json(__import__("json").loads(payload["config"]))
    venv = T.make_vec_env(cfg)
    model = T.build_model(cfg, venv)
    monkeypatch.setattr(__import__("torch"), "save", crash)
    with pytest.raises(OSError, match="disk full"):
        T.save_checkpoint(run, model, venv, cfg, {"epoch": 9, "env_steps": 0})
    venv.close()
    assert (run / "checkpoint.pt").read_bytes() == before
    assert T.load_checkpoint(run)["path"].endswith("checkpoint.pt")
