"""SB3's HER replay buffer, sampled without rescanning the whole buffer for every minibatch.

SB3's :meth:`HerReplayBuffer.sample` finds the transitions it may sample (those of finished episodes,
``ep_length > 0``) with ``np.flatnonzero`` over all ``buffer_size x n_envs`` entries at every call. With the
recipes' 10^6-transition buffer that scan costs about 1.2 ms, as much as the rest of the sampling, and it runs 40
times per cycle although the set can only change when a transition is added.

:class:`EfoldHerReplayBuffer` keeps the set from one ``add`` to the next and draws from it exactly as SB3 does
(``np.random.choice(valid, size, replace=True)`` is ``valid[np.random.randint(0, len(valid), size)]``, the same
draw from NumPy's global generator), so every minibatch is bit for bit SB3's. Relabelling, rewards and
normalisation are SB3's own methods, unchanged.

One option changes the rewards of relabelled goals, for envs whose reward leads the goal along its rate
(``reward_lead_s``): ``her_lead`` (``TrainConfig.her_lead``). ``"rate"``, the default, is SB3's: a relabelled goal is
led like a real one, along the block's rate it carries. ``"pose"`` scores it against the pose itself (its rate read
as 0 by the reward only). ``"path"`` scores it against the pose the block reached ``lead_steps`` control steps
after it (interpolated about z between steps; the episode's last pose past its end). The goal the networks see is
SB3's relabelled goal in all three, and the draws from NumPy's generator are SB3's.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from efold_lib.rotations import quat_yaw, turn_about_z, wrap_angle
from efold_lib.training.config import HER_LEADS


class EfoldHerReplayBuffer(HerReplayBuffer):
    """:class:`HerReplayBuffer` with the sampleable transitions cached between writes (see the module docstring).

    Every method that writes ``ep_length`` through the buffer (``add``, ``truncate_last_trajectory``) drops the
    cache; code that writes the arrays directly (loading a saved buffer) calls :meth:`mark_changed`."""

    def __init__(self, *args: Any, her_lead: str = "rate", lead_steps: float = 0.0, **kwargs: Any) -> None:
        if her_lead not in HER_LEADS:
            raise ValueError(f"her_lead must be one of {', '.join(HER_LEADS)}, got {her_lead!r}")
        if not (math.isfinite(lead_steps) and lead_steps >= 0) or (her_lead == "path" and not lead_steps):
            raise ValueError(f"lead_steps must be finite and >= 0 (> 0 for her_lead 'path'), got {lead_steps!r}")
        super().__init__(*args, **kwargs)
        self._valid: np.ndarray | None = None
        self.her_lead, self.lead_steps = her_lead, float(lead_steps)
        self._raw_goals: np.ndarray | None = None  # the last relabelled goals, raw, where they are re-scored
        self._goal_steps: tuple[np.ndarray, ...] | None = None  # and where they were reached, for "path"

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

    def future_steps(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> tuple[np.ndarray, ...]:
        """SB3's ``future`` draw: for each transition a later step ``j`` of its episode, uniformly from its own to the
        last (inclusive), with the episode's start row and length; the same call on NumPy's global generator."""
        start = self.ep_start[batch_indices, env_indices]
        length = self.ep_length[batch_indices, env_indices]
        here = (batch_indices - start) % self.buffer_size
        return start, length, np.random.randint(here, length)

    def remember_goals(self, goals: np.ndarray, steps: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
        """Keep a minibatch's raw relabelled goals (and, for ``"path"``, the ``(start, length, j, env)`` they were
        reached at) for :meth:`_get_virtual_samples`; every ``_sample_goals`` returns through it."""
        if self.her_lead != "rate":
            self._raw_goals, self._goal_steps = goals, steps
        return goals

    def _sample_goals(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        if self.her_lead != "path":
            return self.remember_goals(super()._sample_goals(batch_indices, env_indices))
        start, length, j = self.future_steps(batch_indices, env_indices)
        goals = self.next_observations["achieved_goal"][(j + start) % self.buffer_size, env_indices]
        return self.remember_goals(goals, (start, length, j, env_indices))

    def _get_virtual_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        samples = super()._get_virtual_samples(batch_indices, env_indices, env)
        if self.her_lead == "rate":
            return samples
        goals, steps, self._raw_goals, self._goal_steps = self._raw_goals, self._goal_steps, None, None
        assert goals is not None and self.env is not None
        if goals.shape[-1] != 8:
            raise ValueError(f"her_lead {self.her_lead!r} reads the goal's rate: desired goals need 8 entries")
        scored = goals.copy()
        scored[..., 7] = 0.0  # the env's lead is reward_lead_s * rate: a rate of 0 scores the quaternion given
        if self.her_lead == "path":
            assert steps is not None
            scored[..., 3:7] = self._path_pose(*steps)
        achieved = self.next_observations["achieved_goal"][batch_indices, env_indices]
        rewards = self.env.env_method("compute_reward", achieved, scored, None, indices=[0])[0]
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1, 1)
        return samples._replace(rewards=self.to_torch(self._normalize_reward(rewards, env)))  # as SB3 does

    def _path_pose(self, start: np.ndarray, length: np.ndarray, j: np.ndarray, env: np.ndarray) -> np.ndarray:
        """The block's orientation ``lead_steps`` control steps after step ``j`` of its episode, turned about z
        between the two steps around it; the episode's last pose past its end."""
        whole = math.floor(self.lead_steps)
        frac = self.lead_steps - whole
        achieved = self.next_observations["achieved_goal"]
        before = achieved[(np.minimum(j + whole, length - 1) + start) % self.buffer_size, env, 3:7].astype(np.float64)
        after = achieved[(np.minimum(j + whole + 1, length - 1) + start) % self.buffer_size, env, 3:7]
        turn = wrap_angle(quat_yaw(after.astype(np.float64)) - quat_yaw(before))
        return turn_about_z(before, frac * turn) if frac else before
