"""Small matplotlib helpers for the EFOLD notebooks.

* :func:`plot_rewards_vs_error` -- the sparse and the dense reward against the
  rotation error, evaluated by the environments' own ``compute_reward``;
* :func:`plot_tracking` -- block angle and end-effect goal against time for a
  :class:`efold_lib.evaluate.Rollout`;
* :func:`frame_strip` -- a row of rendered frames;
* :func:`show_figure` -- display a figure in a notebook with alt text.

:data:`PALETTE` holds the one set of colours for block angle, goal, operator and HOLD: the
live strip chart of the teleoperation app (:func:`rgb`) and every matplotlib plot of the
notebooks draw with it, so the block is the same colour everywhere.

Every helper returns what it drew on (a ``Figure`` or an ``Axes``) and never
calls ``plt.show()``, so the caller decides what to display or save.

Backend: this module does not force a backend. When none has been chosen
(no ``MPLBACKEND`` in the environment and no ``matplotlib.use`` call before the
import -- a plain script on a machine without a screen, say), it selects the
non-interactive ``Agg`` backend; inside Jupyter the kernel has already set the
inline backend, which is left alone.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import matplotlib
import numpy as np


def _select_backend() -> None:
    """Choose ``Agg`` only when no backend has been set by the user or the kernel."""
    if os.environ.get("MPLBACKEND"):
        return
    get = getattr(matplotlib.rcParams, "_get_backend_or_none", None)
    if get is not None and get() is None:
        matplotlib.use("Agg")


_select_backend()

import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

if TYPE_CHECKING:
    from efold_lib.env import EfoldBlockEnv
    from efold_lib.evaluate import Rollout

__all__ = [
    "PALETTE",
    "POLICY_COLOURS",
    "frame_strip",
    "policy_colour",
    "plot_in_progress",
    "plot_rewards_vs_error",
    "plot_tracking",
    "rgb",
    "show_figure",
    "split_finished",
]

GOAL_LABEL = "goal (end effect)"
ANGLE_LABEL = "block angle"

#: Colours of the quantities every plot shares (hex RGB): the robot's block angle, the goal sent, the operator's
#: block (true angle or reading) and the HOLD shading.
PALETTE: dict[str, str] = {"block": "#1f77b4", "goal": "#ff7f0e", "operator": "#969696", "hold": "#ebebeb"}
#: Colours of the policies that plots compare, one per policy name (others: :func:`policy_colour`'s grey).
POLICY_COLOURS: dict[str, str] = {
    "best": "#1f77b4",
    "best+lead0.24": "#2ca02c",
    "best+autolead": "#17becf",
    "best+leash1.5": "#bcbd22",
    "anticipate": "#d62728",
    "anticipate-lead": "#9467bd",
    "efold-authors": "#8c564b",
}


def policy_colour(name: str) -> str:
    """The colour of policy ``name`` in comparison plots (:data:`POLICY_COLOURS`; a grey for any other)."""
    return POLICY_COLOURS.get(name, "#7f7f7f")


def rgb(name: str) -> np.ndarray:
    """The colour ``PALETTE[name]`` as RGB uint8 (3,), for images drawn with NumPy."""
    if name not in PALETTE:
        raise ValueError(f"no colour {name!r} in the palette; use one of {', '.join(PALETTE)}")
    h = PALETTE[name].lstrip("#")
    return np.array([int(h[i : i + 2], 16) for i in (0, 2, 4)], dtype=np.uint8)


def figure_bundle(fig: Figure, alt: str, dpi: int = 100) -> dict[str, str]:
    """A notebook display bundle of ``fig``: an HTML ``<img>`` with ``alt`` text, the PNG, and ``alt`` as plain text.

    JupyterLab shows the HTML (a PNG output alone gets no alt attribute there); text front ends show ``alt``.
    """
    import base64
    import html
    import io

    if not isinstance(alt, str) or not alt.strip():
        raise ValueError("a figure needs a non-empty alt text that says what it shows")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    b64 = base64.b64encode(buf.getvalue()).decode("ascii")
    text = " ".join(alt.split())
    tag = f'<img src="data:image/png;base64,{b64}" alt="{html.escape(text, quote=True)}">'
    return {"text/html": tag, "image/png": b64, "text/plain": text}


def show_figure(fig: Figure | Axes, alt: str) -> None:
    """Display ``fig`` (or the figure of an ``Axes``) once with alt text (:func:`figure_bundle`) and close it.

    Closing keeps the inline backend from showing the same figure a second time without alt text.
    """
    if isinstance(fig, Axes):
        fig = fig.figure
    bundle = figure_bundle(fig, alt)
    plt.close(fig)
    from IPython.display import display

    display(bundle, raw=True)


def plot_rewards_vs_error(
    env_dense: EfoldBlockEnv,
    env_sparse: EfoldBlockEnv,
    n_points: int = 1001,
    ax: Axes | None = None,
) -> Figure:
    """Plot both rewards against the rotation error ``d`` in ``[0, pi]`` rad.

    The rewards come from each environment's ``compute_reward`` on constructed
    goal poses: the achieved orientation is the identity quaternion, the desired
    one a rotation by ``d`` about z (``efold_lib.env.z_quat``), so the rotation
    between them is exactly ``d``. The success thresholds
    (``env.success_threshold``) are drawn as dotted vertical lines.

    Args:
        env_dense: an environment built with ``reward="dense"``.
        env_sparse: an environment built with ``reward="sparse"``.
        n_points: number of error values on the grid.
        ax: axes to draw on; a new figure is made when ``None``.

    Returns:
        The figure; its axes hold the lines labelled ``"dense"`` and ``"sparse"``
        (x: error in rad, y: reward) and the two threshold lines.

    Raises:
        ValueError: an environment has the other reward type, or ``n_points < 2``.
    """
    from efold_lib.env import z_quat

    for env, expected in ((env_dense, "dense"), (env_sparse, "sparse")):
        if getattr(env, "reward", None) != expected:
            raise ValueError(f"expected an environment with reward={expected!r}, got {getattr(env, 'reward', None)!r}")
    if int(n_points) < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points!r}")
    error = np.linspace(0.0, np.pi, int(n_points))
    achieved = np.zeros((error.size, 7))
    achieved[:, 3:] = z_quat(np.zeros_like(error))
    desired = np.zeros((error.size, 7))
    desired[:, 3:] = z_quat(error)

    if ax is None:
        fig, ax = plt.subplots(figsize=(6.0, 3.5))
    else:
        fig = ax.figure
    for env, style in ((env_dense, "-"), (env_sparse, "--")):
        reward = np.asarray(env.compute_reward(achieved, desired), dtype=np.float64)
        ax.plot(error, reward, style, label=env.reward)
    for env, color in ((env_dense, "C0"), (env_sparse, "C1")):
        th = env.success_threshold
        ax.axvline(th, color=color, linestyle=":", linewidth=1.0, label=f"{env.reward} threshold ({th:g} rad)")
    ax.set_xlabel("rotation error d (rad)")
    ax.set_ylabel("reward")
    ax.set_xlim(0.0, np.pi)
    ax.set_title("Rewards against the rotation error")
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, alpha=0.3)
    return fig


def plot_tracking(rollout: Rollout, ax: Axes | None = None, title: str | None = None) -> Axes:
    """Plot the block's z angle and the goal against time (s) for one rollout.

    Both series are unwrapped (``numpy.unwrap``) so they are continuous; the
    rollout's ``angle`` and ``goal`` are continuous already, so the plotted data
    equal them. A dropped rollout gets a marker at its last step.

    Args:
        rollout: an :class:`efold_lib.evaluate.Rollout` (needs ``.time``, ``.goal``,
            ``.angle`` and ``.dropped``).
        ax: axes to draw on; a new figure is made when ``None``.
        title: axes title (none when ``None``).

    Returns:
        The axes, with lines labelled ``"goal (end effect)"`` and ``"block angle"``.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(7.0, 3.0))
    time = np.asarray(rollout.time, dtype=np.float64)
    goal = np.unwrap(np.asarray(rollout.goal, dtype=np.float64))
    angle = np.unwrap(np.asarray(rollout.angle, dtype=np.float64))
    ax.plot(time, goal, "--", color=PALETTE["goal"], label=GOAL_LABEL)
    ax.plot(time, angle, "-", color=PALETTE["block"], label=ANGLE_LABEL)
    if getattr(rollout, "dropped", False) and time.size:
        ax.plot(time[-1:], angle[-1:], "x", color="C3", markersize=9, label="dropped")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("z angle (rad)")
    if title is not None:
        ax.set_title(title)
    ax.legend(loc="best", fontsize="small")
    ax.grid(True, alpha=0.3)
    return ax


