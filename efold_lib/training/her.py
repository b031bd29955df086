"""SB3's HER replay buffer, sampled without rescanning the whole buffer for every minibatch.

SB3's :meth:`HerReplayBuffer.sample` finds the transitions it may sample (those of finished episodes,
``ep_length > 0``) with ``np.flatnonzero`` over all ``buffer_size x n_envs`` entries at every call. With the
recipes' 10^6-transition buffer that scan costs about 1.2 ms, as much as the rest of the sampling, and it runs 40
times per cycle although the set can only change when a transition is added.

:class:`EfoldHerReplayBuffer` keeps the set from one ``add`` to the next and draws from it exactly as SB3 does
(``np.random.choice(valid, size, replace=True)`` is ``valid[np.random.randint(0, len(valid), size)]``, the same
draw from NumPy's global generator), so every minibatch is bit for bit SB3's. Relabelling, rewards and
normalisation are SB3's own methods, unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


class EfoldHerReplayBuffer(HerReplayBuffer):
    """:class:`HerReplayBuffer` with the sampleable transitions cached between writes (see the module docstring).

    Every method that writes ``ep_length`` through the buffer (``add``, ``truncate_last_trajectory``) drops the
    cache; code that writes the arrays directly (loading a saved buffer) calls :meth:`mark_changed`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._valid: np.ndarray | None = None

    def mark_changed(self) -> None:
        """Forget the cached set of sampleable transitions (after writing the buffer's arrays by hand)."""
        self._valid = None

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_valid"] = None  # rebuilt at the first sample
        return state

    def add(self, *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        self._valid = None
        super().add(*args, **kwargs)

    def truncate_last_trajectory(self) -> None:
        self._valid = None
        super().truncate_last_trajectory()

    def valid_indices(self) -> np.ndarray:
        """The flat indices (into ``ep_length``) of the transitions that may be sampled, as SB3 computes them."""
        if self._valid is None:
            self._valid = np.flatnonzero(self.ep_length > 0)
        return self._valid

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        valid = self.valid_indices()
        if valid.size == 0:
            raise RuntimeError(
                "Unable to sample before the end of the first episode. We recommend choosing a value "
                "for learning_starts that is greater than the maximum number of timesteps in the environment."
            )
        sampled = valid[np.random.randint(0, valid.size, size=batch_size)]  # SB3's np.random.choice draw
        batch_indices, env_indices = np.unravel_index(sampled, self.ep_length.shape)
        nb_virtual = int(self.her_ratio * batch_size)
        virtual_batch, real_batch = np.split(batch_indices, [nb_virtual])
        virtual_env, real_env = np.split(env_indices, [nb_virtual])
        real = self._get_real_samples(real_batch, real_env, env)
        virtual = self._get_virtual_samples(virtual_batch, virtual_env, env)
        return DictReplayBufferSamples(
            observations={k: th.cat((real.observations[k], virtual.observations[k])) for k in virtual.observations},
            actions=th.cat((real.actions, virtual.actions)),
            next_observations={
                k: th.cat((real.next_observations[k], virtual.next_observations[k])) for k in virtual.next_observations
            },
            dones=th.cat((real.dones, virtual.dones)),
            rewards=th.cat((real.rewards, virtual.rewards)),
        )
