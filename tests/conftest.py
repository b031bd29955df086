"""Shared test settings."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    """Every process the tests start (nbmake's kernels, the browser test's JupyterLab and its kernels, CLI
    subprocesses) imports this checkout's ``efold_lib``, whatever else an editable install points at."""
    paths = [str(REPO), *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))


@pytest.fixture()
def tiny_recipe_settings() -> dict:
    """Recipe settings for a real training run of a few seconds per epoch: one cycle of two 50-step episodes,
    a small network and buffer, validation every epoch on 2 trials, no compilation (add ``epochs``)."""
    return dict(
        cycles_per_epoch=1,
        episodes_per_cycle=2,
        episode_steps=50,
        learning_starts=100,
        buffer_size=3000,
        val_trials=2,
        val_standard_episodes=2,
        eval_every=1,
        keep_top=1,
        batch_size=32,
        hidden=(32, 32),
        compile=False,
    )


def relabelled_samples(recipe: str, rows: int = 60):
    """The training env of ``recipe`` (seed 1, 30-step episodes, no warm start) after three finished episodes and no
    gradient step, and one HER draw for its first ``rows`` transitions with raw goals: ``(cfg, goal, achieved,
    rewards, venv)``, the goals and next achieved goals in float64. Close ``venv`` when done."""
    import numpy as np

    from efold_lib import recipes
    from efold_lib.training.build import build_model, make_vec_env

    ov = dict(episode_steps=30, buffer_size=1000, learning_starts=10_000, batch_size=16, hidden=[16], compile=False)
    cfg = recipes.config(recipes.load_recipe(recipe), 1, 1, ov)
    cfg.init_from = ""
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.learn(total_timesteps=90, reset_num_timesteps=False)
    buf = model.replay_buffer
    idx = np.arange(0, rows)
    np.random.seed(0)
    s = buf._get_virtual_samples(idx, np.zeros_like(idx), env=None)
    goal = s.observations["desired_goal"].numpy().astype(np.float64)
    achieved = buf.next_observations["achieved_goal"][idx, 0].astype(np.float64)
    return cfg, goal, achieved, s.rewards.numpy().ravel(), venv
