"""Saved simulator states of the hand and block, and banks of them on disk.

A :class:`SimState` is what :meth:`efold_lib.env.EfoldBlockEnv.reset` needs to start an episode from a given
moment instead of upstream's settled reset pose: the MuJoCo model's joint positions ``qpos`` (``nq`` entries:
the 24 hand joints, then the block's free joint, position in m and quaternion ``w, x, y, z``) and velocities
``qvel`` (``nv`` entries, rad/s and m/s). The Shadow hand's actuators are position servos without activation
states, so these two arrays are the whole state a control step starts from (the commands are set by the next
action).

A :class:`StateBank` is many such states with what was going on at each: the goal the operator's stream sent
(rad), the block's z angle (rad), its tilt from upright (rad) and the operator's id. Banks are written as one
``.npz`` file of plain arrays plus a JSON ``meta`` string, atomically, and read with ``allow_pickle=False``: loading
a bank never runs code. :func:`load_bank` checks every array's shape and that every number is finite, so a
damaged file is an error, never a NaN in the simulator.

=========== ================ ======= ==============================================================
array       shape            unit    meaning
=========== ================ ======= ==============================================================
``qpos``    (N, nq)          rad, m  joint positions (hand joints, block position and quaternion)
``qvel``    (N, nv)          rad/s   joint velocities (hand joints, block linear and angular)
``goal``    (N,)             rad     the goal sent to the policy at that step
``angle``   (N,)             rad     the block's continuous z angle at that step
``tilt``    (N,)             rad     the block's tilt from upright (the env's ``info["tilt"]``)
``operator`` (N,)            --      the stand-in operator's seed of the session it came from
=========== ================ ======= ==============================================================
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from efold_lib.common import atomic_write

__all__ = ["BANK_ARRAYS", "SimState", "StateBank", "StateBankError", "check_state", "load_bank", "save_bank"]

BANK_ARRAYS = ("qpos", "qvel", "goal", "angle", "tilt", "operator")
"""The arrays of a bank file, in this order (the table above)."""


class StateBankError(ValueError):
    """A state bank file is missing, unreadable, damaged or does not fit the model."""


@dataclass(frozen=True)
class SimState:
    """One simulator state: ``qpos`` (nq,) and ``qvel`` (nv,), float64 copies."""

    qpos: np.ndarray
    qvel: np.ndarray


def check_state(state: Any, nq: int, nv: int) -> SimState:
    """``state`` (a :class:`SimState` or a mapping with ``qpos`` and ``qvel``) as a checked :class:`SimState`.

    Raises ``ValueError`` when an array is missing, not numeric, of the wrong length, or not finite, or when the
    block's quaternion (``qpos[-4:]``) is not a unit quaternion to within 1e-3 (before it is renormalised)."""
    if isinstance(state, SimState):
        parts = {"qpos": state.qpos, "qvel": state.qvel}
    elif isinstance(state, Mapping):
        parts = dict(state)
    else:
        raise ValueError(f"initial_state must be a SimState or a mapping of qpos and qvel, not {type(state).__name__}")
    out = {}
    for name, size in (("qpos", nq), ("qvel", nv)):
        if name not in parts:
            raise ValueError(f"initial_state has no {name}")
        try:
            a = np.array(parts[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"initial_state {name} must be numeric") from None
        if a.shape != (size,):
            raise ValueError(f"initial_state {name} must have shape ({size},), got {a.shape}")
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ValueError(f"initial_state {name} has non-finite entries at {bad}")
        out[name] = a
    norm = float(np.linalg.norm(out["qpos"][-4:]))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"initial_state: the block's quaternion qpos[-4:] has norm {norm:.4f}, not 1")
    out["qpos"][-4:] /= norm
    return SimState(out["qpos"], out["qvel"])


