"""Starting a run from another run's checkpoint (``TrainConfig.init_from``), widening the inputs where needed.

A run that adds the goal's rate (``goal_rate``) to a parent trained on 7-entry goals has one more input in the first
layer of each network: the actor reads ``[observation (61), desired_goal (8)]`` and the critic those 69 and the 20
actions. :func:`warm_start` copies every tensor of the parent whose shape matches and widens the first layers by a
zero column at input 68 (the rate's place), in the online and the target networks and in Adam's moment estimates.
A zero column means the child's first actions are exactly the parent's; the rate's weights then learn from zero.

The normaliser's goal statistics get an eighth entry for the rate. Its running count is the parent's (tens of
millions of samples), so the new entry's mean and variance barely move during training: they are set once, from
the goal rates of the run's own training goals (:func:`rate_statistics`), and recorded in the run's state.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch as th

from efold_lib.common import DT
from efold_lib.policy_nets import GOAL_DIM, OBS_DIM
from efold_lib.training.config import TrainConfig

RATE_INPUT: int = OBS_DIM + GOAL_DIM
"""Index of the goal's rate among a network's inputs (after the observation and the 7 pose entries)."""


def _widen(t: th.Tensor, shape: tuple[int, ...], what: str) -> th.Tensor:
    """``t`` as is if it has ``shape``; a first layer one input short gets a zero column at :data:`RATE_INPUT`."""
    if tuple(t.shape) == tuple(shape):
        return t
    if t.ndim == 2 and len(shape) == 2 and t.shape[0] == shape[0] and shape[1] == t.shape[1] + 1:
        zero = th.zeros((t.shape[0], 1), dtype=t.dtype)
        return th.cat([t[:, :RATE_INPUT], zero, t[:, RATE_INPUT:]], dim=1)
    raise ValueError(f"{what}: the parent's shape {tuple(t.shape)} cannot become {tuple(shape)}")


def rate_statistics(cfg: TrainConfig, episodes: int = 400, seed: int = 0) -> tuple[float, float]:
    """Mean and variance (rad/s, (rad/s)^2) of the goal's rate over ``episodes`` of the run's training goals.

    Human-like goals (:class:`efold_lib.goals.HumanLike` at ``cfg.human_max_speed``) for a ``human_fraction`` of the
    episodes, held goals (rate 0) for the rest, each rate the backward difference the env computes.
    """
    from efold_lib.goals import HumanLike

    rng = np.random.default_rng(seed)
    rates: list[np.ndarray] = []
    for _ in range(int(episodes)):
        if cfg.human_goals and rng.random() < float(cfg.human_fraction):
            traj = HumanLike(int(rng.integers(2**31 - 1)), horizon=cfg.episode_steps + 1, max_speed=cfg.human_max_speed)
            rates.append(np.diff(traj.values(cfg.episode_steps + 1)) / DT)
        else:
            rates.append(np.zeros(cfg.episode_steps))
    r = np.concatenate(rates)
    return float(r.mean()), float(max(r.var(), 1e-4))


def warm_start(model: Any, venv: Any, payload: dict[str, Any], cfg: TrainConfig) -> dict[str, Any]:
    """Load the parent checkpoint ``payload`` into a new ``model`` and ``venv`` (see the module docstring).

    Returns what it did, for the run's state: the widened tensors and the rate's statistics (or ``None``). Raises
    ``ValueError`` when a tensor of the parent fits neither as it is nor widened by the rate's column.
    """
    own = model.policy.state_dict()
    parent = payload["policy"]
    missing = sorted(set(own) - set(parent))
    if missing:
        raise ValueError(f"the parent checkpoint lacks {missing[:3]}{'...' if len(missing) > 3 else ''}")
    widened = sorted(k for k in own if tuple(parent[k].shape) != tuple(own[k].shape))
    model.policy.load_state_dict({k: _widen(parent[k], tuple(own[k].shape), k) for k in own})
    if hasattr(model, "invalidate_numpy_actor"):
        model.invalidate_numpy_actor()
    from efold_lib.training.checkpoints import _optimizers

    for name, opt in _optimizers(model).items():
        if name not in payload["optimizers"]:
            continue
        sd = copy.deepcopy(payload["optimizers"][name])
        params = [p for group in opt.param_groups for p in group["params"]]
        for idx, st in sd["state"].items():
            for key in ("exp_avg", "exp_avg_sq"):
                if key in st:
                    st[key] = _widen(st[key], tuple(params[int(idx)].shape), f"{name} optimiser {key}")
        opt.load_state_dict(sd)
    rate: tuple[float, float] | None = None
    for key, stats in payload["vecnorm"].items():
        rms = venv.obs_rms[key]
        mean = stats["mean"].numpy().astype(np.float64)
        var = stats["var"].numpy().astype(np.float64)
        if key == "desired_goal" and mean.shape[0] + 1 == rms.mean.shape[0]:
            rate = rate_statistics(cfg)
            mean, var = np.append(mean, rate[0]), np.append(var, rate[1])
        if mean.shape != rms.mean.shape:
            raise ValueError(f"normaliser {key!r}: the parent's {mean.shape} cannot become {rms.mean.shape}")
        rms.mean, rms.var, rms.count = mean, var, float(stats["count"])
    return {
        "widened": widened,
        "rate_mean": None if rate is None else rate[0],
        "rate_std": None if rate is None else math.sqrt(rate[1]),
    }
