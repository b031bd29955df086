"""How far a reduced-precision gradient step bends DDPG's gradients, on a trained run's own transitions.

The learner's ``bf16`` and ``bf16critic`` paths (:mod:`efold_lib.learner`) compute the same losses as the fp32
step with their matrix products in bfloat16. Whether that changes learning shows over many epochs (the A/B in
notebook 03); this module measures the one-step cause, reproducibly:

1. the model of a training checkpoint is rebuilt (weights, normaliser) with the checkpoint's config;
2. its exploring actor fills a fresh HER buffer with ``transitions`` env steps, as training would (action noise,
   random actions), with the normaliser frozen at the checkpoint's statistics;
3. one minibatch of ``transitions`` is drawn (HER relabelling included, NumPy seeded with ``seed``);
4. the critic loss's gradient on the critic's weights and the actor loss's gradient on the actor's weights are
   computed in fp32 and in each precision asked for, eagerly (compilation changes scheduling, not the arithmetic
   that autocast selects).

Each result is the cosine between the fp32 gradient and the reduced-precision one (all weights of a network
flattened together, and the actor's first layer alone, where the error of a back-propagated bf16 gradient is
largest), with the relative change of each loss. A cosine of 1 means the same direction.

Run it from Python::

    from efold_lib.training.grad_agreement import gradient_agreement, agreement_markdown
    print(agreement_markdown(gradient_agreement("data/checkpoints/paper-sparse-seed2/checkpoint.pt")))

``data/results/grad_agreement.md`` is :func:`agreement_table` over three shipped runs' checkpoints and three seeds.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np
import torch as th

from efold_lib.learner import BF16_PRECISIONS, cpu_bf16_units, make_losses


def _flat(tensors: list[th.Tensor]) -> th.Tensor:
    return th.cat([t.reshape(-1) for t in tensors])


def _cosine(a: th.Tensor, b: th.Tensor) -> float:
    return float(th.nn.functional.cosine_similarity(a.double(), b.double(), dim=0))


def _cells(r: dict[str, float]) -> str:
    """One row's cosines and loss changes as Markdown cells."""
    return (
        f"{r['critic']:.4f} | {r['actor']:.4f} | {r['actor_first_layer']:.4f} "
        f"| {100 * r['critic_loss_rel']:.2f} % | {100 * r['actor_loss_rel']:.2f} %"
    )


def _gradients(model: Any, data: Any, bf16: bool, actor_bf16: bool) -> dict[str, Any]:
    """The critic's and the actor's loss and weight gradients for one minibatch (eager)."""
    closs, aloss = make_losses(model, bf16, actor_bf16)
    critic_params = list(model.critic.parameters())
    actor_params = list(model.actor.parameters())
    c = closs(data.observations, data.actions, data.next_observations, data.rewards, data.dones)
    c_grads = th.autograd.grad(c, critic_params, allow_unused=True)
    a = aloss(data.observations)
    a_grads = th.autograd.grad(a, actor_params, allow_unused=True)
    c_grads = [g if g is not None else th.zeros_like(p) for g, p in zip(c_grads, critic_params, strict=True)]
    a_grads = [g if g is not None else th.zeros_like(p) for g, p in zip(a_grads, actor_params, strict=True)]
    # the actor's first layer: the first 2-d weight of its network (the features extractor has none)
    first = next(i for i, p in enumerate(actor_params) if p.dim() == 2)
    return {
        "critic_loss": float(c.detach()),
        "actor_loss": float(a.detach()),
        "critic": _flat(c_grads),
        "actor": _flat(a_grads),
        "actor_first_layer": a_grads[first].reshape(-1),
    }


