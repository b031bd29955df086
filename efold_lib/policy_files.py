"""The shipped policy format: *safetensors + a JSON sidecar*, written atomically, read only after a hash check.

* ``<dir>/policy.safetensors`` -- tensors ``o_mean``, ``o_std``, ``g_mean``,
  ``g_std`` (normaliser statistics) and ``actor.fc1.weight``, ``actor.fc1.bias``,
  ..., ``actor.action_out.weight``, ``actor.action_out.bias`` (the MLP actor);
* ``<dir>/policy.json`` -- format version, architecture, normaliser settings,
  the SHA-256 of the safetensors file and the writer's metadata.

:func:`save_policy` writes both atomically; :func:`load_policy_dir` checks the
SHA-256 before it parses a byte. :class:`PolicyLoadError` is what every policy
loader raises (here, :mod:`efold_lib.policy_legacy`, :mod:`efold_lib.policy_sb3`
and :func:`efold_lib.policies.load_policy`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from efold_lib.common import atomic_write
from efold_lib.policy_nets import (
    ACT_DIM,
    DEFAULT_INPUT_KEYS,
    GOAL_DIM,
    MLPActor,
    NormalizedMLPPolicy,
    _check_backend,
    key_dims,
)

__all__ = [
    "FORMAT_VERSION",
    "POLICY_KIND",
    "SAFETENSORS_NAME",
    "SIDECAR_NAME",
    "PolicyLoadError",
    "file_sha256",
    "load_policy_dir",
    "load_policy_files",
    "save_policy",
    "save_policy_files",
]

FORMAT_VERSION: int = 1
POLICY_KIND: str = "efold.normalized_mlp_policy"
SAFETENSORS_NAME: str = "policy.safetensors"
SIDECAR_NAME: str = "policy.json"


class PolicyLoadError(ValueError):
    """A policy file or name could not be loaded (missing, tampered, malformed or unsafe)."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _none_to_inf(value: Any) -> float:
    return math.inf if value is None else float(value)


def _jsonable(value: Any, where: str) -> Any:
    """``value`` as strict JSON data: numpy scalars/arrays -> numbers/lists, paths -> str,
    tuples -> lists, non-finite floats -> ``None``; anything else raises ``TypeError``."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), where)
    if isinstance(value, np.generic):
        return _jsonable(value.item(), where)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    raise TypeError(f"{where} is not JSON-serialisable: {type(value).__name__}")


def save_policy_files(
    policy: NormalizedMLPPolicy,
    safetensors_path: str | os.PathLike[str],
    sidecar_path: str | os.PathLike[str],
    metadata: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``policy`` to a safetensors file and its JSON sidecar, each atomically.

    The sidecar holds ``format_version``, ``kind``, ``architecture``, ``normalizer``,
    ``tensors`` (name -> shape), ``safetensors_file``, ``sha256`` (of the safetensors
    file), ``created_utc``, ``library`` versions and ``metadata`` (the caller's dict,
    which must be JSON-serialisable). Returns the sidecar dict.
    """
    if not isinstance(policy, NormalizedMLPPolicy):
        raise TypeError(f"only NormalizedMLPPolicy can be saved, got {type(policy).__name__}")
    st_path, sc_path = Path(safetensors_path), Path(sidecar_path)
    metadata = _jsonable(dict(metadata or {}), "metadata")  # fails before anything is written
    from safetensors.torch import save as st_save

    tensors = policy.state_tensors()
    # One metadata key only: safetensors orders several keys arbitrarily, and the bytes
    # (hence the SHA-256) should depend on the weights alone.
    blob = st_save(tensors, metadata={"efold_format": f"{POLICY_KIND}/{FORMAT_VERSION}"})
    from efold_lib import __version__

    sidecar: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "kind": POLICY_KIND,
        "architecture": policy.architecture(),
        "normalizer": policy.normalizer(),
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
        "safetensors_file": st_path.name,
        "sha256": hashlib.sha256(blob).hexdigest(),
        "size_bytes": len(blob),
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "library": {"efold_lib": __version__, "torch": torch.__version__.split("+")[0], "numpy": np.__version__},
        "metadata": metadata,
    }
    text = json.dumps(sidecar, indent=2, allow_nan=False) + "\n"
    st_path.parent.mkdir(parents=True, exist_ok=True)
    sc_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(st_path, blob)
    atomic_write(sc_path, text.encode("utf-8"))
    return sidecar


