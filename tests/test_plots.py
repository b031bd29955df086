"""Quick tests of efold_lib.plots: lines, labels and the data they carry (Agg backend, no rendering)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from efold_lib import (
    make_env,
    plots,
)
from efold_lib.env import DENSE_THRESHOLD, SPARSE_THRESHOLD, z_quat
from efold_lib.evaluate import Rollout


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def envs():
    dense, sparse = make_env(reward="dense"), make_env(reward="sparse")
    yield dense, sparse
    dense.close()
    sparse.close()


def _lines(ax: Axes) -> dict[str, matplotlib.lines.Line2D]:
    return {line.get_label(): line for line in ax.get_lines()}


def _fake_rollout(n: int = 30, dropped: bool = False) -> Rollout:
    t = np.arange(n)
    goal = 0.05 * t  # continuous, goes past pi/2 but every step < pi
    angle = goal - 0.2 + 0.01 * np.sin(t)
    return Rollout(
        goal=goal,
        angle=angle,
        rotation_error=np.abs(angle - goal),
        actions=np.zeros((n, 20)),
        rewards=-np.abs(angle - goal),
        dropped=dropped,
        diverged=False,
    )


def test_rewards_vs_error_lines_labels_and_values(envs):
    dense, sparse = envs
    fig = plots.plot_rewards_vs_error(dense, sparse, n_points=401)
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    lines = _lines(ax)
    assert {"dense", "sparse"} <= set(lines)
    assert ax.get_xlabel().startswith("rotation error")
    assert ax.get_ylabel() == "reward"
    d = lines["dense"].get_xdata()
    np.testing.assert_allclose(d, np.linspace(0.0, np.pi, 401))
    np.testing.assert_array_equal(lines["sparse"].get_xdata(), d)
    # The plotted values are the environments' own rewards for an error of d.
    achieved = np.zeros((d.size, 7))
    achieved[:, 3] = 1.0
    desired = np.zeros((d.size, 7))
    desired[:, 3:] = z_quat(d)
    np.testing.assert_allclose(lines["dense"].get_ydata(), dense.compute_reward(achieved, desired))
    np.testing.assert_allclose(lines["sparse"].get_ydata(), sparse.compute_reward(achieved, desired))
    # ...and have the paper's shape (a check of the plot, not a second implementation).
    dense_y, sparse_y = lines["dense"].get_ydata(), lines["sparse"].get_ydata()
    assert set(np.unique(sparse_y)) <= {0.0, -1.0}
    assert sparse_y[0] == 0.0 and sparse_y[-1] == -1.0
    assert dense_y[0] == pytest.approx(1.0) and dense_y[-1] == pytest.approx(-np.pi)
    # Threshold markers at the success thresholds.
    th = sorted(line.get_xdata()[0] for label, line in lines.items() if "threshold" in label)
    assert th == pytest.approx([DENSE_THRESHOLD, SPARSE_THRESHOLD])


def test_rewards_vs_error_refuses_swapped_envs(envs):
    dense, sparse = envs
    with pytest.raises(ValueError, match="reward='dense'"):
        plots.plot_rewards_vs_error(sparse, dense)


def test_rewards_vs_error_draws_on_given_axes(envs):
    fig, ax = plt.subplots()
    assert plots.plot_rewards_vs_error(*envs, n_points=11, ax=ax) is fig
    assert len(ax.get_lines()) == 4


def test_plot_tracking_data_equal_inputs():
    ro = _fake_rollout()
    ax = plots.plot_tracking(ro, title="demo")
    assert isinstance(ax, Axes)
    lines = _lines(ax)
    assert set(lines) == {plots.GOAL_LABEL, plots.ANGLE_LABEL}
    np.testing.assert_allclose(lines[plots.GOAL_LABEL].get_xdata(), ro.time)
    np.testing.assert_array_equal(lines[plots.GOAL_LABEL].get_ydata(), ro.goal)
    np.testing.assert_array_equal(lines[plots.ANGLE_LABEL].get_ydata(), ro.angle)
    assert ro.time[0] == pytest.approx(0.04)  # seconds, not steps
    assert ax.get_xlabel() == "time (s)"
    assert "rad" in ax.get_ylabel()
    assert ax.get_title() == "demo"


def test_plot_tracking_unwraps_and_marks_drop():
    ro = _fake_rollout(dropped=True)
    wrapped = Rollout(
        goal=np.angle(np.exp(1j * (ro.goal + 3.0))),
        angle=np.angle(np.exp(1j * (ro.angle + 3.0))),
        rotation_error=ro.rotation_error,
        actions=ro.actions,
        rewards=ro.rewards,
        dropped=True,
        diverged=False,
    )
    _, ax = plt.subplots()
    assert plots.plot_tracking(wrapped, ax=ax) is ax
    lines = _lines(ax)
    goal_y = lines[plots.GOAL_LABEL].get_ydata()
    assert np.max(np.abs(np.diff(goal_y))) < 0.1  # no 2 pi jumps
    np.testing.assert_allclose(np.diff(goal_y), np.diff(ro.goal), atol=1e-12)
    assert "dropped" in lines
    assert ax.get_title() == ""


def test_frame_strip_panels_and_titles():
    frames = [np.full((24, 32, 3), v, dtype=np.uint8) for v in (0, 100, 200)]
    fig = plots.frame_strip(frames, titles=["a", "b", "c"])
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 3
    for ax, frame, title in zip(fig.axes, frames, "abc"):
        np.testing.assert_array_equal(ax.images[0].get_array(), frame)
        assert ax.get_title() == title
        assert not ax.axison


def test_frame_strip_checks_inputs():
    with pytest.raises(ValueError):
        plots.frame_strip([])
    with pytest.raises(ValueError, match="titles"):
        plots.frame_strip([np.zeros((4, 4, 3))], titles=["a", "b"])
    assert len(plots.frame_strip([np.zeros((4, 4, 3))]).axes) == 1


@pytest.mark.parametrize(
    ("prelude", "env_backend", "expected"),
    [
        ("", None, "agg"),  # nothing chosen: the non-interactive backend
        ("matplotlib.use('svg')", None, "svg"),  # a backend chosen before the import is kept
        ("", "pdf", "pdf"),  # so is MPLBACKEND (Jupyter kernels set it to the inline backend)
    ],
)
def test_backend_is_chosen_only_when_unset(prelude, env_backend, expected):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    if env_backend:
        env["MPLBACKEND"] = env_backend
    code = f"import matplotlib\n{prelude}\nimport efold_lib.plots\nprint(matplotlib.get_backend().lower())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == expected


# ---------------------------------------------------------------------------- palette and alt text
def test_palette_colours_as_rgb_and_in_plot_tracking():
    from matplotlib.colors import to_hex

    assert set(plots.PALETTE) == {"block", "goal", "operator", "hold"}
    assert plots.rgb("goal").tolist() == [255, 127, 14] and plots.rgb("block").dtype == np.uint8
    for name, hex_colour in plots.PALETTE.items():
        assert "#" + "".join(f"{v:02x}" for v in plots.rgb(name)) == hex_colour.lower()
    with pytest.raises(ValueError, match="no colour 'ball'"):
        plots.rgb("ball")
    lines = _lines(plots.plot_tracking(_fake_rollout()))
    assert to_hex(lines[plots.GOAL_LABEL].get_color()) == plots.PALETTE["goal"]
    assert to_hex(lines[plots.ANGLE_LABEL].get_color()) == plots.PALETTE["block"]


def test_figure_bundle_carries_the_alt_text_and_the_png():
    import base64

    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [0, 1])
    bundle = plots.figure_bundle(fig, 'A rising "line"\n from 0 to 1 <rad>')
    assert bundle["text/plain"] == 'A rising "line" from 0 to 1 <rad>'
    assert 'alt="A rising &quot;line&quot; from 0 to 1 &lt;rad&gt;"' in bundle["text/html"]
    png = base64.b64decode(bundle["image/png"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and bundle["image/png"] in bundle["text/html"]
    for bad in ("", "   ", None):
        with pytest.raises(ValueError, match="alt text"):
            plots.figure_bundle(fig, bad)


def test_show_figure_displays_once_and_closes_the_figure(monkeypatch):
    shown = []
    monkeypatch.setattr("IPython.display.display", lambda obj, raw=False: shown.append((obj, raw)))
    fig, ax = plt.subplots()
    plots.show_figure(ax, "An empty plot.")
    assert len(shown) == 1 and shown[0][1] is True and shown[0][0]["text/plain"] == "An empty plot."
    assert not plt.fignum_exists(fig.number)


def test_curves_with_text_columns_load_and_plot(tmp_path):
    from efold_lib.plots import load_curves, plot_curves

    (tmp_path / "a-seed0.csv").write_text(
        "epoch,env_steps,wall_clock_s,success_01,learner,validator_note\n"
        "2,20000,100,0.1,compiled-fp32,\n4,40000,200,0.3,compiled-fp32,validator crashed\n"
    )
    curves = load_curves("*.csv", tmp_path)
    c = curves["a-seed0"]
    assert c["success_01"].tolist() == [0.1, 0.3] and list(c["learner"]) == ["compiled-fp32"] * 2
    assert list(c["validator_note"]) == ["", "validator crashed"]
    ax = plot_curves(curves, x="env_steps")
    assert len(ax.lines) >= 1


def test_split_finished_keeps_a_short_run_out_of_the_seed_spread():
    from efold_lib import plots

    def curve(last: int) -> dict[str, np.ndarray]:
        epoch = np.arange(2, last + 1, 2, dtype=float)
        return {
            "epoch": epoch,
            "env_steps": epoch * 1e4,
            "wall_clock_s": epoch * 90.0,
            "success_01": np.linspace(0.1, 0.8, epoch.size),
        }

    curves = {"paper-sparse-seed0": curve(200), "paper-sparse-seed1": curve(200), "paper-sparse-seed3": curve(48)}
    done, running = plots.split_finished(curves, 200)
    assert list(done) == ["paper-sparse-seed0", "paper-sparse-seed1"] and list(running) == ["paper-sparse-seed3"]
    ax = plots.plot_curves(done)
    assert ax.lines[0].get_xdata()[-1] == 200  # the mean runs to the end: the short run does not cut it
    plots.plot_in_progress(running, x="wall_clock_s", ax=ax, color="C1")
    dashed = ax.lines[-1]
    assert dashed.get_linestyle() == "--" and dashed.get_label() == "paper-sparse-seed3 (in progress)"
    assert np.allclose(dashed.get_xdata(), running["paper-sparse-seed3"]["wall_clock_s"] / 3600)  # hours
    with pytest.raises(ValueError, match="epochs"):
        plots.split_finished(curves, 0)
