"""Policies for the block-rotation task behind one interface: ``act(obs) -> action``.

Every policy takes the task's dict observation (``observation`` (61,),
``achieved_goal`` (7,), ``desired_goal`` (7,)) and returns a float32 action of
shape (20,) in [-1, 1]. A batch -- the same dict with a leading dimension N on
every array -- gives an (N, 20) array.

Shipped policies are stored as *safetensors + a JSON sidecar*:

* ``<dir>/policy.safetensors`` -- tensors ``o_mean``, ``o_std``, ``g_mean``,
  ``g_std`` (normaliser statistics) and ``actor.fc1.weight``, ``actor.fc1.bias``,
  ..., ``actor.action_out.weight``, ``actor.action_out.bias`` (the MLP actor);
* ``<dir>/policy.json`` -- format version, architecture, normaliser settings,
  the SHA-256 of the safetensors file and the writer's metadata.

:func:`save_policy` writes both atomically; :func:`load_policy_dir` checks the
SHA-256 before it parses a byte. :func:`load_policy` resolves names
(``"efold-authors"``, ``"zero"``, ``"random"``, anything under
``data/policies/<name>/``) and paths (a policy directory, a ``.safetensors``
with its sidecar, a legacy ``.pt`` tuple, a Stable-Baselines3 ``.zip``).

:class:`NormalizedMLPPolicy` has a torch forward (:meth:`~NormalizedMLPPolicy.act_torch`) and
a pure-NumPy one (:meth:`~NormalizedMLPPolicy.act_numpy`) that agree within 1e-5; by default
(``backend="auto"``) one observation goes through NumPy and a batch through torch.

Nothing here executes code from a file: there is no ``pickle.load`` and every
``torch.load`` runs with ``weights_only=True`` (the legacy ``.pt`` files need a
handful of numpy globals, allowed one by one in :data:`LEGACY_NUMPY_GLOBALS`).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import zipfile
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from efold_lib.common import atomic_write, finite_or_none
from efold_lib.paths import PEERS_DIR, POLICIES_DIR

__all__ = [
    "ACT_DIM",
    "AUTHORS_PT",
    "AUTHORS_SAFETENSORS",
    "FORMAT_VERSION",
    "GOAL_DIM",
    "LEGACY_NUMPY_GLOBALS",
    "MLPActor",
    "NormalizedMLPPolicy",
    "OBS_DIM",
    "Policy",
    "PolicyLoadError",
    "RandomPolicy",
    "ZeroPolicy",
    "available_policies",
    "average_policies",
    "file_sha256",
    "load_legacy_checkpoint",
    "load_policy",
    "load_policy_dir",
    "load_policy_files",
    "load_sb3_zip",
    "policy_from_legacy_checkpoint",
    "policy_from_sb3_actor_state_dict",
    "save_policy",
    "save_policy_files",
]

OBS_DIM: int = 61
GOAL_DIM: int = 7
ACT_DIM: int = 20
FORMAT_VERSION: int = 1
POLICY_KIND: str = "efold.normalized_mlp_policy"
SAFETENSORS_NAME: str = "policy.safetensors"
SIDECAR_NAME: str = "policy.json"

AUTHORS_NAME: str = "efold-authors"
AUTHORS_PT: Path = PEERS_DIR / "efold-authors-rotatez-v0.pt"
AUTHORS_SAFETENSORS: Path = PEERS_DIR / "efold-authors-rotatez-v0.safetensors"
BACKENDS: tuple[str, ...] = ("auto", "torch", "numpy")
BUILTIN_NAMES: tuple[str, ...] = (AUTHORS_NAME, "random", "zero")

#: Default order of the actor's input: ``[observation, desired_goal]`` (the authors').
DEFAULT_INPUT_KEYS: tuple[str, ...] = ("observation", "desired_goal")
#: Size of each dict entry the actor may read.
KEY_DIMS: dict[str, int] = {"observation": OBS_DIM, "desired_goal": GOAL_DIM, "achieved_goal": GOAL_DIM}
#: Which normaliser statistics each key uses (goals share the goal statistics).
_KEY_STATS: dict[str, str] = {"observation": "o", "desired_goal": "g", "achieved_goal": "g"}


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


class PolicyLoadError(ValueError):
    """A policy file or name could not be loaded (missing, tampered, malformed or unsafe)."""


@runtime_checkable
class Policy(Protocol):
    """Anything that maps a (batch of) dict observation(s) to action(s)."""

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Return a float32 action (20,) in [-1, 1], or (N, 20) for a batch of N observations."""
        ...