def gradient_agreement(
    checkpoint: str | os.PathLike[str],
    transitions: int = 4096,
    seed: int = 0,
    precisions: tuple[str, ...] = BF16_PRECISIONS,
) -> dict[str, Any]:
    """The cosines between fp32 and each of ``precisions``' gradients on one minibatch of a checkpoint's run
    (see the module docstring). Returns ``{"checkpoint", "epoch", "transitions", "seed", "rows": {precision:
    {critic, actor, actor_first_layer, critic_loss_rel, actor_loss_rel}}}``, with a ``fp32`` row that compares
    the fp32 step with a second fp32 step on the same batch (cosines 1, changes 0: the measurement's own check).
    Raises ``ValueError`` for an unknown precision or fewer than 256 transitions; a checkpoint that fails its check
    raises :class:`~efold_lib.training.checkpoints.CheckpointError`."""
    from efold_lib.training.build import build_model, make_vec_env
    from efold_lib.training.checkpoints import read_checkpoint, restore
    from efold_lib.training.config import TrainConfig

    unknown = [p for p in precisions if p not in BF16_PRECISIONS]
    if unknown:
        raise ValueError(f"precisions must be among {', '.join(BF16_PRECISIONS)}, got {unknown}")
    if int(transitions) < 256:
        raise ValueError(f"transitions must be at least 256 (one minibatch of the recipe), got {transitions}")
    transitions = int(transitions)
    payload = read_checkpoint(checkpoint)
    cfg = TrainConfig.from_json(json.loads(payload["config"]))
    steps = -(-transitions // cfg.episode_steps) * cfg.episode_steps  # whole episodes
    build_cfg = dataclasses.replace(
        cfg, buffer_size=steps + cfg.episode_steps, compile=False, precision="fp32", collector="inline", seed=seed
    )
    venv = make_vec_env(build_cfg)
    try:
        model = build_model(build_cfg, venv)
        state = restore(model, venv, payload)
        venv.training = False  # the checkpoint's normaliser, unchanged by the rollouts
        model.learning_starts = 10**12  # rollouts only: no gradient step
        model.learn(total_timesteps=steps, progress_bar=False)
        np.random.seed(seed)
        data = model.replay_buffer.sample(transitions, env=venv)
        model.policy.set_training_mode(False)
        ref = _gradients(model, data, False, False)
        rows: dict[str, dict[str, float]] = {}
        for name in ("fp32", *precisions):
            # fp32 is computed a second time: the row checks that the measurement itself is repeatable
            got = _gradients(model, data, name != "fp32", name == "bf16")
            rows[name] = {
                "critic": _cosine(ref["critic"], got["critic"]),
                "actor": _cosine(ref["actor"], got["actor"]),
                "actor_first_layer": _cosine(ref["actor_first_layer"], got["actor_first_layer"]),
                "critic_loss_rel": abs(got["critic_loss"] - ref["critic_loss"]) / max(abs(ref["critic_loss"]), 1e-12),
                "actor_loss_rel": abs(got["actor_loss"] - ref["actor_loss"]) / max(abs(ref["actor_loss"]), 1e-12),
            }
    finally:
        venv.close()
    return {
        "checkpoint": str(checkpoint),
        "epoch": int(state.get("epoch", -1)),
        "transitions": transitions,
        "seed": int(seed),
        "rows": rows,
    }


def agreement_table(checkpoints: list[str], seeds: tuple[int, ...] = (0, 1, 2), transitions: int = 4096) -> str:
    """:func:`gradient_agreement` for every checkpoint and seed, as one Markdown table with the range of each
    precision's cosines under it (what ``data/results/grad_agreement.md`` holds). Raises ``ValueError`` when the
    fp32 self-check does not give cosines of 1."""
    from efold_lib.common import machine_info

    m = machine_info()
    lines = [
        f"Measured {m['utc']} on {m['machine']} ({m['cpu_count']} CPUs, {m['platform']}), torch {m.get('torch')}, "
        f"commit {str(m['git_commit'])[:10]}; bf16 units: {cpu_bf16_units()}. One minibatch of {transitions} "
        "transitions per row (HER relabelling included) from the checkpoint's own exploring rollouts; cosines "
        "with the fp32 gradient (a second fp32 step on the same batch gave 1 everywhere).",
        "",
        "| checkpoint | epoch | seed | precision | critic cos | actor cos | actor first layer cos "
        "| critic loss change | actor loss change |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    spans: dict[str, list[dict[str, float]]] = {}
    for c in checkpoints:
        for seed in seeds:
            res = gradient_agreement(c, transitions, seed)
            if abs(res["rows"]["fp32"]["actor"] - 1.0) > 1e-9 or abs(res["rows"]["fp32"]["critic"] - 1.0) > 1e-9:
                raise ValueError(f"{c}: the fp32 step does not agree with itself: {res['rows']['fp32']}")
            for name, r in res["rows"].items():
                if name == "fp32":
                    continue
                spans.setdefault(name, []).append(r)
                lines.append(f"| `{c}` | {res['epoch']} | {seed} | {name} | {_cells(r)} |")
    lines.append("")
    for name, rows in spans.items():
        parts = [
            f"{label} {min(r[k] for r in rows):.4f}-{max(r[k] for r in rows):.4f}"
            for k, label in (("critic", "critic"), ("actor", "actor"), ("actor_first_layer", "actor's first layer"))
        ]
        lines.append(f"* {name}, over {len(rows)} rows: cosine {', '.join(parts)}.")
    return "\n".join(lines) + "\n"


def agreement_markdown(result: dict[str, Any]) -> str:
    """``gradient_agreement``'s result as a Markdown table, with what was measured on what."""
    lines = [
        f"Gradient agreement with fp32 on `{result['checkpoint']}` (epoch {result['epoch']}), one minibatch of "
        f"{result['transitions']} transitions (seed {result['seed']}):",
        "",
        "| precision | critic cos | actor cos | actor first layer cos | critic loss change | actor loss change |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in result["rows"].items():
        lines.append(f"| {name} | {_cells(r)} |")
    return "\n".join(lines) + "\n"
