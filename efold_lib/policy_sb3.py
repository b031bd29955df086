"""Stable-Baselines3 TD3/DDPG ``.zip`` models: the deterministic actor, read without unpickling anything.

The zip's ``data`` is read as JSON and its ``policy.pth`` with
``torch.load(weights_only=True)``; ``DDPG.load`` is never called. Only SB3's simple
layout is accepted (see :func:`load_sb3_zip`); anything else should be exported with
efold's exporter (:func:`efold_lib.policy_files.save_policy`).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from efold_lib.policy_files import PolicyLoadError
from efold_lib.policy_nets import GOAL_DIM, KEY_DIMS, OBS_DIM, MLPActor, NormalizedMLPPolicy, _check_backend

__all__ = [
    "load_sb3_zip",
    "policy_from_sb3_actor_state_dict",
]


def policy_from_sb3_actor_state_dict(
    state: Mapping[str, torch.Tensor],
    input_keys: Sequence[str],
    o_mean: Any = None,
    o_std: Any = None,
    g_mean: Any = None,
    g_std: Any = None,
    clip_obs: float = math.inf,
    clip_range: float = math.inf,
    backend: str = "auto",
    name: str | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> NormalizedMLPPolicy:
    """Wrap the ``actor.mu.*`` weights of an SB3 TD3/DDPG ``MultiInputPolicy`` state dict.

    SB3's ``CombinedExtractor`` concatenates the dict entries in the observation space's
    key order (``input_keys``, usually ``achieved_goal, desired_goal, observation``) with
    no normalisation; pass statistics and clips here if the model was trained behind
    ``VecNormalize`` (whose statistics are not in the zip). ``mu`` must be
    Linear/ReLU/.../Linear/Tanh (SB3's default for TD3/DDPG).
    """
    _check_backend(backend)
    mu = {}
    for key, value in state.items():
        m = re.fullmatch(r"actor\.mu\.(\d+)\.(weight|bias)", key)
        if m:
            mu.setdefault(int(m.group(1)), {})[m.group(2)] = value
        elif key.startswith("actor.") and not key.startswith("actor_target."):
            raise PolicyLoadError(f"SB3 actor has parameters outside actor.mu ({key}); export it with efold's exporter")
    indices = sorted(mu)
    if (
        not indices
        or indices != list(range(0, 2 * len(indices), 2))
        or any(set(v) != {"weight", "bias"} for v in mu.values())
    ):
        raise PolicyLoadError(
            f"SB3 state dict lacks a Linear/ReLU actor.mu layout (found indices {indices}); "
            "export it with efold's exporter"
        )
    weights = [mu[i]["weight"] for i in indices]
    input_dim, action_dim = int(weights[0].shape[1]), int(weights[-1].shape[0])
    hidden = [int(w.shape[0]) for w in weights[:-1]]
    actor = MLPActor(input_dim, action_dim, hidden)
    try:
        actor.load_state_dict(
            {
                f"{n}.{p}": mu[i][p].to(torch.float32)
                for n, i in zip(actor.layer_names, indices)
                for p in ("weight", "bias")
            },
            strict=True,
        )
        return NormalizedMLPPolicy(
            actor,
            np.zeros(OBS_DIM) if o_mean is None else o_mean,
            np.ones(OBS_DIM) if o_std is None else o_std,
            np.zeros(GOAL_DIM) if g_mean is None else g_mean,
            np.ones(GOAL_DIM) if g_std is None else g_std,
            clip_obs,
            clip_range,
            input_keys,
            backend=backend,
            name=name,
            metadata=metadata,
        )
    except (RuntimeError, ValueError) as exc:
        raise PolicyLoadError(f"SB3 actor does not fit the task ({exc}); export it with efold's exporter") from None


def _sb3_dict_keys(data: Mapping[str, Any], where: str) -> list[str]:
    """Key order of the SB3 model's Dict observation space, from the zip's readable JSON."""
    space = data.get("observation_space")
    spaces = space.get("spaces") if isinstance(space, Mapping) else None
    if not isinstance(spaces, str):
        raise PolicyLoadError(f"{where}: SB3 model has no Dict observation space; export it with efold's exporter")
    found = re.findall(r"'(\w+)': Box\(.*?\((\d+),\), \w+\)", spaces)
    keys = [k for k, _ in found]
    if not found or any(k not in KEY_DIMS or int(n) != KEY_DIMS[k] for k, n in found):
        raise PolicyLoadError(
            f"{where}: SB3 observation space {spaces!r} is not the block task's; export it with efold's exporter"
        )
    return keys


def load_sb3_zip(path: str | os.PathLike[str], backend: str = "auto") -> NormalizedMLPPolicy:
    """Read the deterministic actor of an SB3 TD3/DDPG ``.zip`` without unpickling anything.

    Reads ``data`` (JSON, for the observation key order, activation and action bounds) and
    ``policy.pth`` (``torch.load(weights_only=True)``); never calls ``DDPG.load``. Only the
    simple layout is accepted: ``MultiInputPolicy`` on the task's Dict space, ReLU
    ``actor.mu`` MLP, actions in [-1, 1]. No observation normalisation is applied
    (``VecNormalize`` statistics live outside the zip); anything else raises
    :class:`PolicyLoadError` -- export such models with efold's exporter (:func:`save_policy`).
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if not {"data", "policy.pth"} <= names:
                raise PolicyLoadError(f"{path} is not an SB3 model zip (needs 'data' and 'policy.pth')")
            data = json.loads(zf.read("data"))
            policy_bytes = zf.read("policy.pth")
    except (zipfile.BadZipFile, OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PolicyLoadError(f"cannot read SB3 zip {path}: {exc}") from None
    input_keys = _sb3_dict_keys(data, str(path))
    kwargs = data.get("policy_kwargs") or {}
    act_fn = kwargs.get("activation_fn") if isinstance(kwargs, Mapping) else None
    if act_fn is not None and "ReLU" not in str(act_fn):
        raise PolicyLoadError(f"{path}: SB3 activation {act_fn} is not ReLU; export it with efold's exporter")
    fe = kwargs.get("features_extractor_class") if isinstance(kwargs, Mapping) else None
    if fe is not None and "CombinedExtractor" not in str(fe):
        raise PolicyLoadError(f"{path}: custom SB3 features extractor {fe}; export it with efold's exporter")
    action_space = data.get("action_space") or {}
    bounds = [re.findall(r"-?\d+\.?\d*(?:e[-+]?\d+)?", str(action_space.get(k, ""))) for k in ("low", "high")]
    if not all(bounds) or any(float(v) != -1.0 for v in bounds[0]) or any(float(v) != 1.0 for v in bounds[1]):
        raise PolicyLoadError(f"{path}: SB3 action space is not [-1, 1]; export it with efold's exporter")
    try:
        state = torch.load(io.BytesIO(policy_bytes), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure of the weights-only load is a refusal
        raise PolicyLoadError(
            f"refused to load policy.pth in {path} (weights-only load failed): "
            f"{str(exc).splitlines()[0] if str(exc) else exc!r}"
        ) from None
    if not isinstance(state, Mapping):
        raise PolicyLoadError(f"{path}: policy.pth is not a state dict")
    meta = {
        "source_file": str(path),
        "source_format": "sb3-zip",
        "normalization": "none (VecNormalize statistics are not stored in SB3 zips)",
    }
    return policy_from_sb3_actor_state_dict(state, input_keys, backend=backend, name=path.stem, metadata=meta)
