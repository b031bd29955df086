"""Human-offline training: DDPG + Hindsight Experience Replay on human-like goal trajectories.

The paper's recipe (EFOLD section III.C, with the hyper-parameters of the public
PyTorch HER implementation the authors built on), on stable-baselines3:

* SB3 ``DDPG`` + ``HerReplayBuffer`` (``future``, k = 4), 3 x 256 ReLU actor and
  critic, tanh actions, Adam 1e-3, batch 256, buffer 1e6, gamma 0.98;
* an *epoch* is 50 cycles; a cycle is 2 episodes followed by 40 gradient steps
  and **one** soft target update with polyak 0.95 (:class:`EfoldDDPG`);
* exploration: Gaussian action noise 0.2 plus, with probability 0.3, a uniform
  random action (:class:`EfoldDDPG`);
* actor loss ``-Q + 1.0 * mean(a^2)`` (action L2), critic target clipped to
  ``[-1/(1-gamma), 0]`` for both rewards, as the public implementation does
  (``TrainConfig.target_clip``; the first dense run used the dense reward's
  own range, ``[-157, 50]``, and its critic drifted to Q = +28);
* inputs: raw observation and goal clipped to +-200, normalised by running
  mean/std and clipped to +-5 (``VecNormalize`` on ``observation`` and
  ``desired_goal``); the networks see only ``[observation, desired_goal]``
  (68 inputs, :class:`ObsGoalExtractor`), never the achieved goal. The goal's
  statistics are those of the goals the networks train on, HER's relabelled
  achieved goals included, as the public implementation's goal normaliser
  (:class:`HerGoalNormalize`, ``TrainConfig.goal_stats``);
* episodes of 100 steps with a random initial block pose and goals from
  :class:`efold_lib.goals.HumanLike` (the goal moves during the episode).

At the end of every ``eval_every`` epochs the run records the paper's
validation (:func:`efold_lib.evaluate.sequential_validation`) and upstream's
standard single-goal success to ``progress.csv``, exports the policy as
safetensors, and writes an atomic checkpoint (the previous one is kept) that
``train`` resumes from.

``algo="tqc"`` or ``"sac"`` swaps in sb3-contrib's TQC / SB3's SAC with the same
inputs, HER and update ratio (their own target updates and entropy tuning).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC, HerReplayBuffer
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from efold_lib import goals as goals_mod
from efold_lib.env import EfoldBlockEnv, make_env
from efold_lib.paths import POLICIES_DIR, TRAINING_DIR
from efold_lib.validator import AsyncValidator, validation_numbers

CHECKPOINT = "checkpoint.pt"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"
PROGRESS = "progress.csv"
TARGET_CLIPS: tuple[str, ...] = ("recipe", "reward_range")
GOAL_STATS: tuple[str, ...] = ("her", "desired")
REPLAY = "replay_buffer.npz"
TOP = "top"
PENDING = "pending"
"""Policies exported for the asynchronous validator, removed when their row is written."""
STOP = "STOP"
"""A file of this name in a run folder ends the stage cleanly after the current epoch (checkpoint and replay buffer
written, as when ``max_minutes`` runs out): ``touch runs/<run>/STOP``."""
"""The replay buffer at the end of a stage (plain NumPy arrays, loaded with ``allow_pickle=False``); never shipped."""
PROGRESS_FIELDS = [
    "epoch",
    "env_steps",
    "gradient_steps",
    "wall_clock_s",
    "success_01",
    "success_005",
    "drops",
    "standard_success",
    "standard_drops",
    "actor_loss",
    "critic_loss",
    "env_steps_per_s",
    "learner",
    "validator_note",
]


@dataclass
class TrainConfig:
    """Every setting of a training run (saved in the checkpoint and the shipped policy's sidecar)."""

    reward: str = "dense"
    """``"dense"`` or ``"sparse"``: the paper's two rewards (:mod:`efold_lib.env`)."""
    algo: str = "ddpg"
    """``"ddpg"`` (the paper's method) or ``"tqc"`` / ``"sac"`` (stronger recipes)."""
    seed: int = 0
    """Seed of the networks, the exploration and the environment."""
    epochs: int = 200
    """Epochs to train (the paper: 200)."""
    cycles_per_epoch: int = 50
    """Cycles per epoch (the paper: 50)."""
    episodes_per_cycle: int = 2
    """Episodes collected per cycle (the paper: 2 per worker)."""
    gradient_steps_per_cycle: int = 40
    """Gradient steps after each cycle (the paper: 40)."""
    episode_steps: int = 100
    """Control steps per training episode (0.04 s each)."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer sizes of actor and critic."""
    learning_rate: float = 1e-3
    """Adam learning rate of actor and critic."""
    batch_size: int = 256
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions."""
    gamma: float = 0.98
    """Discount factor."""
    polyak: float = 0.95
    """Target networks: ``target <- polyak * target + (1 - polyak) * online``, once per cycle (DDPG)."""
    action_noise: float = 0.2
    """Std of the Gaussian exploration noise (actions in [-1, 1])."""
    random_eps: float = 0.3
    """Probability of a uniform random action instead of the noisy policy action."""
    action_l2: float = 1.0
    """Weight of the actor's ``mean(a^2)`` penalty (the public HER recipe's ``action_l2``; actions in [-1, 1]).
    Larger values trade tracking speed for fewer saturated commands and less energy; a resume may change it."""
    her_k: int = 4
    """Relabelled goals per real transition (HER ``future``)."""
    clip_obs: float = 200.0
    """Raw observation and goal clip before normalisation."""
    clip_norm: float = 5.0
    """Clip of the normalised inputs."""
    learning_starts: int = 1000
    """Env steps collected before the first gradient step (also after a resume that could not restore the buffer)."""
    target_clip: str = "recipe"
    """Clip of the critic's TD target: ``"recipe"`` = ``[-1/(1-gamma), 0]`` as the public HER implementation
    does for every reward (``clip_return``, ``clip_pos_returns``); ``"reward_range"`` = the discounted range of the
    reward, ``[r_min, r_max] / (1-gamma)`` (``[-157, 50]`` for the dense reward), what runs before this field used."""
    dense_scale: float = 1.0
    """``k`` of the dense reward ``-k d + r_b`` (:class:`efold_lib.env.EfoldBlockEnv`); ``1/pi`` with
    ``dense_bonus = 0`` keeps every return inside the recipe's clip ``[-1/(1-gamma), 0]``."""
    dense_bonus: float = 1.0
    """``r_b`` of the dense reward, paid while the error is under 0.05 rad."""
    goal_stats: str = "her"
    """Statistics of the goal normaliser: ``"her"`` = the goals the networks train on, a mix of ``her_k`` achieved
    goals (HER's relabelled goals) per desired goal, as the public implementation's normaliser, which it updates
    with the relabelled goals of each stored episode; ``"desired"`` = the desired goals only (SB3's ``VecNormalize``,
    what runs before this field used). With ``"desired"`` the goal quaternion's x and y, always 0 in a desired
    z-rotation goal, get a std of 1e-4, so a relabelled goal's small tilt reads as +-5 (the clip) and the networks
    can tell relabelled goals from real ones by those two inputs alone."""
    drop_fails: bool = True
    """Score a dropped block (its centre below the env's ``drop_height``) as a failure for every goal, HER's
    relabelled goals included (:class:`efold_lib.env.EfoldBlockEnv` ``drop_fails``). Training episodes go on after a
    drop; without this (upstream's reward, what runs before this field used) a block lying still on the floor
    achieves every goal HER relabels from its pose, so after a drop the relabelled transitions earn 0 (sparse: success)
    for the rest of the episode, and dropping the block is a way to collect reward."""
    sparse_threshold: float = 0.1
    """Rotation error (rad) under which the sparse reward pays 0 instead of -1 (:class:`efold_lib.env.EfoldBlockEnv`
    ``sparse_threshold``); 0.1 is upstream's and the paper's. The validation still records success at 0.1 and 0.05
    rad whatever this is. A run resumed with another value re-scores the restored replay buffer's stored rewards
    (:func:`rescore_replay_buffer`), so no transition keeps the old reward."""
    keep_buffer: bool = True
    """Write the replay buffer next to the checkpoint at the end of each stage (``replay_buffer.npz``, about
    1.3 kB per transition) and restore it on resume, so a staged run does not restart from an empty buffer."""
    keep_top: int = 5
    """Keep the exported policies of this many best-validated epochs in ``top/epoch_NNNN`` of the run folder (0: none),
    so the final pick can be re-validated on a held-out selection set (:func:`efold_lib.evaluate.rank_policies`)
    instead of trusting the single noisy maximum of the training validation."""
    human_goals: bool = True
    """Draw each episode's goal trajectory from :class:`efold_lib.goals.HumanLike` (else upstream's held goal)."""
    human_fraction: float = 1.0
    """With ``human_goals``: the fraction of training episodes that get a human-like moving goal; the others get
    upstream's one held goal (``train --goals mixed --human-fraction F``). 1.0 is the paper's curriculum. A mix keeps
    the held-goal skill the validation measures while the moving goals teach tracking (the sinusoid protocol)."""
    human_max_speed: float = 2.0
    """Maximum goal speed of the human-like generator (rad/s; ``train --human-max-speed``). The default 2.0 is below
    the fastest sinusoid of the metrics protocol, ``alpha * omega * 25 Hz`` = 2.5 rad/s at (1 rad, 0.1 rad/step), so a
    policy trained at 2.0 never saw a goal that fast; 3.0 covers every protocol condition."""
    eval_every: int = 1
    """Run the validation every this many epochs (the paper: 1)."""
    val_trials: int = 50
    """Trials of the sequential-goal validation (the paper: 50)."""
    val_standard_episodes: int = 50
    """Standard single-goal episodes evaluated alongside."""
    val_seed: int = 10_000
    """First seed of the (fixed) validation trials."""
    n_envs: int = 1
    """Environments stepped in parallel (``SubprocVecEnv``, one process each; 1: in-process ``DummyVecEnv``). The
    cycle's ``episodes_per_cycle`` episodes are shared out among them, like the paper's MPI workers."""
    threads: int = 1
    """torch threads of this run (two runs fill a 2-core machine)."""
    precision: str = "fp32"
    """Arithmetic of the DDPG learner: ``"fp32"``, or ``"bf16"`` autocast for the matrix products on CPUs with bf16
    matrix units (weights, Adam state, targets and losses stay fp32; :mod:`efold_lib.learner`). Without such units a
    run falls back to fp32 with one printed line."""
    compile: bool = True
    """Compile the DDPG gradient step with ``torch.compile`` (:class:`efold_lib.learner.CompiledEfoldDDPG`; a compile
    failure falls back to eager with one printed line). ``False`` with ``precision="fp32"`` is the eager learner of
    :class:`EfoldDDPG`, the path every run before this field used."""
    async_validation: bool = False
    """Validate each epoch's exported actor in a second process (:class:`efold_lib.validator.AsyncValidator`) while
    training goes on, instead of stopping for it. Helps one run's wall clock on a machine with a free core; with two
    runs already filling both cores it only moves the same core-seconds around."""
    recipe: str = ""
    """The recipe file this run was made from (:mod:`efold_lib.recipes`; ``""``: settings given by hand). It names
    the run folder, the curve and the policy (:func:`run_name`)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """The settings given on the command line over the recipe's (field -> value), recorded in the curve's name
    (:func:`run_name`, except :data:`OPERATIONAL` ones) and in every sidecar."""

    @property
    def steps_per_epoch(self) -> int:
        return self.cycles_per_epoch * self.episodes_per_cycle * self.episode_steps

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        # a run saved before the field: what it was trained with (for sparse the two clips are the same)
        kw.setdefault("target_clip", "recipe" if kw.get("reward") == "sparse" else "reward_range")
        kw.setdefault("goal_stats", "desired")
        kw.setdefault("drop_fails", False)
        kw.setdefault("compile", False)  # runs before the compiled learner used the eager one
        if "hidden" in kw:
            kw["hidden"] = tuple(kw["hidden"])
        return cls(**kw)

    def validate(self) -> None:
        if self.reward not in ("dense", "sparse"):
            raise ValueError(f"reward must be dense or sparse, got {self.reward!r}")
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {self.algo!r}")
        for name in ("epochs", "cycles_per_epoch", "episodes_per_cycle", "episode_steps", "batch_size", "eval_every",
                     "n_envs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.target_clip not in TARGET_CLIPS:
            raise ValueError(f"target_clip must be one of {', '.join(TARGET_CLIPS)}, got {self.target_clip!r}")
        if not (isinstance(self.sparse_threshold, (int, float)) and 0.0 < float(self.sparse_threshold) < math.pi):
            raise ValueError(f"sparse_threshold must be a number in (0, pi) rad, got {self.sparse_threshold!r}")
        if not (isinstance(self.human_fraction, (int, float)) and 0.0 <= float(self.human_fraction) <= 1.0):
            raise ValueError(f"human_fraction must be a number in [0, 1], got {self.human_fraction!r}")
        if not (isinstance(self.human_max_speed, (int, float)) and not isinstance(self.human_max_speed, bool)
                and math.isfinite(self.human_max_speed) and 0.0 < float(self.human_max_speed) <= 20.0):
            raise ValueError(f"human_max_speed must be a number in (0, 20] rad/s, got {self.human_max_speed!r}")
        if not isinstance(self.drop_fails, bool):
            raise ValueError(f"drop_fails must be True or False, got {self.drop_fails!r}")
        if self.goal_stats not in GOAL_STATS:
            raise ValueError(f"goal_stats must be one of {', '.join(GOAL_STATS)}, got {self.goal_stats!r}")
        if not (math.isfinite(self.dense_scale) and self.dense_scale > 0 and math.isfinite(self.dense_bonus)):
            raise ValueError(f"dense_scale must be finite and > 0 and dense_bonus finite, got {self.dense_scale!r}, "
                             f"{self.dense_bonus!r}")
        if not (isinstance(self.action_l2, (int, float)) and not isinstance(self.action_l2, bool)
                and math.isfinite(self.action_l2) and self.action_l2 >= 0):
            raise ValueError(f"action_l2 must be a finite number >= 0, got {self.action_l2!r}")
        for name in ("learning_rate", "gamma", "polyak"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {self.precision!r}")
        for name in ("compile", "async_validation"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.recipe, str) or not re.fullmatch(r"[a-z0-9][a-z0-9._-]*|", self.recipe):
            raise ValueError(f"recipe must be a lower-case name of letters, digits, '.', '_' or '-', got "
                             f"{self.recipe!r}")
        if self.episodes_per_cycle % self.n_envs:
            raise ValueError(f"episodes_per_cycle ({self.episodes_per_cycle}) must be a multiple of n_envs "
                             f"({self.n_envs})")


# ---------------------------------------------------------------------------- SB3 extensions
class ObsGoalExtractor(BaseFeaturesExtractor):
    """Feeds ``[observation, desired_goal]`` (61 + 7 = 68 inputs, the paper's layout); drops ``achieved_goal``."""

    def __init__(self, observation_space: spaces.Dict) -> None:
        dim = observation_space["observation"].shape[0] + observation_space["desired_goal"].shape[0]
        super().__init__(observation_space, features_dim=dim)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([observations["observation"], observations["desired_goal"]], dim=-1)


class HumanGoalCurriculum(gymnasium.Wrapper):
    """Training-time wrapper: human-like moving goals per episode and the raw +-``clip_obs`` input clip.

    Each reset draws a :class:`efold_lib.goals.HumanLike` trajectory seeded from the
    environment's own generator (so a seeded run is reproducible) and a random
    initial pose (upstream's uniform draw). With ``human_fraction < 1`` each episode
    gets the moving goal with that probability (drawn from the same generator) and
    upstream's held goal otherwise.
    """

    def __init__(self, env: EfoldBlockEnv, human_goals: bool = True, max_speed: float = 2.0, clip_obs: float = 200.0,
                 human_fraction: float = 1.0):
        super().__init__(env)
        self.human_goals = human_goals
        self.human_fraction = float(human_fraction)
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
            if self.human_fraction >= 1.0 or base.np_random.random() < self.human_fraction:
                horizon = (base.max_steps or 1000) + 1
                goal_seed = int(base.np_random.integers(2**31 - 1))
                options["goal_source"] = goals_mod.HumanLike(goal_seed, horizon=horizon, max_speed=self.max_speed)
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

    def __init__(self, *args: Any, random_eps: float = 0.3, action_l2: float = 1.0,
                 q_clip: tuple[float, float] = (-math.inf, math.inf), **kwargs: Any) -> None:
        self.random_eps = float(random_eps)
        self.action_l2 = float(action_l2)
        self.q_clip = (float(q_clip[0]), float(q_clip[1]))
        super().__init__(*args, **kwargs)
        self._eps_rng = np.random.default_rng(self.seed)
        self.last_losses: dict[str, float] = {}
        self._np_actor: list[tuple[str, Any, Any]] | None = None
        self._np_actor_version = -1

    def _numpy_actor(self) -> list[tuple[str, Any, Any]] | None:
        """The actor's layers as NumPy arrays (``None`` if its layout is not Linear/ReLU/Tanh); cached per update."""
        if self._np_actor is not None and self._np_actor_version == self._n_updates:
            return self._np_actor
        layers: list[tuple[str, Any, Any]] = []
        for m in self.actor.mu:
            if isinstance(m, th.nn.Linear):
                layers.append(("linear", m.weight.detach().cpu().numpy().T.astype(np.float32).copy(),
                               m.bias.detach().cpu().numpy().astype(np.float32).copy()))
            elif isinstance(m, th.nn.ReLU):
                layers.append(("relu", None, None))
            elif isinstance(m, th.nn.Tanh):
                layers.append(("tanh", None, None))
            else:
                return None
        if not isinstance(self.actor.features_extractor, ObsGoalExtractor):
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
            self.last_losses = {"actor_loss": float(np.mean(actor_losses)), "critic_loss": float(np.mean(critic_losses))}
            self.logger.record("train/actor_loss", self.last_losses["actor_loss"])
            self.logger.record("train/critic_loss", self.last_losses["critic_loss"])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")


def _tqc_class() -> type:
    from sb3_contrib import TQC

    return TQC


ALGOS = {"ddpg": lambda: EfoldDDPG, "sac": lambda: SAC, "tqc": _tqc_class}


# ---------------------------------------------------------------------------- building a run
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


def make_vec_env(cfg: TrainConfig) -> VecNormalize:
    """The training environment: EfoldBlockEnv + curriculum, in a normalising VecEnv."""

    def thunk() -> gymnasium.Env:
        env = make_env(reward=cfg.reward, max_steps=cfg.episode_steps, terminate_on_drop=False,
                       **reward_kwargs(cfg))
        return HumanGoalCurriculum(env, cfg.human_goals, cfg.human_max_speed, cfg.clip_obs, cfg.human_fraction)

    if cfg.n_envs > 1:
        from stable_baselines3.common.vec_env import SubprocVecEnv

        venv: Any = SubprocVecEnv([thunk] * int(cfg.n_envs), start_method="spawn")
    else:
        venv = DummyVecEnv([thunk])
    venv.seed(cfg.seed)
    kw: dict[str, Any] = dict(norm_obs=True, norm_reward=False, clip_obs=cfg.clip_norm, gamma=cfg.gamma,
                              norm_obs_keys=["observation", "desired_goal"])
    if cfg.goal_stats == "her":
        return HerGoalNormalize(venv, achieved_weight=cfg.her_k, **kw)
    return VecNormalize(venv, **kw)


def reward_kwargs(cfg: TrainConfig) -> dict[str, float]:
    """The environment's reward settings of ``cfg`` (``dense_scale``, ``dense_bonus``, ``drop_fails``,
    ``sparse_threshold``)."""
    return {"dense_scale": float(cfg.dense_scale), "dense_bonus": float(cfg.dense_bonus),
            "drop_fails": bool(cfg.drop_fails), "sparse_threshold": float(cfg.sparse_threshold)}


def q_clip_for(cfg: TrainConfig, env: EfoldBlockEnv) -> tuple[float, float]:
    """The critic target's clip (see :attr:`TrainConfig.target_clip`)."""
    if cfg.target_clip == "recipe":
        return (-1.0 / (1.0 - cfg.gamma), 0.0)
    lo, hi = env.reward_range
    return (lo / (1.0 - cfg.gamma), hi / (1.0 - cfg.gamma))


def build_model(cfg: TrainConfig, venv: VecNormalize) -> Any:
    """An SB3 model for ``cfg`` on ``venv`` (HER, the 68-input extractor, the paper's update ratio)."""
    cls = ALGOS[cfg.algo]()
    common: dict[str, Any] = dict(
        policy="MultiInputPolicy",
        env=venv,
        learning_rate=cfg.learning_rate,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        # one cycle = episodes_per_cycle episodes; with several envs SB3 counts vector steps (episodes have a fixed
        # length, so the envs finish theirs together)
        train_freq=((cfg.episodes_per_cycle, "episode") if cfg.n_envs == 1
                    else (cfg.episode_steps * cfg.episodes_per_cycle // cfg.n_envs, "step")),
        gradient_steps=cfg.gradient_steps_per_cycle,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=cfg.her_k, goal_selection_strategy="future"),
        policy_kwargs=dict(net_arch=list(cfg.hidden), features_extractor_class=ObsGoalExtractor),
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    if cfg.algo == "ddpg":
        # the reward's range, from a local env (the training env may be remote)
        base = make_env(reward=cfg.reward, max_steps=cfg.episode_steps, **reward_kwargs(cfg))
        q_clip = q_clip_for(cfg, base)
        base.close()
        n_act = venv.action_space.shape[0]
        extra: dict[str, Any] = {}
        if cfg.compile or cfg.precision != "fp32":
            from efold_lib.learner import CompiledEfoldDDPG, resolve_precision

            cls = CompiledEfoldDDPG
            extra = dict(precision=resolve_precision(cfg.precision), compile=cfg.compile)
        return cls(
            **common,
            **extra,
            tau=1.0 - cfg.polyak,
            action_noise=NormalActionNoise(np.zeros(n_act), cfg.action_noise * np.ones(n_act)),
            random_eps=cfg.random_eps,
            action_l2=cfg.action_l2,
            q_clip=q_clip,
        )
    return cls(**common, tau=0.005)


def export_policy(model: Any, venv: VecNormalize, cfg: TrainConfig) -> Any:
    """The model's deterministic actor as an :class:`efold_lib.policies.NormalizedMLPPolicy` (no SB3 needed to run it)."""
    from efold_lib.policies import MLPActor, NormalizedMLPPolicy

    actor = model.actor
    if hasattr(actor, "latent_pi"):  # SAC / TQC: tanh(mu(latent_pi(x))) is the deterministic action
        layers = [m for m in actor.latent_pi if isinstance(m, th.nn.Linear)] + [actor.mu]
    else:  # DDPG / TD3: mu = Linear, ReLU, ..., Linear, Tanh
        layers = [m for m in actor.mu if isinstance(m, th.nn.Linear)]
    net = MLPActor(layers[0].in_features, layers[-1].out_features, hidden=[m.out_features for m in layers[:-1]])
    with th.no_grad():
        for dst, src in zip(net.layers(), layers):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
    rms_o, rms_g = venv.obs_rms["observation"], venv.obs_rms["desired_goal"]
    eps = venv.epsilon
    return NormalizedMLPPolicy(
        net, o_mean=rms_o.mean, o_std=np.sqrt(rms_o.var + eps), g_mean=rms_g.mean, g_std=np.sqrt(rms_g.var + eps),
        clip_obs=cfg.clip_obs, clip_range=cfg.clip_norm, backend="numpy", name=f"{cfg.algo}-{cfg.reward}-seed{cfg.seed}",
    )


# ---------------------------------------------------------------------------- checkpoints
def _atomic_write(path: Path, write: Any) -> None:
    """``write(file)`` into a temp file next to ``path``, fsync, then rename over ``path``: never a partial file."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    _atomic_write(path, lambda f: th.save(obj, f))


def payload_digest(payload: dict[str, Any]) -> str:
    """SHA-256 over a checkpoint payload's content (keys, strings, numbers and tensor bytes, in sorted key order),
    without its own ``"sha256"`` entry: a flipped bit or an edited tensor changes it."""
    import hashlib

    h = hashlib.sha256()

    def feed(x: Any) -> None:
        if isinstance(x, dict):
            for k in sorted(x, key=str):
                if k in ("sha256", "path"):
                    continue
                h.update(b"k" + str(k).encode())
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            h.update(b"l%d" % len(x))
            for v in x:
                feed(v)
        elif isinstance(x, th.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"t{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).numpy().tobytes())
        else:
            h.update(b"v" + repr(x).encode())

    feed(payload)
    return h.hexdigest()


class CheckpointError(ValueError):
    """A training checkpoint is truncated, foreign or fails its SHA-256 check."""


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load one training checkpoint weights-only (no code in the file runs) and verify its SHA-256.

    Raises :class:`CheckpointError` with the reason (unreadable or truncated, not an efold checkpoint, SHA-256
    mismatch). Checkpoints written before the digest existed load with ``payload["sha256"] = None``.
    """
    path = Path(path)
    try:
        payload = th.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # truncated, foreign, or a pickle that wants to run code
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(f"{path}: cannot be loaded weights-only ({type(exc).__name__}: {first[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != "efold-checkpoint-1":
        raise CheckpointError(f"{path}: not an efold checkpoint")
    want = payload.get("sha256")
    if want is not None:
        got = payload_digest(payload)
        if got != want:
            raise CheckpointError(f"{path}: SHA-256 mismatch (recorded {want[:16]}..., content {got[:16]}...): "
                                  "the file was modified or corrupted")
    else:
        payload["sha256"] = None
    payload["path"] = str(path)
    return payload


def save_checkpoint(run_dir: Path, model: Any, venv: VecNormalize, cfg: TrainConfig, state: dict[str, Any]) -> Path:
    """Write ``checkpoint.pt`` atomically; the previous one is kept as ``checkpoint.prev.pt``.

    Order of operations, so that a kill at any point leaves a loadable checkpoint: the new payload goes to a temp
    file (fsync), the current checkpoint is hard-linked (or copied) to ``checkpoint.prev.pt`` through a temp name
    and an atomic rename, and only then the temp file is renamed over ``checkpoint.pt``. There is no moment
    without a complete ``checkpoint.pt`` or ``checkpoint.prev.pt``. The payload records the SHA-256 of its
    content (:func:`payload_digest`), checked on load. It holds only tensors, numbers and strings, so it loads
    with ``torch.load(weights_only=True)``.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": "efold-checkpoint-1",
        "config": json.dumps(cfg.to_json()),
        "state": json.dumps(state),
        "policy": model.policy.state_dict(),
        "optimizers": {
            name: opt.state_dict()
            for name, opt in _optimizers(model).items()
        },
        "vecnorm": {
            key: {"mean": th.as_tensor(rms.mean), "var": th.as_tensor(rms.var), "count": float(rms.count)}
            for key, rms in venv.obs_rms.items()
        },
    }
    payload["sha256"] = payload_digest(payload)
    final = run_dir / CHECKPOINT
    tmp = run_dir / (CHECKPOINT + ".new")
    _atomic_torch_save(payload, tmp)
    if final.exists():
        prev_tmp = run_dir / (PREVIOUS_CHECKPOINT + ".new")
        prev_tmp.unlink(missing_ok=True)
        try:
            os.link(final, prev_tmp)
        except OSError:  # a file system without hard links
            shutil.copyfile(final, prev_tmp)
        os.replace(prev_tmp, run_dir / PREVIOUS_CHECKPOINT)
    os.replace(tmp, final)
    return final


def _optimizers(model: Any) -> dict[str, th.optim.Optimizer]:
    opts = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    if getattr(model, "ent_coef_optimizer", None) is not None:
        opts["ent_coef"] = model.ent_coef_optimizer
    return opts


def load_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest loadable checkpoint of a run (falls back to the previous one), or ``None``.

    Loads weights-only (no code in the file is executed) and checks each file's SHA-256
    (:func:`read_checkpoint`); a file that fails is reported on stdout and skipped.
    """
    for name in (CHECKPOINT, PREVIOUS_CHECKPOINT):
        path = Path(run_dir) / name
        if not path.exists():
            continue
        try:
            return read_checkpoint(path)
        except CheckpointError as exc:  # truncated, foreign or tampered: say so, try the previous one
            print(f"warning: {exc}; trying the previous checkpoint")
    return None


_BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length")


def save_replay_buffer(run_dir: Path, model: Any, env_steps: int) -> Path:
    """Write the model's (HER) replay buffer to ``run_dir/replay_buffer.npz`` atomically (temp file, fsync, rename).

    Only the filled part is written, as plain arrays (no pickle), with ``meta`` = ``[env_steps, buffer_size,
    n_envs, pos, full]`` so that :func:`load_replay_buffer` uses it only with the checkpoint of the same step.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    arrays: dict[str, np.ndarray] = {
        "meta": np.array([env_steps, buf.buffer_size, buf.n_envs, buf.pos, int(buf.full)], dtype=np.int64),
        "current_ep_start": np.asarray(buf._current_ep_start),
    }
    for key, v in buf.observations.items():
        arrays[f"obs.{key}"] = v[:n]
    for key, v in buf.next_observations.items():
        arrays[f"next.{key}"] = v[:n]
    for name in _BUFFER_ARRAYS:
        arrays[name] = getattr(buf, name)[:n]
    final = Path(run_dir) / REPLAY
    _atomic_write(final, lambda f: np.savez(f, **arrays))
    return final


def load_replay_buffer(run_dir: Path, model: Any, env_steps: int) -> int:
    """Restore ``run_dir/replay_buffer.npz`` into the model's buffer; returns the transitions restored (0: none).

    The file is used only when it was written at ``env_steps`` (the checkpoint being resumed) for a buffer of the
    same size; a stale, foreign or damaged file is reported and ignored (the run then starts with an empty buffer).
    Loads with ``allow_pickle=False``: no code in the file runs.
    """
    import zipfile

    path = Path(run_dir) / REPLAY
    if not path.exists():
        return 0
    buf = model.replay_buffer
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = [int(x) for x in z["meta"]]
            if meta[:3] != [int(env_steps), buf.buffer_size, buf.n_envs]:
                print(f"warning: {path} is from step {meta[0]} (buffer {meta[1]} x {meta[2]}), the checkpoint from "
                      f"step {env_steps}: not used, starting with an empty buffer")
                return 0
            pos, full = meta[3], bool(meta[4])
            n = buf.buffer_size if full else pos
            pairs = [(buf.observations[k], z[f"obs.{k}"]) for k in buf.observations]
            pairs += [(buf.next_observations[k], z[f"next.{k}"]) for k in buf.next_observations]
            pairs += [(getattr(buf, name), z[name]) for name in _BUFFER_ARRAYS]
            for dst, src in pairs:
                if src.shape != (n, *dst.shape[1:]):
                    raise ValueError(f"array of shape {src.shape}, expected {(n, *dst.shape[1:])}")
            for dst, src in pairs:
                dst[:n] = src
            buf._current_ep_start[:] = z["current_ep_start"]
            buf.pos, buf.full = pos, full
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        print(f"warning: {path} cannot be used ({exc}); starting with an empty buffer")
        return 0
    return n


def rescore_replay_buffer(model: Any) -> int:
    """Recompute the stored rewards of the model's replay buffer with its env's current ``compute_reward``.

    HER recomputes the reward of every relabelled sample, but a real (not relabelled) sample is scored by the reward
    stored when it was collected. After a resume that changes the reward (:func:`reward_kwargs`), this makes the
    restored transitions score as new ones would: ``r = compute_reward(next achieved goal, desired goal)``, the
    identity the env guarantees for every step. Returns how many stored rewards changed.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    if n == 0:
        return 0
    ag = buf.next_observations["achieved_goal"][:n]
    dg = buf.observations["desired_goal"][:n]
    new = np.asarray(model.get_env().env_method("compute_reward", ag, dg, None, indices=[0])[0],
                     dtype=buf.rewards.dtype).reshape(buf.rewards[:n].shape)
    changed = int(np.count_nonzero(new != buf.rewards[:n]))
    buf.rewards[:n] = new
    return changed


def restore(model: Any, venv: VecNormalize, payload: dict[str, Any]) -> dict[str, Any]:
    model.policy.load_state_dict(payload["policy"])
    if hasattr(model, "invalidate_numpy_actor"):
        model.invalidate_numpy_actor()
    for name, opt in _optimizers(model).items():
        if name in payload["optimizers"]:
            opt.load_state_dict(payload["optimizers"][name])
    for key, stats in payload["vecnorm"].items():
        rms = venv.obs_rms[key]
        rms.mean = stats["mean"].numpy().astype(np.float64)
        rms.var = stats["var"].numpy().astype(np.float64)
        rms.count = float(stats["count"])
    state = json.loads(payload["state"])
    model.num_timesteps = int(state["env_steps"])
    model._n_updates = int(state.get("gradient_steps", 0))
    return state


# ---------------------------------------------------------------------------- the loop
@dataclass
class RunResult:
    run_dir: Path
    epochs: int
    env_steps: int
    wall_clock_s: float
    last: dict[str, Any] = field(default_factory=dict)
    best: dict[str, Any] = field(default_factory=dict)


def versions() -> dict[str, str]:
    import gymnasium_robotics
    import mujoco
    import stable_baselines3

    return {
        "python": platform.python_version(),
        "torch": th.__version__,
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
        "gymnasium": gymnasium.__version__,
        "gymnasium_robotics": gymnasium_robotics.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}",
    }


def _read_progress(path: Path, upto_epoch: int) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["epoch"]) <= upto_epoch]


def _write_progress(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=PROGRESS_FIELDS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in PROGRESS_FIELDS})
    os.replace(tmp, path)


