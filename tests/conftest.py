"""Shared test settings."""

from __future__ import annotations

import pytest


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
