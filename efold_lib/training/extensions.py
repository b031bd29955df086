"""The SB3 extensions of the paper's recipe: the 68-input extractor, the human-like goal curriculum, DDPG with
random actions, the action penalty, the critic clip and one target update per cycle, the HER goal normaliser, and
HER relabelling with goals that move (:class:`GoalMotionHerReplayBuffer`)."""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecNormalize

from efold_lib import goals as goals_mod
from efold_lib.env import EfoldBlockEnv
from efold_lib.goal_moves import held_jumps
from efold_lib.rotations import wrap_angle
from efold_lib.training.her import EfoldHerReplayBuffer


class ObsGoalExtractor(BaseFeaturesExtractor):
    """Feeds ``[observation, desired_goal]`` (61 + 7 = 68 inputs, the paper's layout; 69 with the goal's rate);
    drops ``achieved_goal``.

    ``rate_gain`` (``TrainConfig.goal_rate_gain``) multiplies the goal's rate, the 69th input, after the normaliser:
    the same function with the rate's first-layer weights reparametrised as ``gain * w``, so Adam moves them
    ``gain`` times faster. :meth:`folded` gives the first layer's weights with the gain folded in, for the exporter
    and the rollout's NumPy actor.
    """

    def __init__(self, observation_space: spaces.Dict, rate_gain: float = 1.0) -> None:
        dim = observation_space["observation"].shape[0] + observation_space["desired_goal"].shape[0]
        super().__init__(observation_space, features_dim=dim)
        self.rate_gain = float(rate_gain)
        if self.rate_gain != 1.0 and observation_space["desired_goal"].shape[0] != 8:
            raise ValueError("rate_gain needs goals with the rate entry (goal_rate=True)")
        scale = th.ones(dim)
        scale[-1] = self.rate_gain
        self.register_buffer("_scale", scale, persistent=False)

    def folded(self, weight: th.Tensor) -> th.Tensor:
        """``weight`` (the first layer's, ``(out, inputs)``) as it acts on the unscaled inputs: its columns times the
        input factors (``weight`` itself at gain 1)."""
        return weight if self.rate_gain == 1.0 else weight * self._scale

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        x = th.cat([observations["observation"], observations["desired_goal"]], dim=-1)
        return x if self.rate_gain == 1.0 else x * self._scale


