"""Diagnostics of trained policies: what the critic's target clip cuts, how much a policy reads each input, and
what lead its rate input amounts to.

**The target clip** (:func:`return_clip_shares`, ``TrainConfig.target_clip``).

The public HER recipe clips the critic's TD target to ``[-1/(1-gamma), 0]``: every return of a sparse reward in
``[-1, 0]`` fits, but the paper's dense reward ``-d + r_b`` (``d`` up to pi rad, ``r_b = 1`` under 0.05 rad) has
returns outside it. Returns above 0 (a goal tracked within 0.05 rad for a while) are cut to 0, and returns below
``-1/(1-gamma)`` (about 1 rad of error sustained) are cut to the same floor, so the critic cannot tell those states
apart. :func:`return_clip_shares` measures both shares on the policy's own episodes of the training goals.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from efold_lib.env import make_env
from efold_lib.goals import HumanLike
from efold_lib.policy_nets import OBS_DIM

_INPUT_GROUPS: dict[str, slice] = {
    "observation": slice(0, OBS_DIM),
    "goal position": slice(OBS_DIM, OBS_DIM + 3),
    "goal quaternion": slice(OBS_DIM + 3, OBS_DIM + 7),
    "goal rate": slice(OBS_DIM + 7, OBS_DIM + 8),
}
"""The actor's input columns (observation, then desired goal: position, quaternion, and the rate when present)."""


def return_clip_shares(
    policy: Any,
    reward: str = "dense",
    episodes: int = 40,
    steps: int = 100,
    gamma: float = 0.98,
    max_speed: float = 2.0,
    seed: int = 0,
) -> dict[str, float]:
    """Roll ``policy`` on ``episodes`` human-like goal episodes of ``steps`` steps (the paper's training goals, at
    ``max_speed`` rad/s; the block is not stopped by a drop, as in training) and return, over all steps, the share
    of discounted returns ``G_t = sum_k gamma^k r_{t+k}`` (to the episode's end, no bootstrap) above the recipe
    clip's 0 and below its ``-1/(1-gamma)``, with the mean reward, the mean return and the share of steps paid a
    bonus (reward above 0). A truncated return is the least negative the true one can be, so the share below the
    floor is a lower bound."""
    if episodes < 1 or steps < 1 or not 0.0 < gamma < 1.0:
        raise ValueError(f"need episodes >= 1, steps >= 1 and 0 < gamma < 1, got {episodes}, {steps}, {gamma}")
    env = make_env(reward, max_steps=steps, terminate_on_drop=False, goal_rate=True)
    rng = np.random.default_rng(seed)
    rewards, returns = [], []
    try:
        for ep in range(int(episodes)):
            goal = HumanLike(int(rng.integers(2**31 - 1)), horizon=steps + 1, max_speed=max_speed)
            obs, _ = env.reset(seed=int(seed) + ep, options={"goal_source": goal})
            r = np.empty(steps)
            for t in range(steps):
                obs, r[t], _, _, _ = env.step(policy.act(obs))
            g = np.empty(steps)
            acc = 0.0
            for t in range(steps - 1, -1, -1):
                acc = r[t] + gamma * acc
                g[t] = acc
            rewards.append(r)
            returns.append(g)
    finally:
        env.close()
    r_all, g_all = np.concatenate(rewards), np.concatenate(returns)
    floor = -1.0 / (1.0 - gamma)
    return {
        "share_above_0": float(np.mean(g_all > 0.0)),
        "share_below_floor": float(np.mean(g_all < floor)),
        "floor": floor,
        "mean_reward": float(r_all.mean()),
        "mean_return": float(g_all.mean()),
        "share_paid_bonus": float(np.mean(r_all > 0.0)),
        "episodes": int(episodes),
        "steps": int(steps),
    }