@dataclass(frozen=True)
class StateBank:
    """States with their context (see the module docstring); ``meta`` says how they were collected."""

    qpos: np.ndarray
    qvel: np.ndarray
    goal: np.ndarray
    angle: np.ndarray
    tilt: np.ndarray
    operator: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.qpos.shape[0])

    def state(self, i: int) -> SimState:
        """State ``i`` as a :class:`SimState` (copies)."""
        return SimState(self.qpos[i].copy(), self.qvel[i].copy())

    def select(self, index: Any) -> StateBank:
        """The bank of the states at ``index`` (a boolean mask or integer indices), with the same ``meta``."""
        return StateBank(*(getattr(self, k)[index] for k in BANK_ARRAYS), meta=dict(self.meta))

    @staticmethod
    def empty(nq: int, nv: int, meta: dict[str, Any] | None = None) -> StateBank:
        z = np.zeros(0)
        return StateBank(np.zeros((0, nq)), np.zeros((0, nv)), z, z, z, np.zeros(0, dtype=np.int64), dict(meta or {}))


def _checked_arrays(arrays: Mapping[str, Any], where: str) -> dict[str, np.ndarray]:
    missing = [k for k in BANK_ARRAYS if k not in arrays]
    if missing:
        raise StateBankError(f"{where}: no {', '.join(missing)}")
    out = {k: np.asarray(arrays[k]) for k in BANK_ARRAYS}
    n = out["qpos"].shape[0] if out["qpos"].ndim == 2 else -1
    if n < 0 or out["qvel"].ndim != 2 or out["qvel"].shape[0] != n:
        raise StateBankError(f"{where}: qpos and qvel must be (N, nq) and (N, nv) arrays of one N")
    for k in BANK_ARRAYS[2:]:
        if out[k].shape != (n,):
            raise StateBankError(f"{where}: {k} must have shape ({n},), got {out[k].shape}")
    for k in BANK_ARRAYS:
        if out[k].dtype.kind not in "fiu":
            raise StateBankError(f"{where}: {k} is not numeric ({out[k].dtype})")
        if not np.isfinite(out[k]).all():
            raise StateBankError(f"{where}: {k} has non-finite entries")
    out = {k: v.astype(np.int64 if k == "operator" else np.float64) for k, v in out.items()}
    return out


def save_bank(bank: StateBank, path: str | os.PathLike[str]) -> Path:
    """Write ``bank`` to ``path`` (``.npz``) atomically; returns the path."""
    arrays = _checked_arrays({k: getattr(bank, k) for k in BANK_ARRAYS}, "state bank")
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(bank.meta, sort_keys=True, allow_nan=False)), **arrays)
    return atomic_write(path, buf.getvalue())


def load_bank(path: str | os.PathLike[str], nq: int | None = None, nv: int | None = None) -> StateBank:
    """Read a bank written by :func:`save_bank` (never unpickles); with ``nq``/``nv``, check it fits the model.

    Raises :class:`StateBankError` when the file is missing or damaged or does not fit."""
    p = Path(path)
    if not p.is_file():
        raise StateBankError(f"no state bank at {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:  # a zip that is not one, or an object array
        raise StateBankError(f"{p}: not a readable state bank ({str(exc).splitlines()[0]})") from None
    arrays = _checked_arrays(raw, str(p))
    try:
        meta = json.loads(str(raw["meta"])) if "meta" in raw else {}
    except json.JSONDecodeError:
        raise StateBankError(f"{p}: its meta is not JSON") from None
    if not isinstance(meta, dict):
        raise StateBankError(f"{p}: its meta is not a JSON object")
    if (nq is not None and arrays["qpos"].shape[1] != nq) or (nv is not None and arrays["qvel"].shape[1] != nv):
        raise StateBankError(
            f"{p}: states of nq={arrays['qpos'].shape[1]}, nv={arrays['qvel'].shape[1]} do not fit a model of "
            f"nq={nq}, nv={nv}"
        )
    return StateBank(**arrays, meta=meta)
