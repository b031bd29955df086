"""Building a run: the normalising training env, the SB3 model of a config, and the exported NumPy policy."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from efold_lib.common import DT
from efold_lib.env import EfoldBlockEnv, make_env
from efold_lib.paths import REPO_DIR
from efold_lib.sim_state import load_bank
from efold_lib.training.config import TrainConfig
from efold_lib.training.extensions import (
    ALGOS,
    GoalMotionHerReplayBuffer,
    HerGoalNormalize,
    HumanGoalCurriculum,
    ObsGoalExtractor,
)
from efold_lib.training.her import EfoldHerReplayBuffer


def make_vec_env(cfg: TrainConfig) -> VecNormalize:
    """The training environment: EfoldBlockEnv + curriculum, in a normalising VecEnv."""

    def thunk() -> gymnasium.Env:
        env = make_env(
            reward=cfg.reward,
            max_steps=cfg.episode_steps,
            terminate_on_drop=False,
            goal_rate=cfg.goal_rate,
            **reward_kwargs(cfg),
        )
        bank = None
        if cfg.recovery_fraction > 0.0:
            bank = load_bank(REPO_DIR / cfg.recovery_states, env.model.nq, env.model.nv)
        return HumanGoalCurriculum(
            env,
            cfg.human_goals,
            cfg.human_max_speed,
            cfg.clip_obs,
            cfg.human_fraction,
            cfg.jump_fraction,
            cfg.recovery_fraction,
            bank,
        )

    if cfg.n_envs > 1:
        from stable_baselines3.common.vec_env import SubprocVecEnv

        venv: Any = SubprocVecEnv([thunk] * int(cfg.n_envs), start_method="spawn")
    else:
        venv = DummyVecEnv([thunk])
    venv.seed(cfg.seed)
    kw: dict[str, Any] = dict(
        norm_obs=True,
        norm_reward=False,
        clip_obs=cfg.clip_norm,
        gamma=cfg.gamma,
        norm_obs_keys=["observation", "desired_goal"],
    )
    if cfg.goal_stats == "her":
        return HerGoalNormalize(venv, achieved_weight=cfg.her_k, **kw)
    return VecNormalize(venv, **kw)


def reward_kwargs(cfg: TrainConfig) -> dict[str, float]:
    """The environment's reward settings of ``cfg`` (``dense_scale``, ``dense_bonus``, ``drop_fails``,
    ``sparse_threshold``, ``reward_lead_s``, ``reward_progress``)."""
    return {
        "dense_scale": float(cfg.dense_scale),
        "dense_bonus": float(cfg.dense_bonus),
        "drop_fails": bool(cfg.drop_fails),
        "sparse_threshold": float(cfg.sparse_threshold),
        "reward_lead_s": float(cfg.reward_lead_s),
        "reward_progress": float(cfg.reward_progress),
    }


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
        train_freq=(
            (cfg.episodes_per_cycle, "episode")
            if cfg.n_envs == 1
            else (cfg.episode_steps * cfg.episodes_per_cycle // cfg.n_envs, "step")
        ),
        gradient_steps=cfg.gradient_steps_per_cycle,
        replay_buffer_class=GoalMotionHerReplayBuffer if cfg.her_goal_motion else EfoldHerReplayBuffer,
        replay_buffer_kwargs=dict(
            n_sampled_goal=cfg.her_k,
            goal_selection_strategy="future",
            # only where it is used, so the buffers of runs before the field are built exactly as they were
            **({} if cfg.her_lead == "rate" else {"her_lead": cfg.her_lead, "lead_steps": cfg.reward_lead_s / DT}),
        ),
        policy_kwargs=dict(
            net_arch=list(cfg.hidden),
            features_extractor_class=ObsGoalExtractor,
            # only where it is used, so the models of runs before the field are built exactly as they were
            **({"features_extractor_kwargs": {"rate_gain": cfg.goal_rate_gain}} if cfg.goal_rate_gain != 1.0 else {}),
        ),
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    if cfg.algo == "ddpg":
        # the reward's range, from a local env (the training env may be remote)
        base = make_env(reward=cfg.reward, max_steps=cfg.episode_steps, goal_rate=cfg.goal_rate, **reward_kwargs(cfg))
        q_clip = q_clip_for(cfg, base)
        base.close()
        n_act = venv.action_space.shape[0]
        extra: dict[str, Any] = {}
        if cfg.compile or cfg.precision != "fp32":
            from efold_lib.learner import CompiledEfoldDDPG, resolve_precision

            cls = CompiledEfoldDDPG
            extra = dict(precision=resolve_precision(cfg.precision), compile=cfg.compile)
        model = cls(
            **common,
            **extra,
            tau=1.0 - cfg.polyak,
            action_noise=NormalActionNoise(np.zeros(n_act), cfg.action_noise * np.ones(n_act)),
            random_eps=cfg.random_eps,
            action_l2=cfg.action_l2,
            q_clip=q_clip,
        )
        if cfg.collector == "process":
            from efold_lib.training.collector import RolloutCollector

            model.collector = RolloutCollector(model, cfg)  # its worker starts at the first cycle
        return model
    return cls(**common, tau=0.005)


def export_policy(model: Any, venv: VecNormalize, cfg: TrainConfig) -> Any:
    """The model's deterministic actor as an :class:`efold_lib.policies.NormalizedMLPPolicy`
    (no SB3 needed to run it)."""
    from efold_lib.policies import MLPActor, NormalizedMLPPolicy

    actor = model.actor
    if hasattr(actor, "latent_pi"):  # SAC / TQC: tanh(mu(latent_pi(x))) is the deterministic action
        layers = [m for m in actor.latent_pi if isinstance(m, th.nn.Linear)] + [actor.mu]
    else:  # DDPG / TD3: mu = Linear, ReLU, ..., Linear, Tanh
        layers = [m for m in actor.mu if isinstance(m, th.nn.Linear)]
    net = MLPActor(layers[0].in_features, layers[-1].out_features, hidden=[m.out_features for m in layers[:-1]])
    fe = getattr(actor, "features_extractor", None)
    with th.no_grad():
        for i, (dst, src) in enumerate(zip(net.layers(), layers)):
            # the extractor's input gain (TrainConfig.goal_rate_gain) folded into the first layer
            dst.weight.copy_(fe.folded(src.weight) if i == 0 and hasattr(fe, "folded") else src.weight)
            dst.bias.copy_(src.bias)
    rms_o, rms_g = venv.obs_rms["observation"], venv.obs_rms["desired_goal"]
    eps = venv.epsilon
    return NormalizedMLPPolicy(
        net,
        o_mean=rms_o.mean,
        o_std=np.sqrt(rms_o.var + eps),
        g_mean=rms_g.mean,
        g_std=np.sqrt(rms_g.var + eps),
        clip_obs=cfg.clip_obs,
        clip_range=cfg.clip_norm,
        backend="numpy",
        name=f"{cfg.algo}-{cfg.reward}-seed{cfg.seed}",
    )