def frame_strip(
    frames: Sequence[np.ndarray],
    titles: Sequence[str] | None = None,
    panel_width: float = 3.0,
) -> Figure:
    """Show rendered frames side by side in one row, without axes.

    Args:
        frames: images, each ``(height, width, 3)`` or ``(height, width, 4)``
            (uint8 or float in [0, 1]), e.g. from ``env.render`` or ``Rollout.frames``.
        titles: one title per frame, or ``None``.
        panel_width: width of each panel in inches.

    Returns:
        The figure, one axes per frame (``fig.axes[i].images[0]`` holds frame ``i``).

    Raises:
        ValueError: no frames, or ``titles`` of another length than ``frames``.
    """
    frames = list(frames)
    if not frames:
        raise ValueError("frame_strip needs at least one frame")
    if titles is not None and len(titles) != len(frames):
        raise ValueError(f"got {len(titles)} titles for {len(frames)} frames")
    h, w = np.asarray(frames[0]).shape[:2]
    n = len(frames)
    fig, axes = plt.subplots(1, n, figsize=(panel_width * n, panel_width * h / w + 0.4), squeeze=False)
    for i, (ax, frame) in enumerate(zip(axes[0], frames)):
        ax.imshow(np.asarray(frame))
        ax.set_axis_off()
        if titles is not None:
            ax.set_title(titles[i], fontsize="small")
    fig.tight_layout()
    return fig