def train(cfg: TrainConfig, out_dir: str | Path, progress: bool = True, max_minutes: float | None = None,
          keep_buffer_at_end: bool = False) -> RunResult:
    """Train (or resume) one run in ``out_dir``; see the module docstring.

    ``max_minutes`` stops cleanly after the epoch that crosses that wall-clock budget (for staged runs); so does a
    :data:`STOP` file in ``out_dir``, which is removed when it is obeyed. ``keep_buffer_at_end`` writes the replay
    buffer also when ``cfg.epochs`` is reached (a recipe's stage that the next stage goes on from).
    """
    cfg.validate()
    th.set_num_threads(max(1, int(cfg.threads)))
    run_dir = Path(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    payload = load_checkpoint(run_dir)
    state: dict[str, Any] = {"epoch": 0, "env_steps": 0, "gradient_steps": 0, "wall_clock_s": 0.0, "stages": 0,
                             "best_success_01": -1.0, "buffer_losses": 0}
    if payload is not None:
        saved_cfg = TrainConfig.from_json(json.loads(payload["config"]))
        if (saved_cfg.reward, saved_cfg.algo, saved_cfg.seed) != (cfg.reward, cfg.algo, cfg.seed):
            raise ValueError(f"{run_dir} holds a run of {saved_cfg.reward}/{saved_cfg.algo}/seed {saved_cfg.seed}")
        now = cfg.to_json()
        changed = {k: (v, now[k]) for k, v in saved_cfg.to_json().items()
                   if k not in ("epochs", "threads", "overrides") and v != now[k]}
        if changed:
            print(f"note: {run_dir} resumes with changed settings: "
                  + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items()))
        saved_state = restore(model, venv, payload)
        state.update(saved_state)
        kept = load_replay_buffer(run_dir, model, state["env_steps"]) if cfg.keep_buffer else 0
        if kept and reward_kwargs(saved_cfg) != reward_kwargs(cfg):
            print(f"note: the reward changed; {rescore_replay_buffer(model)} of the {kept} restored transitions' "
                  "stored rewards re-scored")
        if "buffer_losses" not in saved_state:  # a checkpoint from before buffers were kept: every resume lost it
            state["buffer_losses"] = max(0, int(state.get("stages", 1)) - 1)
        if not kept:
            # no buffer to go on with: collect fresh data before updating again
            model.learning_starts = model.num_timesteps + cfg.learning_starts
            state["buffer_losses"] = int(state["buffer_losses"]) + 1
        print(f"resumed {run_dir} at epoch {state['epoch']} ({state['env_steps']} env steps) from {payload['path']}"
              f"; replay buffer: {f'{kept} transitions restored' if kept else 'empty'}")
    state["stages"] = int(state.get("stages", 0)) + 1
    rows = _read_progress(run_dir / PROGRESS, state["epoch"])
    (run_dir / "config.json").write_text(json.dumps(cfg.to_json(), indent=2))

    val_env = make_env(reward=cfg.reward, max_steps=300)
    std_env = make_env(reward="sparse", max_steps=100)
    validator = (AsyncValidator(cfg.reward, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed)
                 if cfg.async_validation else None)

    def finish(row: dict[str, Any], policy: Any, at: dict[str, Any]) -> None:
        """One validated epoch: its row in the curve, the latest / best / top-k policies."""
        rows.append(row)
        _write_progress(run_dir / PROGRESS, rows)
        meta = _sidecar_meta(cfg, {**at, "stages": state["stages"]}, row)
        _save_policy_dir(policy, run_dir / "policy", meta)
        if row.get("success_01", "") == "":  # the validator gave up on this epoch: nothing to rank it by
            return
        if row["success_01"] > state["best_success_01"]:
            state["best_success_01"] = row["success_01"]
            _save_policy_dir(policy, run_dir / "best", meta)
        if cfg.keep_top > 0:
            _keep_top(run_dir / TOP, policy, meta, [r for r in rows if r.get("success_01", "") != ""], cfg.keep_top)
        if bar is not None:
            bar.set_postfix(succ=f"{row['success_01']:.2f}", std=f"{row['standard_success']:.2f}", drops=row["drops"])
    start_wall = time.time() - float(state["wall_clock_s"])
    stage_start = time.time()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, initial=state["epoch"], desc=f"{cfg.algo}/{cfg.reward}/seed{cfg.seed}", unit="epoch")
    try:
        while state["epoch"] < cfg.epochs:
            t0 = time.time()
            model.learn(total_timesteps=cfg.steps_per_epoch, reset_num_timesteps=False, progress_bar=False)
            state["epoch"] += 1
            state["env_steps"] = int(model.num_timesteps)
            state["gradient_steps"] = int(model._n_updates)
            epoch_rate = cfg.steps_per_epoch / max(time.time() - t0, 1e-9)
            if state["epoch"] % cfg.eval_every == 0 or state["epoch"] == cfg.epochs:
                policy = export_policy(model, venv, cfg)
                state["wall_clock_s"] = time.time() - start_wall
                row = {
                    "epoch": state["epoch"], "env_steps": state["env_steps"], "gradient_steps": state["gradient_steps"],
                    "wall_clock_s": round(state["wall_clock_s"], 1), "env_steps_per_s": round(epoch_rate, 1),
                    "learner": learner_label(model),
                    **{k: round(v, 5) for k, v in getattr(model, "last_losses", {}).items()},
                }
                if validator is not None:
                    snap = run_dir / PENDING / f"epoch_{state['epoch']:04d}"
                    _save_policy_dir(policy, snap, {"epoch": state["epoch"], "pending_validation": True})
                    validator.submit(state["epoch"], snap, row, payload=(policy, dict(state)))
                else:
                    row.update(validation_numbers(policy, cfg.val_trials, cfg.val_standard_episodes, cfg.val_seed,
                                                  val_env, std_env))
                    finish(row, policy, dict(state))
            if validator is not None:
                for row, (policy, at) in validator.ready():
                    finish(row, policy, at)
            state["wall_clock_s"] = time.time() - start_wall
            save_checkpoint(run_dir, model, venv, cfg, state)
            if bar is not None:
                bar.update(1)
            if max_minutes is not None and time.time() - stage_start > 60.0 * max_minutes:
                print(f"stopping after epoch {state['epoch']}: the {max_minutes} min budget of this stage is spent")
                break
            if (run_dir / STOP).exists():
                (run_dir / STOP).unlink()
                print(f"stopping after epoch {state['epoch']}: {run_dir / STOP} asked for it")
                break
        if validator is not None and validator.pending:  # the stage's last epochs: their rows, then the checkpoint
            for row, (policy, at) in validator.ready(wait=True):
                finish(row, policy, at)
            save_checkpoint(run_dir, model, venv, cfg, state)
        if cfg.keep_buffer and (state["epoch"] < cfg.epochs or keep_buffer_at_end):  # a later stage goes on from it
            save_replay_buffer(run_dir, model, state["env_steps"])
    finally:
        if validator is not None:
            validator.close()
            shutil.rmtree(run_dir / PENDING, ignore_errors=True)
        if bar is not None:
            bar.close()
        val_env.close()
        std_env.close()
        venv.close()
    best = max(rows, key=lambda r: float(r["success_01"]), default={})
    return RunResult(run_dir, int(state["epoch"]), int(state["env_steps"]), float(state["wall_clock_s"]),
                     rows[-1] if rows else {}, dict(best))


