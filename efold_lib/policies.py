"""Policies for the block-rotation task behind one interface: ``act(obs) -> action``; load one by name or path.

Every policy takes the task's dict observation (``observation`` (61,),
``achieved_goal`` (7,), ``desired_goal`` (7,)) and returns a float32 action of
shape (20,) in [-1, 1]. A batch -- the same dict with a leading dimension N on
every array -- gives an (N, 20) array.

:func:`load_policy` resolves names (``"efold-authors"``, ``"zero"``, ``"random"``,
anything under ``data/policies/<name>/``) and paths (a policy directory, a
``.safetensors`` with its sidecar, a legacy ``.pt`` tuple, a Stable-Baselines3 ``.zip``).
This module also re-exports the parts, one concept per module:

* :mod:`efold_lib.policy_nets` -- the :class:`Policy` interface, :class:`MLPActor`,
  :class:`NormalizedMLPPolicy` (torch and NumPy forwards that agree within 1e-5),
  the baselines :class:`ZeroPolicy` and :class:`RandomPolicy`, :func:`average_policies`;
* :mod:`efold_lib.policy_files` -- the shipped format, *safetensors + a JSON sidecar*
  (:func:`save_policy` writes both atomically; :func:`load_policy_dir` checks the
  SHA-256 before it parses a byte), and :class:`PolicyLoadError`;
* :mod:`efold_lib.policy_legacy` -- legacy ``.pt`` tuples (:data:`LEGACY_NUMPY_GLOBALS`);
* :mod:`efold_lib.policy_sb3` -- Stable-Baselines3 TD3/DDPG zips.

Nothing here executes code from a file: there is no ``pickle.load`` and every
``torch.load`` runs with ``weights_only=True`` (the legacy ``.pt`` files need a
handful of numpy globals, allowed one by one in :data:`LEGACY_NUMPY_GLOBALS`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from efold_lib.paths import PEERS_DIR, POLICIES_DIR
from efold_lib.policy_files import (  # noqa: F401
    FORMAT_VERSION,
    POLICY_KIND,
    SAFETENSORS_NAME,
    SIDECAR_NAME,
    PolicyLoadError,
    _read_sidecar,
    file_sha256,
    load_policy_dir,
    load_policy_files,
    save_policy,
    save_policy_files,
)
from efold_lib.policy_legacy import (
    LEGACY_NUMPY_GLOBALS,
    load_legacy_checkpoint,
    policy_from_legacy_checkpoint,
)
from efold_lib.policy_nets import (  # noqa: F401
    ACT_DIM,
    BACKENDS,
    DEFAULT_INPUT_KEYS,
    GOAL_DIM,
    KEY_DIMS,
    OBS_DIM,
    MLPActor,
    NormalizedMLPPolicy,
    Policy,
    RandomPolicy,
    ZeroPolicy,
    _check_backend,
    average_policies,
)
from efold_lib.policy_sb3 import load_sb3_zip, policy_from_sb3_actor_state_dict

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

AUTHORS_NAME: str = "efold-authors"
AUTHORS_PT: Path = PEERS_DIR / "efold-authors-rotatez-v0.pt"
AUTHORS_SAFETENSORS: Path = PEERS_DIR / "efold-authors-rotatez-v0.safetensors"
BUILTIN_NAMES: tuple[str, ...] = (AUTHORS_NAME, "random", "zero")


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


def policy_origin(name: str) -> str:
    """One line on where the shipped policy ``data/policies/<name>/`` comes from: its run and epoch, and for a
    median-seed choice (:mod:`efold_lib.training.median_seed`) the seeds it was chosen from. ``""`` when the
    sidecar says nothing about it (or there is no such policy)."""
    try:
        meta = _read_sidecar(POLICIES_DIR / str(name) / SIDECAR_NAME).get("metadata") or {}
    except PolicyLoadError:
        return ""
    if not isinstance(meta, dict) or not meta.get("run"):
        return ""
    line = f"{meta['run']} at epoch {meta.get('epoch', '?')}"
    sel = meta.get("selection")
    if isinstance(sel, dict) and "final_validation" in sel:  # a median-seed choice
        finals = sel.get("final_validation") or {}
        line += f", the median of {len(finals)} finished seed(s) by final validation"
        if sel.get("provisional"):
            line += f" (provisional: {sel.get('min_seeds', 3)} needed)"
    elif isinstance(sel, dict) and "ranking" in sel:  # the run's selection rule (efold_lib.training.select_run)
        line += (
            f", rank 1 of {len(sel.get('ranking') or [])} on the selection trials after the screen against "
            f"{sel.get('reference', '?')} ({len(sel.get('passed') or [])} of {len(sel.get('candidates') or [])} "
            "candidates passed it)"
        )
    return line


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
