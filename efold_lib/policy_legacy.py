"""Legacy ``.pt`` policies: the authors' ``(o_mean, o_std, g_mean, g_std, actor_state_dict)`` tuple, read weights-only.

Nothing here executes code from a file: every ``torch.load`` runs with
``weights_only=True``, and the legacy files' handful of numpy globals are allowed
one by one in :data:`LEGACY_NUMPY_GLOBALS`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from efold_lib.policy_files import PolicyLoadError
from efold_lib.policy_nets import (
    ACT_DIM,
    DEFAULT_INPUT_KEYS,
    GOAL_DIM,
    OBS_DIM,
    MLPActor,
    NormalizedMLPPolicy,
    _check_backend,
)

__all__ = [
    "LEGACY_NUMPY_GLOBALS",
    "load_legacy_checkpoint",
    "policy_from_legacy_checkpoint",
]


def _numpy_reconstruct() -> Any:
    core = getattr(np, "_core", None) or np.core  # numpy >= 2 moved numpy.core to numpy._core
    return core.multiarray._reconstruct


#: The only globals a legacy ``.pt`` may name, for ``torch.load(weights_only=True)``.
#: The authors' file needs exactly ``numpy.core.multiarray._reconstruct`` (under numpy 2
#: it lives in ``numpy._core.multiarray`` and has to be allowed under its old name),
#: ``numpy.ndarray``, ``numpy.dtype`` and ``numpy.dtypes.Float32DType``.
#: ``Float64DType`` is allowed too, for legacy files with float64 statistics; both are
#: plain-data classes. Object arrays (``ObjectDType``) stay refused.
LEGACY_NUMPY_GLOBALS: list[Any] = [
    (_numpy_reconstruct(), "numpy.core.multiarray._reconstruct"),
    (_numpy_reconstruct(), "numpy._core.multiarray._reconstruct"),
    np.ndarray,
    np.dtype,
    np.dtypes.Float32DType,
    np.dtypes.Float64DType,
]


def load_legacy_checkpoint(
    path: str | os.PathLike[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, torch.Tensor]]:
    """Read a legacy ``(o_mean, o_std, g_mean, g_std, actor_state_dict)`` torch file safely.

    Uses ``torch.load(weights_only=True)`` with only :data:`LEGACY_NUMPY_GLOBALS` allowed,
    so a file that names any other global (i.e. would run code) is refused.
    """
    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"checkpoint {path} not found")
    try:
        with torch.serialization.safe_globals(LEGACY_NUMPY_GLOBALS):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - UnpicklingError, RuntimeError, EOFError, ...
        msg = str(exc).strip().splitlines()
        detail = next(
            (line.strip() for line in msg if "Unsupported global" in line or "WeightsUnpickler" in line),
            msg[0] if msg else repr(exc),
        )
        raise PolicyLoadError(
            f"refused to load {path} (weights-only load failed; nothing was executed): {detail}"
        ) from None
    if not (isinstance(obj, (tuple, list)) and len(obj) == 5 and isinstance(obj[4], Mapping)):
        raise PolicyLoadError(f"{path} is not a legacy (o_mean, o_std, g_mean, g_std, actor_state_dict) tuple")
    try:
        stats = [np.asarray(x.numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float32) for x in obj[:4]]
    except (TypeError, ValueError) as exc:
        raise PolicyLoadError(f"{path}: normaliser statistics are not numeric arrays: {exc}") from None
    state = dict(obj[4])
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise PolicyLoadError(f"{path}: actor state dict must map names to tensors")
    return stats[0], stats[1], stats[2], stats[3], state


def _hidden_from_state_dict(state: Mapping[str, torch.Tensor], where: str) -> tuple[int, int, list[int]]:
    """(input_dim, action_dim, hidden) of an fc1..fcK + action_out state dict."""
    k = 1
    hidden: list[int] = []
    try:
        input_dim = int(state["fc1.weight"].shape[1])
        while f"fc{k}.weight" in state:
            hidden.append(int(state[f"fc{k}.weight"].shape[0]))
            k += 1
        action_dim = int(state["action_out.weight"].shape[0])
    except (KeyError, IndexError) as exc:
        raise PolicyLoadError(f"{where}: actor state dict lacks the fc1..fcK/action_out layout ({exc!r})") from None
    return input_dim, action_dim, hidden


def policy_from_legacy_checkpoint(
    path: str | os.PathLike[str], backend: str = "auto", name: str | None = None
) -> NormalizedMLPPolicy:
    """Build a :class:`NormalizedMLPPolicy` from a legacy tuple ``.pt`` (weights-only load)."""
    _check_backend(backend)
    o_mean, o_std, g_mean, g_std, state = load_legacy_checkpoint(path)
    input_dim, action_dim, hidden = _hidden_from_state_dict(state, str(path))
    try:
        actor = MLPActor(input_dim, action_dim, hidden)
        actor.load_state_dict({k: v.to(torch.float32) for k, v in state.items()}, strict=True)
        return NormalizedMLPPolicy(
            actor,
            o_mean,
            o_std,
            g_mean,
            g_std,
            200.0,
            5.0,
            DEFAULT_INPUT_KEYS,
            backend=backend,
            name=name or Path(path).stem,
            metadata={"source_file": str(path)},
        )
    except (RuntimeError, ValueError) as exc:
        raise PolicyLoadError(
            f"{path}: weights do not form a {OBS_DIM}+{GOAL_DIM} -> {ACT_DIM} MLP policy: {exc}"
        ) from None