# ---------------------------------------------------------------------------- sweeps
def _sweep_job(cfg_json: dict[str, Any], out: str, max_minutes: float | None) -> dict[str, Any]:
    """One job of a sweep (runs in a worker process or a Ray task): train, return the summary."""
    cfg = TrainConfig.from_json(cfg_json)
    run_dir = Path(out) / f"{cfg.algo}-{cfg.reward}-seed{cfg.seed}"
    r = train(cfg, run_dir, progress=False, max_minutes=max_minutes)
    return {"reward": cfg.reward, "algo": cfg.algo, "seed": cfg.seed, "run_dir": str(run_dir), "epochs": r.epochs,
            "env_steps": r.env_steps, "wall_clock_s": r.wall_clock_s, "last": r.last, "best": r.best}


def sweep(
    configs: list[TrainConfig],
    out: str | Path,
    workers: int = 1,
    engine: str = "local",
    max_minutes: float | None = None,
    ray_address: str | None = None,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Train several runs (seeds x rewards x recipes) side by side; each resumes from its own checkpoint.

    ``engine="local"``: a process pool of ``workers`` fresh (``spawn``) processes on this machine.
    ``engine="ray"``: one Ray task per run (``pip install ray``); ``ray_address=None`` starts a local one-node Ray
    with ``workers`` CPUs, ``"auto"`` or ``"ray://head:10001"`` joins a cluster, where each task asks for
    ``1 + n_envs - 1`` CPUs. Runs on a cluster write to ``out`` on the node that runs them: point ``out`` at a
    shared file system. Returns one summary per run, in the order of ``configs``.
    """
    for c in configs:
        c.validate()
    jobs = [(c.to_json(), str(out), max_minutes) for c in configs]
    if engine == "local":
        if workers <= 1 or len(jobs) == 1:
            results = []
            for j in jobs:
                results.append(_sweep_job(*j))
                if progress:
                    progress(results[-1])
            return results
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(max_workers=int(workers), mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(_sweep_job, *j) for j in jobs]
            results = []
            for f in futures:
                results.append(f.result())
                if progress:
                    progress(results[-1])
            return results
    if engine == "ray":
        from efold_lib.engines import ray_session

        with ray_session(workers, ray_address) as ray:
            remote = ray.remote(_sweep_job)
            refs = [remote.options(num_cpus=TrainConfig.from_json(j[0]).n_envs).remote(*j) for j in jobs]
            results = []
            for ref in refs:
                results.append(ray.get(ref))
                if progress:
                    progress(results[-1])
            return results
    raise ValueError(f"unknown engine {engine!r}; use 'local' or 'ray'")


def learner_label(model: Any) -> str:
    """How the model's gradient steps run: ``compiled-fp32``, ``compiled-bf16``, ``eager-bf16`` or ``eager-fp32``
    (the last also for SAC / TQC and for a compile that failed and fell back)."""
    if hasattr(model, "compile_step"):
        compiled = model.compile_step and model.compile_fallback is None
        return f"{'compiled' if compiled else 'eager'}-{model.precision}"
    return "eager-fp32"


def _sidecar_meta(cfg: TrainConfig, state: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    return {
        "trained_by": "efold_lib.train",
        "config": cfg.to_json(),
        "learner": row.get("learner", ""),
        "seed": cfg.seed,
        "reward": cfg.reward,
        "algo": cfg.algo,
        "epoch": state["epoch"],
        "env_steps": state["env_steps"],
        "gradient_steps": state["gradient_steps"],
        "wall_clock_hours": round(state["wall_clock_s"] / 3600.0, 3),
        "training_stages": state.get("stages", 1),
        "replay_buffer_note": _buffer_note(state),
        "validation": {k: row.get(k, "") for k in ("success_01", "success_005", "drops", "standard_success",
                                                    "standard_drops")},
        "versions": versions(),
    }


def _buffer_note(state: dict[str, Any]) -> str:
    resumes = max(0, int(state.get("stages", 1)) - 1)
    lost = int(state.get("buffer_losses", resumes))
    if resumes == 0:
        return "trained in one stage (one replay buffer throughout)"
    return (f"{resumes} resume(s); the replay buffer was restored at {resumes - lost} and lost at {lost} "
            "(those stages started with an empty buffer)")


def _keep_top(top_dir: Path, policy: Any, meta: dict[str, Any], rows: list[dict[str, Any]], k: int) -> None:
    """Save this epoch's policy under ``top_dir/epoch_NNNN`` and keep only the ``k`` best-validated epochs there
    (ranked by success@0.1, then success@0.05, then fewer drops; a tie keeps the later epoch).

    Only epochs whose policy is in ``top_dir`` compete with this one: the rows of a run from before ``keep_top``
    (or of the run a fork was copied from) have no policy to keep and do not crowd new epochs out."""
    def key(r: dict[str, Any]) -> tuple[float, float, float, int]:
        return float(r["success_01"]), float(r["success_005"]), -float(r["drops"]), int(float(r["epoch"]))

    epoch = int(meta["epoch"])
    present = {int(d.name.split("_")[1]): d for d in top_dir.glob("epoch_*") if d.is_dir()}  # none if no top_dir
    competing = [r for r in rows if int(float(r["epoch"])) in present.keys() | {epoch}]
    keep = {int(float(r["epoch"])) for r in sorted(competing, key=key, reverse=True)[:k]}
    if epoch in keep:
        _save_policy_dir(policy, top_dir / f"epoch_{epoch:04d}", meta)
    for e, d in present.items():
        if e not in keep:
            shutil.rmtree(d)


def _save_policy_dir(policy: Any, directory: Path, meta: dict[str, Any]) -> None:
    from efold_lib.policies import save_policy

    save_policy(policy, directory, meta)


def ship(run_dir: str | Path, name: str, which: str = "best") -> Path:
    """Copy a run's exported policy (``best`` or ``policy`` = latest) to ``data/policies/<name>/`` and its curve to ``data/training/``."""
    run_dir = Path(run_dir)
    src = run_dir / which
    if not (src / "policy.json").exists():
        raise FileNotFoundError(f"{src} has no exported policy")
    dest = POLICIES_DIR / name
    tmp = POLICIES_DIR / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    if dest.exists():
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    ship_curve(run_dir)
    return dest


OPERATIONAL: tuple[str, ...] = ("epochs", "threads", "compile", "async_validation", "keep_top", "keep_buffer")
"""Settings that change how a run is carried out, not what it learns: overriding them does not rename the run."""


def run_name(cfg: TrainConfig | dict[str, Any]) -> str:
    """The one name of a run: its folder under ``runs/``, its checkpoint folder under ``data/checkpoints/``, its
    curve ``data/training/<name>.csv`` and the default name of its shipped policy.

    A recipe run is ``<recipe>-seed<S>``; command-line overrides of settings that change learning are named in it
    (``paper-sparse-precisionbf16-seed0``). A run from before recipes keeps its old names (``<algo>-<reward>-seed<S>``
    for the folder, :func:`curve_name` for the curve)."""
    d = cfg.to_json() if isinstance(cfg, TrainConfig) else cfg
    if not d.get("recipe"):
        return f"{d['algo']}-{d['reward']}-seed{d['seed']}"
    tail = "".join(f"-{k.replace('_', '')}{_name_value(v)}" for k, v in sorted(d.get("overrides", {}).items())
                   if k not in OPERATIONAL)
    return f"{d['recipe']}{tail}-seed{d['seed']}"


def _name_value(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(map(str, v))
    return str(v)


def curve_file_name(cfg: TrainConfig | dict[str, Any]) -> str:
    """The curve's file stem in ``data/training/``: :func:`run_name` for a recipe run, :func:`curve_name` before."""
    d = cfg.to_json() if isinstance(cfg, TrainConfig) else cfg
    return run_name(d) if d.get("recipe") else curve_name(d)


def curve_name(cfg: dict[str, Any]) -> str:
    """The name of a run's curve in ``data/training/``: ``<algo>_<reward>_seed<S>``, plus ``_upstream_goals`` when it
    trained on upstream's held goals instead of the human-like ones, and ``_recipe_clip`` for a dense run with the
    recipe's critic clip (the first dense runs clipped to the dense reward's range; for sparse the two agree), and
    ``_lr<rate>`` when the learning rate is not the recipe's (``_lr3e-04``: a run, or a fork of one, at 3e-4), and
    ``_bs<N>`` when the minibatch is not the recipe's 256, and ``_al2<w>`` when the actor's action penalty is not 1,
    and ``_dscale<k>`` / ``_dbonus<r_b>`` for a dense run whose reward is not ``-d + 1`` (``_dscale0.318_dbonus0``: ``-d/pi``, no bonus), and ``_her_gstats`` when the goal
    normaliser takes in HER's relabelled goals (:attr:`TrainConfig.goal_stats`; the runs before it did not), and
    ``_dropfail`` when a dropped block scores as a failure for every goal (:attr:`TrainConfig.drop_fails`), and
    ``_thr<theta>`` for a sparse run whose reward threshold is not 0.1 rad (``_thr0.05``), and ``_mixed_goals<F>``
    when only a fraction F of the episodes get human-like goals (:attr:`TrainConfig.human_fraction`), and
    ``_vmax<v>`` when those goals move faster or slower than the default 2 rad/s (:attr:`TrainConfig.human_max_speed`)."""
    tail = "" if cfg.get("human_goals", True) else "_upstream_goals"
    frac = float(cfg.get("human_fraction", 1.0))
    if cfg.get("human_goals", True) and frac < 1.0:
        tail += f"_mixed_goals{frac:g}"
    vmax = float(cfg.get("human_max_speed", TrainConfig.human_max_speed))
    if cfg.get("human_goals", True) and vmax != TrainConfig.human_max_speed:
        tail += f"_vmax{vmax:g}"
    if cfg["reward"] == "dense" and cfg.get("target_clip", "reward_range") == "recipe":
        tail += "_recipe_clip"
    lr = float(cfg.get("learning_rate", TrainConfig.learning_rate))
    if lr != TrainConfig.learning_rate:
        tail += f"_lr{lr:.0e}"
    batch = int(cfg.get("batch_size", TrainConfig.batch_size))
    if batch != TrainConfig.batch_size:
        tail += f"_bs{batch}"
    l2 = float(cfg.get("action_l2", TrainConfig.action_l2))
    if l2 != TrainConfig.action_l2:
        tail += f"_al2{l2:g}"
    if cfg["reward"] == "dense":
        scale = float(cfg.get("dense_scale", TrainConfig.dense_scale))
        bonus = float(cfg.get("dense_bonus", TrainConfig.dense_bonus))
        if scale != TrainConfig.dense_scale:
            tail += f"_dscale{scale:.3g}"
        if bonus != TrainConfig.dense_bonus:
            tail += f"_dbonus{bonus:g}"
    if cfg.get("goal_stats", "desired") == "her":
        tail += "_her_gstats"
    if cfg.get("drop_fails", False):
        tail += "_dropfail"
    thr = float(cfg.get("sparse_threshold", TrainConfig.sparse_threshold))
    if cfg["reward"] == "sparse" and thr != TrainConfig.sparse_threshold:
        tail += f"_thr{thr:g}"
    return f"{cfg['algo']}_{cfg['reward']}_seed{cfg['seed']}{tail}"


def ship_curve(run_dir: str | Path) -> Path:
    """Copy only a run's training curve to ``data/training/`` (a run whose policy is not shipped)."""
    run_dir = Path(run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    TRAINING_DIR.mkdir(parents=True, exist_ok=True)
    dest = TRAINING_DIR / f"{curve_file_name(cfg)}.csv"
    shutil.copy(run_dir / PROGRESS, dest)
    return dest


def _read_curves(directory: str | Path | None) -> dict[str, list[dict[str, str]]]:
    root = Path(directory) if directory is not None else TRAINING_DIR
    out = {}
    for path in sorted(root.glob("*.csv")):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            out[path.stem] = rows
    return out


def hours_to_reach(rows: list[dict[str, str]], level: float) -> float | None:
    """Wall-clock hours at the first validation whose success@0.1 is at least ``level`` (``None``: never)."""
    for r in rows:
        if float(r["success_01"]) >= level:
            return float(r["wall_clock_s"]) / 3600.0
    return None


REACH_LEVELS = (0.25, 0.5, 0.75)


def training_table(directory: str | Path | None = None) -> str:
    """A markdown table of the shipped training curves: last and best validation per run, steps, hours, throughput,
    and the wall-clock hours at which success@0.1 first reached each of :data:`REACH_LEVELS`."""
    reach_head = " | ".join(f"h to {lv:g}" for lv in REACH_LEVELS)
    lines = [
        "| run | epochs | env steps | hours | env steps/s | success@0.1 last (best) | success@0.05 last | drops last "
        f"| standard success last (best) | {reach_head} |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * len(REACH_LEVELS),
    ]
    for stem, rows in _read_curves(directory).items():
        last = rows[-1]
        best = max(float(r["success_01"]) for r in rows)
        best_std = max(float(r["standard_success"]) for r in rows)
        rate = float(last["env_steps"]) / max(float(last["wall_clock_s"]), 1e-9)
        reach = " | ".join("-" if (h := hours_to_reach(rows, lv)) is None else f"{h:.2f}" for lv in REACH_LEVELS)
        lines.append(
            f"| {stem} | {last['epoch']} | {int(float(last['env_steps'])):,} | {float(last['wall_clock_s']) / 3600:.2f} "
            f"| {rate:.0f} | {float(last['success_01']):.2f} ({best:.2f}) | {float(last['success_005']):.2f} "
            f"| {last['drops']} | {float(last['standard_success']):.2f} ({best_std:.2f}) | {reach} |"
        )
    return "\n".join(lines)


def window_table(first: int, last: int, runs: list[str] | None = None, directory: str | Path | None = None) -> str:
    """Curves compared over one window of epochs ``first..last`` (both included): the validations in it, their mean
    success@0.1 (min-max) and success@0.05, the drops summed over them, and the wall-clock seconds per epoch between
    the window's first and last validation. The use: a fork against its control over the same epochs. ``runs``
    names the curves (file stems in ``data/training/``; default: all that have a validation in the window)."""
    curves = _read_curves(directory)
    lines = [
        f"| run | validations in epochs {first}-{last} | success@0.1 mean (min-max) | success@0.05 mean | drops | "
        "s per epoch |",
        "|---|---|---|---|---|---|",
    ]
    for stem in runs if runs is not None else sorted(curves):
        if stem not in curves:
            raise KeyError(f"no training curve {stem!r}")
        rows = [r for r in curves[stem] if first <= int(float(r["epoch"])) <= last]
        if not rows:
            if runs is not None:
                raise ValueError(f"{stem} has no validation in epochs {first}-{last}")
            continue
        s = np.array([float(r["success_01"]) for r in rows])
        s5 = np.mean([float(r["success_005"]) for r in rows])
        drops = sum(int(float(r["drops"])) for r in rows)
        e0, e1 = int(float(rows[0]["epoch"])), int(float(rows[-1]["epoch"]))
        per_epoch = ((float(rows[-1]["wall_clock_s"]) - float(rows[0]["wall_clock_s"])) / (e1 - e0)
                     if e1 > e0 else math.nan)
        lines.append(f"| {stem} | {len(rows)} | {s.mean():.2f} ({s.min():.2f}-{s.max():.2f}) | {s5:.2f} | {drops} "
                     f"| {per_epoch:.0f} |")
    return "\n".join(lines)


def seed_table(epoch: int, directory: str | Path | None = None) -> str:
    """The spread over seeds at a common budget: curves whose names differ only in ``_seed<S>`` form one variant, and
    each variant's runs that reached ``epoch`` are compared at their validation at that epoch.

    Columns: seeds compared, success@0.1 at ``epoch`` (mean, min-max), the best success@0.1 up to ``epoch`` (mean,
    min-max), standard success at ``epoch`` (mean), drops at ``epoch`` (sum) and wall-clock hours to get there (mean).
    Runs shorter than ``epoch`` are named in the last column and left out of the numbers; so is a fork whose row at
    ``epoch`` is its parent's (a fork's curve starts with the rows it inherited), which is counted once, under the
    first variant in name order that holds it.
    """
    groups: dict[str, dict[int, list[dict[str, str]]]] = {}
    for stem, rows in _read_curves(directory).items():
        m = re.fullmatch(r"(.+)_seed(\d+)(.*)", stem)
        if m:
            groups.setdefault(m.group(1) + m.group(3), {})[int(m.group(2))] = rows
    lines = [
        f"| variant | seeds at epoch {epoch} | success@0.1 at {epoch}, mean (min-max) | best up to {epoch}, mean "
        f"(min-max) | standard at {epoch}, mean | drops at {epoch} | hours to {epoch}, mean | left out |",
        "|---|---|---|---|---|---|---|---|",
    ]
    owner: dict[tuple[str, ...], str] = {}  # a row at ``epoch`` -> the first variant that reported it
    for variant, seeds in sorted(groups.items()):
        at, upto, short = {}, {}, []
        for seed, rows in sorted(seeds.items()):
            row = next((r for r in rows if int(float(r["epoch"])) == epoch), None)
            if row is None:
                short.append(f"seed {seed} ({rows[-1]['epoch']})")
                continue
            key = tuple(row.get(k, "") for k in ("env_steps", "wall_clock_s", "success_01", "success_005", "drops"))
            if key in owner:
                short.append(f"seed {seed} (a fork: its row is {owner[key]}'s)")
                continue
            owner[key] = variant
            at[seed] = row
            upto[seed] = max(float(r["success_01"]) for r in rows if int(float(r["epoch"])) <= epoch)
        if not at:
            continue
        s = np.array([float(r["success_01"]) for r in at.values()])
        b = np.array(list(upto.values()))
        std = np.mean([float(r["standard_success"]) for r in at.values()])
        drops = sum(int(float(r["drops"])) for r in at.values())
        hours = np.mean([float(r["wall_clock_s"]) / 3600.0 for r in at.values()])
        lines.append(
            f"| {variant} | {', '.join(map(str, at))} | {s.mean():.2f} ({s.min():.2f}-{s.max():.2f}) "
            f"| {b.mean():.2f} ({b.min():.2f}-{b.max():.2f}) | {std:.2f} | {drops} | {hours:.2f} "
            f"| {', '.join(short) or '-'} |"
        )
    return "\n".join(lines)