# --------------------------------------------------------------------------- helpers


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _batch_shape(obs: Mapping[str, Any]) -> tuple[int, ...]:
    """Leading (batch) shape of a dict observation: () for one, (N,) for a batch."""
    if "observation" in obs:
        arr = np.asarray(obs["observation"])
        return tuple(arr.shape[:-1])
    for value in obs.values():
        arr = np.asarray(value)
        return tuple(arr.shape[:-1])
    raise ValueError("empty observation dict")


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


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


# --------------------------------------------------------------------------- models


class MLPActor(nn.Module):
    """Deterministic MLP actor: Linear+ReLU hidden layers, Linear+tanh output.

    Layers are named ``fc1`` ... ``fcK`` and ``action_out`` so the authors' state dict
    loads as is.

    Args:
        input_dim: size of the (normalised, concatenated) input.
        action_dim: number of actions (20 for the Shadow hand).
        hidden: sizes of the hidden layers.
    """

    def __init__(self, input_dim: int, action_dim: int = ACT_DIM, hidden: Sequence[int] = (256, 256, 256)) -> None:
        super().__init__()
        self.input_dim = int(input_dim)
        self.action_dim = int(action_dim)
        self.hidden: tuple[int, ...] = tuple(int(h) for h in hidden)
        self.layer_names: tuple[str, ...] = tuple(f"fc{i + 1}" for i in range(len(self.hidden))) + ("action_out",)
        sizes = (self.input_dim, *self.hidden, self.action_dim)
        for name, n_in, n_out in zip(self.layer_names, sizes[:-1], sizes[1:]):
            self.add_module(name, nn.Linear(n_in, n_out))

    def layers(self) -> list[nn.Linear]:
        """The Linear layers, input to output."""
        return [getattr(self, name) for name in self.layer_names]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map (N, input_dim) normalised inputs to (N, action_dim) actions in [-1, 1]."""
        *hidden, out = self.layers()
        for layer in hidden:
            x = torch.relu(layer(x))
        return torch.tanh(out(x))


class NormalizedMLPPolicy:
    """An :class:`MLPActor` behind the authors' input normaliser.

    Input processing (per entry of ``input_keys``, then concatenated in that order):
    ``x = clip(x, -clip_obs, clip_obs)``, ``x = (x - mean) / std``,
    ``x = clip(x, -clip_range, clip_range)``. ``observation`` uses ``o_mean/o_std``;
    ``desired_goal`` and ``achieved_goal`` use ``g_mean/g_std``. Preprocessing runs in
    float64 and the torch network in float32, like the authors' code (the NumPy
    forward takes the same float32 input and accumulates in float64).

    Args:
        actor: the network.
        o_mean, o_std: observation statistics, shape (61,).
        g_mean, g_std: goal statistics, shape (7,).
        clip_obs: clip of the raw inputs (``inf`` for none).
        clip_range: clip of the normalised inputs (``inf`` for none).
        input_keys: dict entries fed to the actor, in order.
        backend: ``"auto"`` (NumPy for one observation, torch for a batch), ``"torch"`` or
            ``"numpy"`` -- which forward :meth:`act` uses (see :meth:`act`).
        name: a label (for reports).
        metadata: free-form information (e.g. read from the sidecar).
    """

    def __init__(
        self,
        actor: MLPActor,
        o_mean: Any,
        o_std: Any,
        g_mean: Any,
        g_std: Any,
        clip_obs: float = 200.0,
        clip_range: float = 5.0,
        input_keys: Sequence[str] = DEFAULT_INPUT_KEYS,
        backend: str = "auto",
        name: str | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.actor = actor.eval()
        self.o_mean = np.asarray(o_mean, dtype=np.float32).reshape(-1).copy()
        self.o_std = np.asarray(o_std, dtype=np.float32).reshape(-1).copy()
        self.g_mean = np.asarray(g_mean, dtype=np.float32).reshape(-1).copy()
        self.g_std = np.asarray(g_std, dtype=np.float32).reshape(-1).copy()
        self.clip_obs = float(clip_obs)
        self.clip_range = float(clip_range)
        self.input_keys: tuple[str, ...] = tuple(input_keys)
        self.name = name
        self.metadata: dict[str, Any] = dict(metadata or {})
        if self.o_mean.shape != (OBS_DIM,) or self.o_std.shape != (OBS_DIM,):
            raise ValueError(f"o_mean/o_std must have shape ({OBS_DIM},), got {self.o_mean.shape}/{self.o_std.shape}")
        if self.g_mean.shape != (GOAL_DIM,) or self.g_std.shape != (GOAL_DIM,):
            raise ValueError(f"g_mean/g_std must have shape ({GOAL_DIM},), got {self.g_mean.shape}/{self.g_std.shape}")
        if not (
            np.all(np.isfinite(self.o_std))
            and np.all(self.o_std > 0)
            and np.all(np.isfinite(self.g_std))
            and np.all(self.g_std > 0)
        ):
            raise ValueError("normaliser std must be finite and > 0")
        unknown = [k for k in self.input_keys if k not in KEY_DIMS]
        if unknown or not self.input_keys:
            raise ValueError(f"input_keys must be a non-empty sequence of {sorted(KEY_DIMS)}, got {self.input_keys}")
        if sum(KEY_DIMS[k] for k in self.input_keys) != actor.input_dim:
            raise ValueError(
                f"input_keys {self.input_keys} give {sum(KEY_DIMS[k] for k in self.input_keys)} inputs, "
                f"actor takes {actor.input_dim}"
            )
        if actor.action_dim != ACT_DIM:
            raise ValueError(f"actor must output {ACT_DIM} actions, got {actor.action_dim}")
        _check_backend(backend)
        self.backend = backend
        stats = {"o": (self.o_mean, self.o_std), "g": (self.g_mean, self.g_std)}
        self._in_mean = np.concatenate([stats[_KEY_STATS[k]][0] for k in self.input_keys]).astype(np.float64)
        self._in_std = np.concatenate([stats[_KEY_STATS[k]][1] for k in self.input_keys]).astype(np.float64)
        self._np_cache_key: tuple[Any, ...] | None = None
        self._np_layers: list[tuple[np.ndarray, np.ndarray]] = []

    # -- properties
    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer sizes."""
        return self.actor.hidden

    def __repr__(self) -> str:
        return (
            f"NormalizedMLPPolicy(name={self.name!r}, input_keys={self.input_keys}, hidden={self.hidden}, "
            f"clip_obs={self.clip_obs}, clip_range={self.clip_range}, backend={self.backend!r})"
        )

    # -- input processing
    def preprocess(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Clip, normalise, clip and concatenate: (N, input_dim) float32 (N=1 for one observation)."""
        try:
            parts = [np.asarray(obs[k], dtype=np.float64) for k in self.input_keys]
        except KeyError as exc:
            raise ValueError(f"observation dict lacks {exc.args[0]!r}; needs {self.input_keys}") from None
        for key, part in zip(self.input_keys, parts):
            if part.shape[-1:] != (KEY_DIMS[key],) or part.ndim > 2:
                raise ValueError(
                    f"obs[{key!r}] must have shape ({KEY_DIMS[key]},) or (N, {KEY_DIMS[key]}), got {part.shape}"
                )
        x = np.concatenate([p.reshape(-1, p.shape[-1]) for p in parts], axis=1)
        np.clip(x, -self.clip_obs, self.clip_obs, out=x)
        x -= self._in_mean
        x /= self._in_std
        np.clip(x, -self.clip_range, self.clip_range, out=x)
        return x.astype(np.float32)

    # -- forwards
    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Action(s) for one observation (-> (20,)) or a batch (-> (N, 20)), float32 in [-1, 1].

        ``backend="torch"``: :meth:`act_torch`; ``"numpy"``: :meth:`act_numpy`; ``"auto"``
        (default): NumPy for one observation, torch for a batch. The two agree within 1e-5;
        "auto" exists because a batch-1 torch call on a small, busy CPU pays OpenMP
        thread wake-ups (measured ~20 ms per call next to MuJoCo stepping on 2 cores,
        against ~0.1 ms in NumPy), while large batches are faster in torch.
        """
        if self.backend == "numpy" or (self.backend == "auto" and len(_batch_shape(obs)) == 0):
            return self.act_numpy(obs)
        return self.act_torch(obs)

    __call__ = act

    def act_torch(self, obs: Mapping[str, Any]) -> np.ndarray:
        """:meth:`act` through the torch actor (under ``torch.inference_mode``)."""
        single = len(_batch_shape(obs)) == 0
        x = torch.from_numpy(self.preprocess(obs))
        if single:
            y = self._forward_one(x)
        else:
            with torch.inference_mode():
                y = self.actor(x)
        action = y.numpy()
        return action[0] if single else action

    def _forward_one(self, x: torch.Tensor) -> torch.Tensor:
        """Batch-1 fast path: plain functional calls (no module call machinery)."""
        with torch.inference_mode():
            *hidden, out = self.actor.layers()
            for layer in hidden:
                x = torch.relu_(torch.nn.functional.linear(x, layer.weight, layer.bias))
            return torch.tanh_(torch.nn.functional.linear(x, out.weight, out.bias))

    def _numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """float64 (W^T, b) per layer, re-read whenever a parameter changed."""
        params = list(self.actor.parameters())
        key = tuple((p.data_ptr(), p._version) for p in params)
        if key != self._np_cache_key:
            self._np_layers = [
                (
                    np.ascontiguousarray(layer.weight.detach().cpu().numpy().T, dtype=np.float64),
                    layer.bias.detach().cpu().numpy().astype(np.float64),
                )
                for layer in self.actor.layers()
            ]
            self._np_cache_key = key
        return self._np_layers

    def act_numpy(self, obs: Mapping[str, Any]) -> np.ndarray:
        """:meth:`act` in pure NumPy; same actions as the torch path within 1e-5.

        It takes the same float32 network input as the torch path but accumulates in
        float64 (as fast as float32 here): two float32 paths with different summation
        orders can differ by ~1e-5 on this network, float64 stays within ~6e-6 of torch.
        """
        single = len(_batch_shape(obs)) == 0
        x = self.preprocess(obs).astype(np.float64)
        *hidden, (w_out, b_out) = self._numpy_layers()
        for w, b in hidden:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        y = x @ w_out
        y += b_out
        np.tanh(y, out=y)
        y = y.astype(np.float32)
        return y[0] if single else y

    # -- (de)serialisation helpers
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors as stored in ``policy.safetensors``."""
        tensors = {
            "o_mean": torch.from_numpy(self.o_mean.copy()),
            "o_std": torch.from_numpy(self.o_std.copy()),
            "g_mean": torch.from_numpy(self.g_mean.copy()),
            "g_std": torch.from_numpy(self.g_std.copy()),
        }
        for key, value in self.actor.state_dict().items():
            tensors[f"actor.{key}"] = value.detach().cpu().to(torch.float32).contiguous().clone()
        return tensors

    def architecture(self) -> dict[str, Any]:
        """The sidecar's ``architecture`` entry."""
        return {
            "type": "mlp",
            "obs_dim": OBS_DIM,
            "goal_dim": GOAL_DIM,
            "act_dim": ACT_DIM,
            "input_keys": list(self.input_keys),
            "input_dim": self.actor.input_dim,
            "hidden": list(self.hidden),
            "layers": list(self.actor.layer_names),
            "activation": "relu",
            "output": "tanh",
        }

    def normalizer(self) -> dict[str, Any]:
        """The sidecar's ``normalizer`` entry (``null`` clip = no clipping)."""
        return {
            "clip_obs": finite_or_none(self.clip_obs),
            "clip_range": finite_or_none(self.clip_range),
            "order": "x = clip(x, -clip_obs, clip_obs); x = (x - mean) / std; x = clip(x, -clip_range, clip_range)",
            "stats": {"observation": "o_mean/o_std", "desired_goal": "g_mean/g_std", "achieved_goal": "g_mean/g_std"},
        }


class ZeroPolicy:
    """Baseline that always returns zero actions."""

    name = "zero"

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Zeros of shape (20,) or (N, 20)."""
        return np.zeros((*_batch_shape(obs), ACT_DIM), dtype=np.float32)

    __call__ = act


class RandomPolicy:
    """Baseline with seeded uniform actions in [-1, 1].

    Args:
        seed: seed of the NumPy generator (same seed -> same action sequence).
    """

    name = "random"

    def __init__(self, seed: int | None = 0) -> None:
        self.seed(seed)

    def seed(self, seed: int | None) -> None:
        """Restart the action sequence from ``seed``."""
        self._seed = seed
        self.rng = np.random.default_rng(seed)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Uniform float32 actions of shape (20,) or (N, 20)."""
        return self.rng.uniform(-1.0, 1.0, size=(*_batch_shape(obs), ACT_DIM)).astype(np.float32)

    __call__ = act


# --------------------------------------------------------------------------- safetensors + sidecar


def average_policies(policies: Sequence[NormalizedMLPPolicy], name: str | None = None) -> NormalizedMLPPolicy:
    """The uniform average of several policies of one training run: stochastic weight averaging (SWA) of the
    exported actors, e.g. of the epochs a plateaued run visits (Izmailov et al., 2018, average the weights of SGD's
    late iterates; with a constant learning rate they orbit a wide optimum whose centre often generalises better).

    The first layer sees normalised inputs, ``W (x - m) / s + b``, and each epoch has its own ``m``, ``s``; so that
    layer is averaged in raw-input coordinates (``W / s`` and ``b - W m / s``, exact up to the input clips) and then
    expressed in the normaliser of the *last* policy given, which the result keeps. The other layers are averaged
    as they are. Averaging only makes sense within one run (one basin of the loss): averaging independent runs gives
    a useless network, and this function cannot tell them apart, so measure the result (``evaluate --rank``).

    Raises:
        ValueError: no policies, or policies with different architectures, input keys or clips.
    """
    policies = list(policies)
    if not policies:
        raise ValueError("average_policies needs at least one policy")
    for p in policies:
        if not isinstance(p, NormalizedMLPPolicy):
            raise ValueError(f"only MLP policies can be averaged, got {type(p).__name__}")
    ref = policies[-1]
    for p in policies:
        if (p.architecture(), p.clip_obs, p.clip_range) != (ref.architecture(), ref.clip_obs, ref.clip_range):
            raise ValueError(f"cannot average {p!r} with {ref!r}: the architectures or clips differ")
    first = ref.actor.layer_names[0]
    sums: dict[str, np.ndarray] = {}
    for p in policies:
        sd = {k: v.detach().cpu().double().numpy() for k, v in p.actor.state_dict().items()}
        w, b = sd[f"{first}.weight"], sd[f"{first}.bias"]
        sd[f"{first}.weight"] = w / p._in_std  # raw-input coordinates
        sd[f"{first}.bias"] = b - (w / p._in_std) @ p._in_mean
        for k, v in sd.items():
            sums[k] = sums.get(k, 0.0) + v / len(policies)
    w_raw = sums[f"{first}.weight"]
    sums[f"{first}.weight"] = w_raw * ref._in_std  # back into the reference normaliser
    sums[f"{first}.bias"] = sums[f"{first}.bias"] + w_raw @ ref._in_mean
    actor = MLPActor(ref.actor.input_dim, ref.actor.action_dim, ref.hidden)
    actor.load_state_dict({k: torch.from_numpy(v.astype(np.float32)) for k, v in sums.items()}, strict=True)
    return NormalizedMLPPolicy(
        actor,
        ref.o_mean,
        ref.o_std,
        ref.g_mean,
        ref.g_std,
        clip_obs=ref.clip_obs,
        clip_range=ref.clip_range,
        input_keys=ref.input_keys,
        backend=ref.backend,
        name=name or f"average of {len(policies)}",
    )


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
        input_dim = sum(KEY_DIMS[k] for k in input_keys)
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


# --------------------------------------------------------------------------- legacy .pt (weights-only)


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


# --------------------------------------------------------------------------- Stable-Baselines3 zips (no unpickling)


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


# --------------------------------------------------------------------------- names and paths


def available_policies() -> list[str]:
    """Names :func:`load_policy` knows: built-ins plus every ``data/policies/<name>/`` with a sidecar."""
    names = ["zero", "random"]
    if AUTHORS_SAFETENSORS.is_file() or AUTHORS_PT.is_file():
        names.insert(0, AUTHORS_NAME)
    if POLICIES_DIR.is_dir():
        names += sorted(
            d.name
            for d in POLICIES_DIR.iterdir()
            if d.is_dir() and (d / SIDECAR_NAME).is_file() and d.name not in BUILTIN_NAMES
        )
    return names


def _load_authors(backend: str) -> NormalizedMLPPolicy:
    if AUTHORS_SAFETENSORS.is_file():
        return load_policy_files(AUTHORS_SAFETENSORS, AUTHORS_SAFETENSORS.with_suffix(".json"), backend=backend)
    if AUTHORS_PT.is_file():
        return policy_from_legacy_checkpoint(AUTHORS_PT, backend=backend, name=AUTHORS_NAME)
    raise PolicyLoadError(f"the authors' actor is missing: neither {AUTHORS_SAFETENSORS} nor {AUTHORS_PT} exists")


def _load_path(path: Path, backend: str) -> NormalizedMLPPolicy:
    if path.is_dir():
        return load_policy_dir(path, backend=backend)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        return load_policy_files(path, path.with_suffix(".json"), backend=backend)
    if suffix == ".json":
        return load_policy_files(path.with_suffix(".safetensors"), path, backend=backend)
    if suffix in (".pt", ".pth"):
        return policy_from_legacy_checkpoint(path, backend=backend)
    if suffix == ".zip":
        return load_sb3_zip(path, backend=backend)
    raise PolicyLoadError(f"unknown policy file type {path} (expected a directory, .safetensors, .pt/.pth or SB3 .zip)")


def load_policy(name_or_path: str | os.PathLike[str], **kw: Any) -> Policy:
    """Load a policy by name or path.

    Names: ``"efold-authors"`` (the converted safetensors in ``data/peers``, or a weights-only
    load of the original ``.pt`` if the conversion is missing), ``"zero"``, ``"random"``
    (keyword ``seed``, default 0) and any ``data/policies/<name>/`` (e.g. ``"dense"``,
    ``"sparse"``, ``"best"``). Paths: a directory with ``policy.safetensors`` + ``policy.json``,
    a ``.safetensors`` with its ``.json`` sidecar beside it, a legacy ``.pt`` tuple, or an SB3
    ``.zip`` (see :func:`load_sb3_zip`).

    Keyword ``backend`` (``"auto"``/``"torch"``/``"numpy"``, see :meth:`NormalizedMLPPolicy.act`)
    selects the forward of MLP policies; ``seed`` seeds ``"random"`` (ignored otherwise).

    Raises:
        PolicyLoadError: unknown name (the message lists :func:`available_policies`) or a file
            that is missing, tampered, malformed or would execute code.
    """
    backend = kw.pop("backend", "auto")
    seed = kw.pop("seed", 0)
    _check_backend(backend)
    if kw:
        raise TypeError(f"load_policy() got unexpected keyword arguments {sorted(kw)}")
    if isinstance(name_or_path, str):
        name = name_or_path
        if name == "zero":
            return ZeroPolicy()
        if name == "random":
            return RandomPolicy(seed)
        if name in (AUTHORS_NAME, "authors"):
            return _load_authors(backend)
        if (
            re.fullmatch(r"[\w.-]+", name)
            and not name.startswith(".")
            and (POLICIES_DIR / name / SIDECAR_NAME).is_file()
        ):
            return load_policy_dir(POLICIES_DIR / name, backend=backend)
    path = Path(name_or_path).expanduser()
    if path.exists():
        return _load_path(path, backend)
    raise PolicyLoadError(
        f"unknown policy {str(name_or_path)!r}: not a known name or an existing path; "
        f"available: {', '.join(available_policies())}"
    )