def input_weight_norms(policy: Any) -> dict[str, float]:
    """How strongly ``policy``'s first layer reads each input group: the Euclidean norm of each input's column of
    the first weight matrix, in normalised input units (each input enters as ``(x - mean) / std``), then the median
    over the group's inputs (``"goal rate"`` only for a policy with 8 goal entries).

    A warm-started rate input (:mod:`efold_lib.training.warmstart`) begins at 0; this says how far it has grown
    next to the pose inputs it must be weighed against."""
    actor = getattr(policy, "actor", None)
    if actor is None or not hasattr(actor, "layers"):
        raise ValueError("input_weight_norms needs an MLP policy (efold_lib.policies.NormalizedMLPPolicy)")
    w = next(iter(actor.layers())).weight.detach().cpu().numpy()
    cols = np.linalg.norm(w, axis=0)
    out = {}
    for name, sl in _INPUT_GROUPS.items():
        if sl.start < cols.size:
            out[name] = float(np.median(cols[sl]))
    return out


def implied_lead(
    policy: Any, episodes: int = 6, rate: float = 1.0, max_lead_s: float = 0.3, seed: int = 0
) -> dict[str, float]:
    """What a goal-rate policy does with the rate, expressed as a lead: at states of its own held-goal episodes,
    the action change from showing the rate ``rate`` (rad/s) is compared with the action change from turning the
    goal ahead by ``dpsi`` rad at rate 0; the ``dpsi`` that matches best, divided by ``rate``, is the implied lead
    (s), searched on a grid of ``max_lead_s / 120`` s within ``+-max_lead_s``.

    Returns the median and quartiles over the states and both signs of the rate, and ``unexplained``: the median
    share of the rate's action change that no goal turn reproduces (0 for a policy behind the lead predictor,
    near 1 when the rate acts some other way, e.g. as damping). A policy without the rate entry raises
    ``ValueError``."""
    from efold_lib.rotations import quat_yaw, z_quat

    if int(getattr(policy, "goal_dim", 8)) != 8:  # a wrapper without goal_dim (the lead predictor) may read it
        raise ValueError("implied_lead needs a policy that reads the goal's rate (goal_dim 8)")
    if not (rate > 0 and max_lead_s > 0 and episodes >= 1):
        raise ValueError("rate and max_lead_s must be > 0 and episodes >= 1")
    env = make_env("sparse", goal_rate=True)
    states = []
    try:
        for ep in range(int(episodes)):
            obs, _ = env.reset(seed=seed + ep)
            for t in range(60):
                obs, *_ = env.step(policy.act(obs))
                if t % 10 == 5:
                    states.append({k: np.array(v, copy=True) for k, v in obs.items()})
    finally:
        env.close()

    def act(obs: dict[str, Any], dpsi: float, r: float) -> np.ndarray:
        g = np.array(obs["desired_goal"], dtype=np.float64)
        g[3:7], g[7] = z_quat(quat_yaw(g[3:7]) + dpsi), r
        return np.asarray(policy.act({**obs, "desired_goal": g}), dtype=np.float64)

    grid = np.linspace(-max_lead_s, max_lead_s, 241)
    leads, unexplained = [], []
    for obs in states:
        base = act(obs, 0.0, 0.0)
        for r in (rate, -rate):
            change = act(obs, 0.0, r) - base
            size = float(np.linalg.norm(change))
            if size < 1e-9:
                continue
            turned = np.stack([act(obs, d * r, 0.0) - base for d in grid])  # the goal turned d seconds ahead
            errs = np.linalg.norm(turned - change, axis=-1)
            i = int(np.argmin(errs))
            leads.append(float(grid[i]))
            unexplained.append(float(errs[i] / size))
    if not leads:
        return {"median_s": 0.0, "q25_s": 0.0, "q75_s": 0.0, "unexplained": 1.0, "states": len(states)}
    q25, med, q75 = np.percentile(leads, [25, 50, 75])
    return {
        "median_s": float(med),
        "q25_s": float(q25),
        "q75_s": float(q75),
        "unexplained": float(np.median(unexplained)),
        "states": len(states),
    }


