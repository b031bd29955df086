"""SB3's HER replay buffer, sampled without rescanning the whole buffer for every minibatch.

SB3's :meth:`HerReplayBuffer.sample` finds the transitions it may sample (those of finished episodes,
``ep_length > 0``) with ``np.flatnonzero`` over all ``buffer_size x n_envs`` entries at every call. With the
recipes' 10^6-transition buffer that scan costs about 1.2 ms, as much as the rest of the sampling, and it runs 40
times per cycle although the set can only change when a transition is added.

:class:`EfoldHerReplayBuffer` keeps the set from one ``add`` to the next and draws from it exactly as SB3 does
(``np.random.choice(valid, size, replace=True)`` is ``valid[np.random.randint(0, len(valid), size)]``, the same
draw from NumPy's global generator), so every minibatch is bit for bit SB3's. Relabelling, rewards and
normalisation are SB3's own methods, unchanged.

One option changes the rewards of relabelled goals: with ``her_reward_lead=False`` (``TrainConfig.her_reward_lead``,
for envs with a reward lead) a relabelled goal is scored against the pose it names, with its rate read as 0 by the
reward only, so HER's goals do not pay for carrying the block's speed past the pose it reached. The goal the
networks see keeps the block's rate, and the minibatch is otherwise SB3's.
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

    def __init__(self, *args: Any, her_reward_lead: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._valid: np.ndarray | None = None
        if not isinstance(her_reward_lead, bool):
            raise ValueError(f"her_reward_lead must be True or False, got {her_reward_lead!r}")
        self.her_reward_lead = her_reward_lead
        self._raw_goals: np.ndarray | None = None  # the last relabelled goals, raw, when they are re-scored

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

    def remember_goals(self, goals: np.ndarray) -> np.ndarray:
        """Keep a minibatch's raw relabelled goals for :meth:`_get_virtual_samples` (only where it re-scores them);
        every ``_sample_goals`` returns through it."""
        if not self.her_reward_lead:
            self._raw_goals = goals
        return goals

    def _sample_goals(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        return self.remember_goals(super()._sample_goals(batch_indices, env_indices))

    def _get_virtual_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        samples = super()._get_virtual_samples(batch_indices, env_indices, env)
        if self.her_reward_lead:
            return samples
        goals, self._raw_goals = self._raw_goals, None
        assert goals is not None and self.env is not None
        if goals.shape[-1] != 8:
            raise ValueError("her_reward_lead=False reads the goal's rate: desired goals need 8 entries (goal_rate)")
        unled = goals.copy()
        unled[..., 7] = 0.0  # the reward's lead is reward_lead_s * rate: a rate of 0 scores the pose itself
        achieved = self.next_observations["achieved_goal"][batch_indices, env_indices]
        rewards = self.env.env_method("compute_reward", achieved, unled, None, indices=[0])[0]
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1, 1)
        return samples._replace(rewards=self.to_torch(self._normalize_reward(rewards, env)))  # as SB3 does