class HumanGoalCurriculum(gymnasium.Wrapper):
    """Training-time wrapper: human-like moving goals per episode and the raw +-``clip_obs`` input clip.

    Each reset draws a :class:`efold_lib.goals.HumanLike` trajectory seeded from the
    environment's own generator (so a seeded run is reproducible) and a random
    initial pose (upstream's uniform draw). With ``human_fraction < 1`` each episode
    gets the moving goal with that probability (drawn from the same generator) and
    upstream's held goal otherwise; with ``jump_fraction > 0`` that share of the held-goal episodes gets held goals
    that jump (:func:`efold_lib.goal_moves.held_jumps`) instead. With ``recovery_fraction > 0`` that share of all
    episodes starts from a state of the bank ``recovery`` (:class:`efold_lib.sim_state.StateBank`, drawn uniformly)
    with a human-like goal that starts at the goal recorded with it (wrapped to (-pi, pi]); the draw comes first and
    only then, so runs at 0.0 keep their random stream.
    """

    def __init__(
        self,
        env: EfoldBlockEnv,
        human_goals: bool = True,
        max_speed: float = 2.0,
        clip_obs: float = 200.0,
        human_fraction: float = 1.0,
        jump_fraction: float = 0.0,
        recovery_fraction: float = 0.0,
        recovery: Any = None,
    ):
        super().__init__(env)
        if recovery_fraction > 0.0 and (recovery is None or len(recovery) == 0):
            raise ValueError("recovery_fraction > 0 needs a state bank with at least one state")
        self.recovery_fraction = float(recovery_fraction)
        self.recovery = recovery
        self.human_goals = human_goals
        self.human_fraction = float(human_fraction)
        self.jump_fraction = float(jump_fraction)
        self.max_speed = max_speed
        self.clip_obs = clip_obs

    def _clip(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        c = self.clip_obs
        obs["observation"] = np.clip(obs["observation"], -c, c)
        obs["desired_goal"] = np.clip(obs["desired_goal"], -c, c)
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        base: EfoldBlockEnv = self.env.unwrapped  # type: ignore[assignment]
        if seed is not None:
            base.np_random  # noqa: B018 -- make sure the generator exists before seeding below
        options = dict(options or {})
        if self.human_goals and "goal_source" not in options:
            if seed is not None:
                base.reset(seed=seed)  # seed the generator first
                seed = None
            # the fraction's draw only when there is a mix, so runs at 1.0 keep their random stream
            horizon = (base.max_steps or 1000) + 1
            if self.recovery_fraction > 0.0 and base.np_random.random() < self.recovery_fraction:
                i = int(base.np_random.integers(len(self.recovery)))
                goal_seed = int(base.np_random.integers(2**31 - 1))
                start = float(wrap_angle(self.recovery.goal[i]))  # in the generator's (-pi, pi]
                options["initial_state"] = self.recovery.state(i)
                options["goal_source"] = goals_mod.HumanLike(
                    goal_seed, horizon=horizon, max_speed=self.max_speed, start=start
                )
            elif self.human_fraction >= 1.0 or base.np_random.random() < self.human_fraction:
                goal_seed = int(base.np_random.integers(2**31 - 1))
                options["goal_source"] = goals_mod.HumanLike(goal_seed, horizon=horizon, max_speed=self.max_speed)
            elif self.jump_fraction > 0.0 and base.np_random.random() < self.jump_fraction:  # no draw at 0.0
                options["goal_source"] = held_jumps(int(base.np_random.integers(2**31 - 1)), horizon)
            # otherwise: upstream's held goal this episode
        obs, info = self.env.reset(seed=seed, options=options)
        return self._clip(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._clip(obs), reward, terminated, truncated, info


class EfoldDDPG(DDPG):
    """SB3 DDPG with the pieces of the paper's recipe SB3 lacks.

    * ``random_eps``: probability of replacing the (noisy) action by a uniform random one;
    * ``action_l2``: weight of ``mean(a^2)`` in the actor loss;
    * ``q_clip``: ``(low, high)`` clip of the critic's TD target (the return range);
    * target networks soft-updated **once per** :meth:`train` **call** (one cycle),
      with ``tau = 1 - polyak``, instead of after every gradient step;
    * :meth:`predict` (the rollout's action selection) runs the actor in NumPy on a float32 copy of its weights,
      refreshed after every :meth:`train` call: the same actions (to float32 rounding) without SB3's per-call
      torch overhead, which cost about as much as the physics step (see ``python -m efold_lib bench``).
    """

    def __init__(
        self,
        *args: Any,
        random_eps: float = 0.3,
        action_l2: float = 1.0,
        q_clip: tuple[float, float] = (-math.inf, math.inf),
        **kwargs: Any,
    ) -> None:
        self.random_eps = float(random_eps)
        self.action_l2 = float(action_l2)
        self.q_clip = (float(q_clip[0]), float(q_clip[1]))
        super().__init__(*args, **kwargs)
        self._eps_rng = np.random.default_rng(self.seed)
        self.last_losses: dict[str, float] = {}
        self._np_actor: list[tuple[str, Any, Any]] | None = None
        self._np_actor_version = -1
        self.collector: Any = None
        """A :class:`efold_lib.training.collector.RolloutCollector` (``TrainConfig.collector = "process"``): the
        cycles come from its worker process, one ahead; ``None``: SB3's rollouts in this process."""

    def _numpy_actor(self) -> list[tuple[str, Any, Any]] | None:
        """The actor's layers as NumPy arrays (``None`` if its layout is not Linear/ReLU/Tanh); cached per update."""
        if self._np_actor is not None and self._np_actor_version == self._n_updates:
            return self._np_actor
        fe = self.actor.features_extractor
        if not isinstance(fe, ObsGoalExtractor):
            return None
        layers: list[tuple[str, Any, Any]] = []
        for m in self.actor.mu:
            if isinstance(m, th.nn.Linear):
                w = fe.folded(m.weight) if not layers else m.weight  # the extractor's input gain, in the first layer
                layers.append(
                    (
                        "linear",
                        w.detach().cpu().numpy().T.astype(np.float32).copy(),
                        m.bias.detach().cpu().numpy().astype(np.float32).copy(),
                    )
                )
            elif isinstance(m, th.nn.ReLU):
                layers.append(("relu", None, None))
            elif isinstance(m, th.nn.Tanh):
                layers.append(("tanh", None, None))
            else:
                return None
        self._np_actor, self._np_actor_version = layers, self._n_updates
        return layers

    def invalidate_numpy_actor(self) -> None:
        """Forget the NumPy copy of the actor (call after loading weights by hand)."""
        self._np_actor = None

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        layers = self._numpy_actor() if isinstance(observation, dict) else None
        if layers is None or np.ndim(observation.get("observation")) != 2:
            return super().predict(observation, state, episode_start, deterministic)
        x = np.concatenate([observation["observation"], observation["desired_goal"]], axis=-1).astype(np.float32)
        for kind, w, b in layers:
            if kind == "linear":
                x = x @ w + b
            elif kind == "relu":
                np.maximum(x, 0.0, out=x)
            else:
                np.tanh(x, out=x)
        return self.policy.unscale_action(x), state

    def collect_rollouts(self, env: Any, callback: Any, train_freq: Any, replay_buffer: Any, *args: Any, **kwargs: Any):
        """SB3's rollouts, or with :attr:`collector` the next cycle from its worker: its ``replay_buffer.add`` calls
        replayed in order, its normaliser statistics taken, the counters advanced; then the cycle after is started
        with the current actor, to run while this process trains."""
        if self.collector is None:
            return super().collect_rollouts(env, callback, train_freq, replay_buffer, *args, **kwargs)
        from stable_baselines3.common.type_aliases import RolloutReturn

        callback.on_rollout_start()
        cycle = self.collector.take()
        for row in cycle["adds"]:
            replay_buffer.add(*row)
        if self._vec_normalize_env is not None:
            self._vec_normalize_env.obs_rms = cycle["obs_rms"]
        self.num_timesteps += cycle["steps"]
        self._episode_num += cycle["episodes"]
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        self.collector.prefetch()
        continue_training = bool(callback.on_step())
        callback.on_rollout_end()
        return RolloutReturn(cycle["steps"], cycle["episodes"], continue_training)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "collector"]

    def close_collector(self) -> None:
        """Stop the rollout collector's worker (if any); a later cycle starts a new one."""
        if self.collector is not None:
            self.collector.close()

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        if self.num_timesteps >= learning_starts and self.random_eps > 0:
            pick = self._eps_rng.random(n_envs) < self.random_eps
            if pick.any():
                rand = self._eps_rng.uniform(-1.0, 1.0, size=(int(pick.sum()), buffer_action.shape[-1]))
                buffer_action = buffer_action.copy()
                buffer_action[pick] = rand
                action = self.policy.unscale_action(buffer_action)
        return action, buffer_action

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self._np_actor = None  # the weights change: refresh the NumPy copy at the next predict
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses = [], []
        lo, hi = self.q_clip
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            with th.no_grad():
                next_q = self.critic_target(data.next_observations, self.actor_target(data.next_observations))[0]
                target = data.rewards + (1 - data.dones) * self.gamma * next_q
                target = target.clamp(lo, hi)
            q = self.critic(data.observations, data.actions)[0]
            critic_loss = F.mse_loss(q, target)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            pi = self.actor(data.observations)
            actor_loss = -self.critic.q1_forward(data.observations, pi).mean() + self.action_l2 * pi.pow(2).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            critic_losses.append(critic_loss.item())
            actor_losses.append(actor_loss.item())
        if gradient_steps > 0:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            self.last_losses = {
                "actor_loss": float(np.mean(actor_losses)),
                "critic_loss": float(np.mean(critic_losses)),
            }
            self.logger.record("train/actor_loss", self.last_losses["actor_loss"])
            self.logger.record("train/critic_loss", self.last_losses["critic_loss"])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")


def _tqc_class() -> type:
    from sb3_contrib import TQC

    return TQC


ALGOS = {"ddpg": lambda: EfoldDDPG, "sac": lambda: SAC, "tqc": _tqc_class}


class HerGoalNormalize(VecNormalize):
    """``VecNormalize`` whose ``desired_goal`` statistics also take in the achieved goals, ``achieved_weight`` times
    each (``her_k``): the mix of goals HER's ``future`` sampling feeds the networks (``k`` relabelled achieved goals
    per desired one), as the public implementation's goal normaliser. Everything else is SB3's."""

    def __init__(self, venv: Any, achieved_weight: int = 4, **kwargs: Any) -> None:
        super().__init__(venv, **kwargs)
        self.achieved_weight = int(achieved_weight)

    def _update_goal_stats(self) -> None:
        obs = self.old_obs  # the raw observation SB3 just took its statistics from
        if self.training and self.norm_obs and self.achieved_weight > 0 and isinstance(obs, dict):
            ag = np.asarray(obs["achieved_goal"], dtype=np.float64)
            self.obs_rms["desired_goal"].update(np.repeat(ag, self.achieved_weight, axis=0))

    def step_wait(self) -> Any:
        out = super().step_wait()
        self._update_goal_stats()
        return out

    def reset(self) -> Any:
        out = super().reset()
        self._update_goal_stats()
        return out


class GoalMotionHerReplayBuffer(EfoldHerReplayBuffer):
    """HER ``future`` relabelling with a goal that **moves**: the block's own path, a few steps ahead.

    SB3's HER gives a relabelled transition ``(s_t, a_t, s_t+1)`` one frozen goal, the pose the block reached after
    some later step ``j`` of the episode, in both ``s_t`` and ``s_t+1``. With the goal's rate as an input
    (``goal_rate``) that goal carries the block's rate at ``j`` while it does not move: four relabelled goals in
    five would teach the networks that the rate says nothing about where the goal goes next, which is the one thing
    an anticipating policy must learn from it.

    Here the goal of ``s_t`` is the achieved goal after step ``j`` (as SB3's), and the goal of ``s_t+1`` is the
    achieved goal after step ``j + 1`` (the same one at the episode's last step). So the relabelled goal follows the
    block's own later path, ``j - t`` steps ahead, and moves at the rate it carries. The reward is SB3's: the pose
    reached after ``a_t`` against the goal of ``s_t``, as :meth:`efold_lib.env.EfoldBlockEnv.step` scores a real
    transition of a moving goal. Only ``goal_selection_strategy="future"`` is supported; real transitions are
    unchanged. ``TrainConfig.her_goal_motion`` selects it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.goal_selection_strategy.name != "FUTURE":
            raise ValueError("GoalMotionHerReplayBuffer relabels with the 'future' strategy only")

    def _get_virtual_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        samples = super()._get_virtual_samples(batch_indices, env_indices, env)  # calls _sample_goals once
        assert self.last_draw is not None
        goals = self.next_observations["achieved_goal"][self.episode_rows(self.last_draw, 1), env_indices]
        if env is not None and env.norm_obs and "desired_goal" in env.norm_obs_keys:  # as VecNormalize does the key
            goals = env._normalize_obs(goals, env.obs_rms["desired_goal"]).astype(np.float32)
        samples.next_observations["desired_goal"] = self.to_torch(goals)  # type: ignore[index]
        return samples