def _column(values: list[str]) -> np.ndarray:
    """A curve's column as floats (``""``: NaN), or as text for a column that is not numeric (``learner``)."""
    try:
        return np.array([float(v) if v not in ("", None) else np.nan for v in values])
    except ValueError:
        return np.array(values, dtype=object)


def load_curves(pattern: str, directory: str | os.PathLike[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Training curves (``progress.csv`` files) matching a glob ``pattern`` under ``directory``.

    ``directory`` defaults to the shipped ``data/training/``. Returns ``{file stem: {column: array}}``.
    """
    import csv
    from pathlib import Path

    from efold_lib.paths import TRAINING_DIR

    root = Path(directory) if directory is not None else TRAINING_DIR
    out: dict[str, dict[str, np.ndarray]] = {}
    for path in sorted(root.glob(pattern)):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            out[path.stem] = {k: _column([r[k] for r in rows]) for k in rows[0]}
    return out


def split_finished(
    curves: dict[str, dict[str, np.ndarray]], epochs: int
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, np.ndarray]]]:
    """``(finished, in_progress)``: the curves whose last epoch reached ``epochs``, and the others (a run staged
    across sittings that has not got there yet). A seed spread takes the finished ones only: :func:`plot_curves`
    compares runs on their common prefix, so one short run would cut every seed's curve to its length."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    done = {k: c for k, c in curves.items() if len(c["epoch"]) and int(c["epoch"][-1]) >= epochs}
    return done, {k: c for k, c in curves.items() if k not in done}


def _x_scale(x: str) -> float:
    """A curve column's plotting scale: ``wall_clock_s`` is drawn in hours, the rest as they are."""
    return 1.0 / 3600.0 if x == "wall_clock_s" else 1.0


def plot_in_progress(
    curves: dict[str, dict[str, np.ndarray]],
    x: str = "epoch",
    y: str = "success_01",
    ax: Axes | None = None,
    color: str | None = None,
) -> Axes:
    """Each unfinished run (:func:`split_finished`'s second part) as a thin dashed line labelled "(in progress)",
    on the same axes and scale as :func:`plot_curves`."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    for name, c in curves.items():
        ax.plot(c[x] * _x_scale(x), c[y], ls="--", lw=0.8, color=color, label=f"{name} (in progress)")
    return ax


def plot_curves(
    curves: dict[str, dict[str, np.ndarray]],
    x: str = "epoch",
    y: str = "success_01",
    label: str | None = None,
    ax: Axes | None = None,
    color: str | None = None,
) -> Axes:
    """Mean and min-max spread over seeds of column ``y`` against ``x`` (``epoch``, ``env_steps`` or ``wall_clock_s``).

    Runs of different lengths are compared on the common prefix of their validation points; each seed
    is also drawn thinly. ``wall_clock_s`` is shown in hours.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    if not curves:
        raise ValueError("no curves to plot")
    scale = _x_scale(x)
    n = min(len(c[y]) for c in curves.values())
    xs = np.mean([c[x][:n] for c in curves.values()], axis=0) * scale
    ys = np.array([c[y][:n] for c in curves.values()])
    line = ax.plot(xs, ys.mean(axis=0), label=f"{label or y} (mean of {len(curves)})", color=color)[0]
    if len(curves) > 1:
        ax.fill_between(xs, ys.min(axis=0), ys.max(axis=0), alpha=0.2, color=line.get_color())
    for c in curves.values():
        ax.plot(c[x] * scale, c[y], lw=0.6, alpha=0.5, color=line.get_color())
    ax.set_xlabel({"wall_clock_s": "wall-clock (h)", "env_steps": "env steps"}.get(x, x))
    ax.set_ylabel(y)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return ax


def save_hand_figure(path: str | os.PathLike[str], seed: int = 3, size: int = 360) -> None:
    """The README picture: side view (with the ghost goal block) and top-down view after a reset.

    Needs an OpenGL context (``MUJOCO_GL=egl`` without a screen).
    """
    from efold_lib.env import make_env

    env = make_env("dense", render_mode="rgb_array")
    env.reset(seed=seed)
    frames = [env.render(camera="side", width=size, height=size), env.render(camera="top", width=size, height=size)]
    env.close()
    plt.imsave(path, np.concatenate(frames, axis=1))