def rate_input_rows(policies: dict[str, Any]) -> list[dict[str, Any]]:
    """For each ``label -> policy`` (a name, a path or an object): :func:`input_weight_norms` and, when it reads
    the goal's rate, :func:`implied_lead`."""
    from efold_lib.evaluation.anticipation import policy_from_spec

    rows = []
    for label, spec in policies.items():
        pol = policy_from_spec(spec)
        row: dict[str, Any] = {"policy": label}
        if hasattr(pol, "actor"):
            row["weights"] = input_weight_norms(pol)
        if int(getattr(pol, "goal_dim", 8)) == 8:
            row["lead"] = implied_lead(pol)
        rows.append(row)
    return rows


def implied_lead_window(result: dict[str, Any], run: str, first: int, last: int) -> dict[str, Any]:
    """The median implied lead (s) of ``rate-input``'s rows (``rate_input.json``) averaged over the kept epochs
    ``first..last`` of ``run`` (labels ``"<run> epoch N"``): the mean, and the epochs it spans. The lead the
    anticipation A/Bs of ``docs/experiments.md`` compare."""
    from efold_lib.evaluation.speed import kept_epoch_labels

    rows = {r["policy"]: r for r in result["rows"] if "lead" in r}
    span = kept_epoch_labels(rows, run, first, last)
    return {"mean": float(np.mean([rows[label]["lead"]["median_s"] for label in span.values()])), "epochs": list(span)}


def kept_epochs(top_dir: Any) -> dict[str, Any]:
    """``epoch N -> policy folder`` for every kept epoch of a run's ``top/`` folder, in epoch order."""
    from pathlib import Path

    dirs = sorted(d for d in Path(top_dir).glob("epoch_*") if d.is_dir())
    if not dirs:
        raise ValueError(f"{top_dir}: no kept epochs (epoch_NNNN folders)")
    return {f"epoch {int(d.name.split('_')[1])}": d for d in dirs}


def rate_input_markdown(rows: list[dict[str, Any]], command: str = "") -> str:
    """``rate_input.md``: what the columns mean, then :func:`rate_input_rows` as a markdown table."""
    counts = sorted({int(r["lead"]["states"]) for r in rows if r.get("lead") and "states" in r["lead"]})
    states = "/".join(str(c) for c in counts) or "the"
    lines = [
        "# What the goal-rate input does: weights and implied lead",
        "",
        *([f"Generated by `{command}`.", ""] if command else []),
        "Column norm: the Euclidean norm of an input's column of the actor's first weight matrix, in normalised input "
        f"units, median over the group. Implied lead: at {states} states of the policy's own held-goal episodes, "
        "the goal turn ahead (as a lead of s at 1 rad/s) whose action change best matches showing a rate of "
        "+-1 rad/s; the last column is the share of the rate's action change that no goal turn reproduces "
        "(`efold_lib.training.diagnostics.implied_lead`). A lead predictor of L s gives L and 0.",
        "",
        "| policy | first-layer column norm: observation / goal quaternion / goal rate (median) | implied lead (s): "
        "median (quartiles) | share of the rate's effect no goal turn explains |",
        "|---|---|---|---:|",
    ]
    for r in rows:
        w, ld = r.get("weights") or {}, r.get("lead")
        norms = " / ".join(f"{w[k]:.3f}" if k in w else "-" for k in ("observation", "goal quaternion", "goal rate"))
        lead = f"{ld['median_s']:+.3f} ({ld['q25_s']:+.3f} to {ld['q75_s']:+.3f})" if ld else "-"
        rest = f"{ld['unexplained']:.2f}" if ld else "-"
        lines.append(f"| {r['policy']} | {norms} | {lead} | {rest} |")
    return "\n".join(lines) + "\n"