def save_policy(
    policy: NormalizedMLPPolicy, directory: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None
) -> Path:
    """Save ``policy`` as ``<directory>/policy.safetensors`` + ``<directory>/policy.json``.

    Both files are written atomically (temp file + ``os.replace``); the sidecar records the
    SHA-256 of the safetensors file and ``metadata`` (see :func:`save_policy_files`).
    Returns the directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_policy_files(policy, directory / SAFETENSORS_NAME, directory / SIDECAR_NAME, metadata)
    return directory


def _read_sidecar(path: Path) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            sidecar = json.load(fh)
    except FileNotFoundError:
        raise PolicyLoadError(f"policy sidecar {path} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PolicyLoadError(f"policy sidecar {path} is not valid JSON: {exc}") from None
    if not isinstance(sidecar, dict):
        raise PolicyLoadError(f"policy sidecar {path} must hold a JSON object")
    version = sidecar.get("format_version")
    if not isinstance(version, int) or version < 1 or version > FORMAT_VERSION:
        raise PolicyLoadError(
            f"policy sidecar {path}: unsupported format_version {version!r} (this library reads 1..{FORMAT_VERSION})"
        )
    if not isinstance(sidecar.get("sha256"), str):
        raise PolicyLoadError(f"policy sidecar {path} has no 'sha256' of its safetensors file")
    return sidecar


def load_policy_files(
    safetensors_path: str | os.PathLike[str],
    sidecar_path: str | os.PathLike[str],
    backend: str = "auto",
) -> NormalizedMLPPolicy:
    """Load a safetensors policy after checking its SHA-256 against the JSON sidecar.

    Raises:
        PolicyLoadError: a file is missing, the hash does not match, or the content is
            malformed or does not match the declared architecture.
    """
    _check_backend(backend)
    st_path, sc_path = Path(safetensors_path), Path(sidecar_path)
    sidecar = _read_sidecar(sc_path)
    try:
        blob = st_path.read_bytes()
    except FileNotFoundError:
        raise PolicyLoadError(f"policy weights {st_path} not found") from None
    expected = sidecar["sha256"].lower()
    actual = hashlib.sha256(blob).hexdigest()
    if actual != expected:
        raise PolicyLoadError(
            f"SHA-256 mismatch for {st_path}: expected {expected} (from {sc_path.name}), actual {actual}; "
            "the file is corrupt, truncated or was modified"
        )
    from safetensors.torch import load as st_load

    try:
        tensors = st_load(blob)
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types
        raise PolicyLoadError(f"{st_path} is not a valid safetensors file: {exc}") from None
    arch = sidecar.get("architecture") or {}
    norm = sidecar.get("normalizer") or {}
    try:
        if arch.get("activation", "relu") != "relu" or arch.get("output", "tanh") != "tanh":
            raise ValueError(f"unsupported activation/output {arch.get('activation')}/{arch.get('output')}")
        hidden = [int(h) for h in arch["hidden"]]
        input_keys = tuple(arch.get("input_keys", DEFAULT_INPUT_KEYS))
        dims = key_dims(int(arch.get("goal_dim", GOAL_DIM)))
        input_dim = sum(dims[k] for k in input_keys)
        actor = MLPActor(input_dim, int(arch.get("act_dim", ACT_DIM)), hidden)
        actor_sd = {k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")}
        actor.load_state_dict(actor_sd, strict=True)
        policy = NormalizedMLPPolicy(
            actor,
            tensors["o_mean"].numpy(),
            tensors["o_std"].numpy(),
            tensors["g_mean"].numpy(),
            tensors["g_std"].numpy(),
            clip_obs=_none_to_inf(norm.get("clip_obs", 200.0)),
            clip_range=_none_to_inf(norm.get("clip_range", 5.0)),
            input_keys=input_keys,
            backend=backend,
            name=(sidecar.get("metadata") or {}).get("name") or st_path.parent.name,
            metadata=sidecar,
        )
    except (KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise PolicyLoadError(f"{st_path} does not match its sidecar {sc_path.name}: {exc!r}") from None
    return policy


def load_policy_dir(directory: str | os.PathLike[str], backend: str = "auto") -> NormalizedMLPPolicy:
    """Load ``<directory>/policy.safetensors`` after verifying it against ``policy.json``."""
    directory = Path(directory)
    if not directory.is_dir():
        raise PolicyLoadError(f"policy directory {directory} not found")
    return load_policy_files(directory / SAFETENSORS_NAME, directory / SIDECAR_NAME, backend=backend)
