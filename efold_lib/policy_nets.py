"""What a policy is: the interface, the MLP actor behind the authors' normaliser, the baselines.

Every policy takes the task's dict observation (``observation`` (61,),
``achieved_goal`` (7,), ``desired_goal`` (7,)) and returns a float32 action of
shape (20,) in [-1, 1]. A batch -- the same dict with a leading dimension N on
every array -- gives an (N, 20) array (:class:`Policy`).

With the environment's ``goal_rate`` option the goals have an eighth entry, the rotational speed (rad/s) of
the goal and of the block (:mod:`efold_lib.env`). The goal layouts are prefix-compatible: a policy trained on
7-entry goals reads the first 7 entries of 8-entry ones and acts as before; a policy trained with the rate
(``goal_dim = 8``) refuses 7-entry goals with a ``ValueError``.

:class:`NormalizedMLPPolicy` has a torch forward (:meth:`~NormalizedMLPPolicy.act_torch`) and
a pure-NumPy one (:meth:`~NormalizedMLPPolicy.act_numpy`) that agree within 1e-5; by default
(``backend="auto"``) one observation goes through NumPy and a batch through torch.
:class:`ZeroPolicy` and :class:`RandomPolicy` are the baselines; :func:`average_policies`
averages the weights of several MLP policies of one run.

How policies are stored and read: :mod:`efold_lib.policy_files` (safetensors + sidecar),
:mod:`efold_lib.policy_legacy` (legacy ``.pt``), :mod:`efold_lib.policy_sb3` (SB3 zips);
by name or path: :func:`efold_lib.policies.load_policy`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from efold_lib.common import finite_or_none

__all__ = [
    "ACT_DIM",
    "BACKENDS",
    "DEFAULT_INPUT_KEYS",
    "GOAL_DIM",
    "GOAL_DIMS",
    "KEY_DIMS",
    "MLPActor",
    "NormalizedMLPPolicy",
    "OBS_DIM",
    "Policy",
    "RandomPolicy",
    "ZeroPolicy",
    "average_policies",
    "key_dims",
]

OBS_DIM: int = 61
GOAL_DIM: int = 7
#: Goal widths a policy may have: the pose (7) and the pose plus its rotational speed (8, ``goal_rate``).
GOAL_DIMS: tuple[int, ...] = (7, 8)
ACT_DIM: int = 20
BACKENDS: tuple[str, ...] = ("auto", "torch", "numpy")

#: Default order of the actor's input: ``[observation, desired_goal]`` (the authors').
DEFAULT_INPUT_KEYS: tuple[str, ...] = ("observation", "desired_goal")
#: Size of each dict entry the actor may read.
KEY_DIMS: dict[str, int] = {"observation": OBS_DIM, "desired_goal": GOAL_DIM, "achieved_goal": GOAL_DIM}
#: Which normaliser statistics each key uses (goals share the goal statistics).
_KEY_STATS: dict[str, str] = {"observation": "o", "desired_goal": "g", "achieved_goal": "g"}


def key_dims(goal_dim: int = GOAL_DIM) -> dict[str, int]:
    """Size of each dict entry an actor with ``goal_dim``-entry goals reads (:data:`KEY_DIMS` for 7)."""
    if goal_dim not in GOAL_DIMS:
        raise ValueError(f"goal_dim must be one of {GOAL_DIMS}, got {goal_dim!r}")
    return {"observation": OBS_DIM, "desired_goal": int(goal_dim), "achieved_goal": int(goal_dim)}


@runtime_checkable
class Policy(Protocol):
    """Anything that maps a (batch of) dict observation(s) to action(s)."""

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Return a float32 action (20,) in [-1, 1], or (N, 20) for a batch of N observations."""
        ...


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
        g_mean, g_std: goal statistics, shape (7,), or (8,) for a policy that reads the goal's rate
            (their length is the policy's ``goal_dim``).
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
        if self.g_mean.shape not in [(n,) for n in GOAL_DIMS] or self.g_std.shape != self.g_mean.shape:
            raise ValueError(
                f"g_mean/g_std must both have shape (7,) or (8,), got {self.g_mean.shape}/{self.g_std.shape}"
            )
        self.goal_dim: int = int(self.g_mean.shape[0])
        self.key_dims: dict[str, int] = key_dims(self.goal_dim)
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
        if sum(self.key_dims[k] for k in self.input_keys) != actor.input_dim:
            raise ValueError(
                f"input_keys {self.input_keys} give {sum(self.key_dims[k] for k in self.input_keys)} inputs, "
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
        for i, (key, part) in enumerate(zip(self.input_keys, parts)):
            n = self.key_dims[key]
            if key != "observation" and part.ndim in (1, 2) and part.shape[-1] in GOAL_DIMS and part.shape[-1] > n:
                parts[i] = part = part[..., :n]  # a longer goal layout starts with this one (the module docstring)
            if part.shape[-1:] != (n,) or part.ndim > 2:
                hint = " (this policy reads the goal's rate: make the env with goal_rate=True)" if n == 8 else ""
                raise ValueError(f"obs[{key!r}] must have shape ({n},) or (N, {n}), got {part.shape}{hint}")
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
            "goal_dim": self.goal_dim,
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


# --------------------------------------------------------------------------- weight averaging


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
