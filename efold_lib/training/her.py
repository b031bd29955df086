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
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from efold_lib.rotations import quat_yaw, turn_about_z, wrap_angle
from efold_lib.training.config import HER_LEADS


class FutureDraw(NamedTuple):
    """One ``future`` relabelling draw: the raw goals, and for each the episode's start row and length, the step
    ``j`` (in the episode) whose achieved goal it is, and the env index."""

    goals: np.ndarray
    start: np.ndarray
    length: np.ndarray
    j: np.ndarray
    env: np.ndarray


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
        if her_lead != "rate" and self.goal_selection_strategy.name != "FUTURE":
            raise ValueError(f"her_lead {her_lead!r} relabels with the 'future' strategy only")
        self.her_lead, self.lead_steps = her_lead, float(lead_steps)
        self.last_draw: FutureDraw | None = None  # the last _sample_goals draw (raw goals and where they came from)

    def mark_changed(self) -> None:
        """Forget the cached set of sampleable transitions (after writing the buffer's arrays by hand)."""
        self._valid = None

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_valid"] = None  # rebuilt at the first sample
        state["last_draw"] = None  # one minibatch's scratch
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

    def _sample_goals(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """SB3's ``future`` goals, drawn by the same call on NumPy's generator, with the draw kept in
        :attr:`last_draw` for :meth:`_get_virtual_samples` (and :class:`GoalMotionHerReplayBuffer`'s next goal)."""
        if self.goal_selection_strategy.name != "FUTURE":
            self.last_draw = None
            return super()._sample_goals(batch_indices, env_indices)
        start = self.ep_start[batch_indices, env_indices]
        length = self.ep_length[batch_indices, env_indices]
        j = np.random.randint((batch_indices - start) % self.buffer_size, length)  # SB3's draw, step in the episode
        goals = self.next_observations["achieved_goal"][(j + start) % self.buffer_size, env_indices]
        self.last_draw = FutureDraw(goals, start, length, j, env_indices)
        return goals

    def episode_rows(self, draw: FutureDraw, ahead: int) -> np.ndarray:
        """The buffer rows ``ahead`` steps after each drawn goal's step, the episode's last one past its end."""
        return (np.minimum(draw.j + ahead, draw.length - 1) + draw.start) % self.buffer_size

    def _get_virtual_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        samples = super()._get_virtual_samples(batch_indices, env_indices, env)  # calls _sample_goals once
        if self.her_lead == "rate":
            return samples
        draw = self.last_draw
        assert draw is not None and self.env is not None
        if draw.goals.shape[-1] != 8:
            raise ValueError(f"her_lead {self.her_lead!r} reads the goal's rate: desired goals need 8 entries")
        scored = draw.goals.copy()
        scored[..., 7] = 0.0  # the env's lead is reward_lead_s * rate: a rate of 0 scores the quaternion given
        if self.her_lead == "path":
            scored[..., 3:7] = self._path_pose(draw)
        achieved = self.next_observations["achieved_goal"][batch_indices, env_indices]
        rewards = self.env.env_method("compute_reward", achieved, scored, None, indices=[0])[0]
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1, 1)
        return samples._replace(rewards=self.to_torch(self._normalize_reward(rewards, env)))  # as SB3 does

    def _path_pose(self, draw: FutureDraw) -> np.ndarray:
        """The block's orientation ``lead_steps`` control steps after each drawn goal's step, turned about z
        between the two steps around it; the episode's last pose past its end."""
        whole = math.floor(self.lead_steps)
        frac = self.lead_steps - whole
        achieved = self.next_observations["achieved_goal"]
        before = achieved[self.episode_rows(draw, whole), draw.env, 3:7].astype(np.float64)
        after = achieved[self.episode_rows(draw, whole + 1), draw.env, 3:7]
        turn = wrap_angle(quat_yaw(after.astype(np.float64)) - quat_yaw(before))
        return turn_about_z(before, frac * turn) if frac else before
