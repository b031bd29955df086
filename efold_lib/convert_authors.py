"""One-off: convert the EFOLD authors' released actor (.pt) to safetensors + a JSON sidecar.

Reads ``data/peers/efold-authors-rotatez-v0.pt`` -- a legacy (pre-zip) ``torch.save`` of
``(o_mean, o_std, g_mean, g_std, actor_state_dict)`` with numpy arrays -- WITHOUT running
pickled code: ``torch.load(weights_only=True)`` inside
``torch.serialization.safe_globals`` that allows only the numpy globals the file names
(``numpy.core.multiarray._reconstruct``, ``numpy.ndarray``, ``numpy.dtype``,
``numpy.dtypes.Float32DType``; see ``efold_lib.policies.LEGACY_NUMPY_GLOBALS``).

Writes ``data/peers/efold-authors-rotatez-v0.safetensors`` and
``data/peers/efold-authors-rotatez-v0.json`` (the sidecar ``load_policy("efold-authors")``
verifies), then checks that the converted policy gives the same actions as the original.

Usage: ``python -m efold_lib.convert_authors [--source PATH] [--force]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from efold_lib.paths import REPO_DIR
from efold_lib.policies import (
    AUTHORS_PT,
    AUTHORS_SAFETENSORS,
    LEGACY_NUMPY_GLOBALS,
    file_sha256,
    load_legacy_checkpoint,
    load_policy_files,
    policy_from_legacy_checkpoint,
    save_policy_files,
)

EXPECTED_PT_SHA256 = "20f29842ef3a665dbe9b51b76292398c19cb702f4db7e09194097ad91ae70db6"
UPSTREAM_REPO = "Hao-yang-Wang/Real-time-Dexterous-Telemanipulation-with-an-End-Effect-Oriented-Learning-based-Approach"
UPSTREAM_PATH = "saved_models/HandManipulateBlockRotateZ-v0/model.pt"
UPSTREAM_COMMIT = "388186266115628f5ab61283386f288a6e4c9acc"


def _global_name(entry: object) -> str:
    if isinstance(entry, tuple):
        return str(entry[1])
    return f"{entry.__module__}.{entry.__qualname__}"  # type: ignore[attr-defined]


def _repo_relative(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(REPO_DIR)) if path.is_relative_to(REPO_DIR) else str(path)


def main(argv: list[str] | None = None) -> int:
    """Convert, verify and report; returns a process exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=AUTHORS_PT, help="the authors' .pt (default: %(default)s)")
    parser.add_argument(
        "--force", action="store_true", help="convert even if the source SHA-256 is not the released one"
    )
    args = parser.parse_args(argv)

    pt_sha = file_sha256(args.source)
    if pt_sha != EXPECTED_PT_SHA256 and not args.force:
        print(
            f"error: {args.source} has SHA-256 {pt_sha}, expected {EXPECTED_PT_SHA256} (use --force)", file=sys.stderr
        )
        return 1

    o_mean, o_std, g_mean, g_std, state = load_legacy_checkpoint(args.source)  # weights-only
    policy = policy_from_legacy_checkpoint(args.source, name="efold-authors")
    layer_sizes = [
        [int(state[f"{n}.weight"].shape[1]), int(state[f"{n}.weight"].shape[0])] for n in policy.actor.layer_names
    ]

    st_path = AUTHORS_SAFETENSORS
    sc_path = st_path.with_suffix(".json")
    metadata = {
        "name": "efold-authors",
        "description": (
            "EFOLD authors' released DDPG+HER actor for HandManipulateBlockRotateZ "
            "(trained on v0, runs unchanged on v1)"
        ),
        "license": "Apache-2.0",
        "notice": "data/peers/NOTICE.md (keep it with any redistribution)",
        "source": {
            "repository": UPSTREAM_REPO,
            "path": UPSTREAM_PATH,
            "commit": UPSTREAM_COMMIT,
            "local_copy": _repo_relative(args.source),
            "format": "legacy (pre-zip) torch.save of (o_mean, o_std, g_mean, g_std, actor_state_dict), numpy arrays",
            "sha256": pt_sha,
            "size_bytes": args.source.stat().st_size,
        },
        "conversion": {
            "script": "python -m efold_lib.convert_authors",
            "loader": "torch.load(weights_only=True) with torch.serialization.safe_globals",
            "allowed_globals": sorted({_global_name(g) for g in LEGACY_NUMPY_GLOBALS}),
            "needed_globals": [
                "numpy.core.multiarray._reconstruct",
                "numpy.ndarray",
                "numpy.dtype",
                "numpy.dtypes.Float32DType",
            ],
        },
        "layer_sizes": {n: s for n, s in zip(policy.actor.layer_names, layer_sizes)},
        "input_processing": {
            "order": ["observation", "desired_goal"],
            "steps": (
                "each of observation (61) and desired_goal (7): clip to [-200, 200], (x - mean) / std, "
                "clip to [-5, 5]; concatenate [observation, goal]"
            ),
            "clip_obs": 200.0,
            "clip_range": 5.0,
        },
    }
    sidecar = save_policy_files(policy, st_path, sc_path, metadata)

    # Verify: the converted policy must give the original's actions.
    converted = load_policy_files(st_path, sc_path)
    rng = np.random.default_rng(0)
    batch = {
        "observation": o_mean + o_std * rng.standard_normal((256, 61)),
        "desired_goal": g_mean + g_std * rng.standard_normal((256, 7)),
        "achieved_goal": np.zeros((256, 7)),
    }
    diff = float(np.abs(converted.act(batch) - policy.act(batch)).max())
    if diff > 0.0:
        print(f"error: converted actions differ by {diff}", file=sys.stderr)
        return 1
    assert file_sha256(st_path) == sidecar["sha256"]
    print(f"source      {args.source} sha256={pt_sha}")
    print(f"safetensors {st_path} sha256={sidecar['sha256']} ({sidecar['size_bytes']} bytes)")
    print(f"sidecar     {sc_path}")
    print(f"layers      {layer_sizes}; max |action diff| on 256 inputs = {diff}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
