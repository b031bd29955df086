"""``python -m efold_lib bench``: what the project costs on this machine, measured in one run.

Every measurement runs in a **fresh interpreter** (a ``spawn`` process, one at a time), so its peak
memory (``ru_maxrss``) is its own and one measurement's caches do not help the next. All of them
run in one call, so their *ratios* hold on a noisy machine even when the absolute numbers move.

=========================  ==================================================================================
measurement                what is timed
=========================  ==================================================================================
``physics``                ``mujoco.mj_step`` x 20 substeps (one control step) on the hand model: the floor
``physics_nstep``          the same 20 substeps as one ``mj_step(model, data, nstep=20)`` call
``env_step``               ``EfoldBlockEnv.step`` through ``make_env`` (TimeLimit and checks included)
``upstream_env_step``      gymnasium-robotics' ``HandManipulateBlockRotateZ-v1`` ``step``: the *before* of the
                           environment's speed work (vectorised observation, cheaper checks)
``reward``                 ``compute_reward`` on a HER batch of 256 goals, vectorised vs one call per sample
``policy``                 the shipped MLP, batch 1: NumPy path vs torch path (us per call)
``rollout_action``         a training rollout's action selection: SB3's torch ``predict`` vs EfoldDDPG's NumPy
                           actor (the *before* and *after* of that speed work)
``her_sample``             one HER minibatch from a full 10^6-transition buffer: SB3's ``sample`` vs the cached
                           sampler of ``EfoldHerReplayBuffer`` (and that the batches are the same)
``train_<recipe>``         SB3 training of each recipe after warm-up: env steps/s, gradient steps/s, the
                           ratio to the bare environment and core-seconds per 10,000 env steps (this
                           process's CPU plus the rollout collector's, where it has one)
``teleop_<sensor>``        the teleoperation loop's compute per step (p50/p99, ms) with each sensor, without
``teleop_<sensor>_render`` and with the 240x240 live view rendered every step (the app's renderer, no MSAA)
=========================  ==================================================================================

``--quick`` shortens every measurement (for CI); the full bench takes about 3-4 minutes on 2 cores.
:func:`soak` (``python -m efold_lib soak``) is the long-run check: a real-time teleoperation session that
samples memory and loop timing every few seconds.
"""

from __future__ import annotations

import json
import math
import os
import resource
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from multiprocessing import get_context
from typing import Any

import numpy as np

from efold_lib.bench_training import PROFILES, TRAIN_RECIPES, _m_profile, _m_train, m_her_sample, m_rollout_action
from efold_lib.common import machine_info, machine_label
from efold_lib.goals import DT
from efold_lib.profiling import call_rate

__all__ = ["MEASUREMENTS", "bench_markdown", "rss_mb", "run_bench", "run_measurement", "soak"]

SUBSTEPS = 20


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def rss_mb() -> float:
    """Current resident memory of this process (MB), from ``/proc/self/statm`` (``ru_maxrss`` elsewhere)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        return _peak_rss_mb()


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


# ---------------------------------------------------------------------------- measurements
def m_physics(seconds: float) -> dict[str, Any]:
    import mujoco

    from efold_lib.env import make_env

    env = make_env(reward="sparse")
    env.reset(seed=0)
    u = env.unwrapped
    model, data = u.model, u.data
    assert u.n_substeps == SUBSTEPS, u.n_substeps

    def one() -> None:
        for _ in range(SUBSTEPS):
            mujoco.mj_step(model, data)

    rate, n = call_rate(one, seconds)
    env.close()
    return {"steps_per_s": rate, "us_per_step": 1e6 / rate, "calls": n}


def m_physics_nstep(seconds: float) -> dict[str, Any]:
    import mujoco

    from efold_lib.env import make_env

    env = make_env(reward="sparse")
    env.reset(seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data
    rate, n = call_rate(lambda: mujoco.mj_step(model, data, nstep=SUBSTEPS), seconds)
    env.close()
    return {"steps_per_s": rate, "us_per_step": 1e6 / rate, "calls": n}


def _env_rate(env: Any, seconds: float) -> tuple[float, int]:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(256, 20))
    env.reset(seed=0)
    k = [0]

    def one() -> None:
        _, _, term, trunc, _ = env.step(actions[k[0] % 256])
        k[0] += 1
        if term or trunc:
            env.reset()

    return call_rate(one, seconds)


def m_env_step(seconds: float) -> dict[str, Any]:
    from efold_lib.env import make_env

    env = make_env(reward="dense", max_steps=100)
    rate, n = _env_rate(env, seconds)
    env.close()
    return {"steps_per_s": rate, "us_per_step": 1e6 / rate, "calls": n}


def m_upstream_env_step(seconds: float) -> dict[str, Any]:
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    env = gymnasium.make("HandManipulateBlockRotateZ-v1", max_episode_steps=100)
    rate, n = _env_rate(env, seconds)
    env.close()
    return {"steps_per_s": rate, "us_per_step": 1e6 / rate, "calls": n}


def m_reward(seconds: float) -> dict[str, Any]:
    from efold_lib.env import make_env

    env = make_env(reward="dense")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    ach = np.repeat(obs["achieved_goal"][None], 256, axis=0)
    des = ach.copy()
    q = rng.normal(size=(256, 4))
    des[:, 3:] = q / np.linalg.norm(q, axis=1, keepdims=True)
    infos = [{}] * 256
    vec, _ = call_rate(lambda: u.compute_reward(ach, des, infos), seconds / 2)
    loop, _ = call_rate(lambda: [u.compute_reward(ach[i], des[i], {}) for i in range(256)], seconds / 2, min_calls=5)
    env.close()
    return {
        "batch": 256,
        "vectorised_us_per_batch": 1e6 / vec,
        "per_sample_loop_us_per_batch": 1e6 / loop,
        "speedup": vec / loop,
    }


def m_policy(seconds: float) -> dict[str, Any]:
    import torch

    from efold_lib.env import make_env
    from efold_lib.policies import load_policy

    torch.set_num_threads(1)
    env = make_env(reward="dense")
    obs, _ = env.reset(seed=0)
    out: dict[str, Any] = {}
    for name in ("best", "efold-authors"):
        try:
            pol = load_policy(name)
        except Exception as exc:  # noqa: BLE001 - a missing policy is reported, not fatal
            out[name] = {"error": str(exc).splitlines()[0]}
            continue
        a_np = pol.act_numpy(obs) if hasattr(pol, "act_numpy") else None
        a_th = pol.act_torch(obs) if hasattr(pol, "act_torch") else None
        r: dict[str, Any] = {}
        if a_np is not None:
            r["numpy_us"] = 1e6 / call_rate(lambda p=pol: p.act_numpy(obs), seconds / 4)[0]
        if a_th is not None:
            r["torch_us"] = 1e6 / call_rate(lambda p=pol: p.act_torch(obs), seconds / 4)[0]
        if a_np is not None and a_th is not None:
            r["max_abs_diff"] = float(np.max(np.abs(a_np - a_th)))
            r["numpy_speedup"] = r["torch_us"] / r["numpy_us"]
        r["act_us"] = 1e6 / call_rate(lambda p=pol: p.act(obs), seconds / 4)[0]
        out[name] = r
    env.close()
    return out


def _m_teleop(sensor: str, render: bool, seconds: float) -> dict[str, Any]:
    from efold_lib.env import make_env
    from efold_lib.policies import load_policy
    from efold_lib.teleop import StandInOperator, TeleopLoop, make_source

    env = make_env(reward="dense", max_steps=None)
    pol = load_policy("efold-authors")
    src = make_source(sensor, StandInOperator(seed=0), seed=0)
    total_ms: list[float] = []
    render_error = None

    def view(rec: Any, loop: Any) -> None:
        nonlocal render_error
        if render and render_error is None:
            try:
                env.render(camera="side", width=240, height=240, antialias=False)
            except Exception as exc:  # noqa: BLE001 - no OpenGL: say so
                render_error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"

    loop = TeleopLoop(pol, src, env=env, seed=0, view=view)
    n = max(25, int(round(seconds / DT * (0.5 if render else 1.0))))
    for _ in range(10):  # warm-up (renderer creation, first detections)
        loop.step()
    for _ in range(n):
        t0 = time.perf_counter()
        rec = loop.step()
        total_ms.append(1000.0 * (time.perf_counter() - t0))
        if rec.dropped:
            loop.reset()
    c = np.array([r.compute_ms for r in loop.records[10:]])
    s = np.array([r.sensor_ms for r in loop.records[10:]])
    tot = np.array(total_ms)
    loop.close()
    env.close()
    out = {
        "steps": int(n),
        "compute_ms_p50": _pct(c, 50),
        "compute_ms_p99": _pct(c, 99),
        "sensor_ms_p50": _pct(s, 50),
        "step_ms_p50": _pct(tot, 50),
        "step_ms_p99": _pct(tot, 99),
        "overruns_40ms": int(np.count_nonzero(tot > 40.0)),
    }
    if render:
        out["render_error"] = render_error
    return out


MEASUREMENTS: dict[str, Callable[[float], dict[str, Any]]] = {
    "physics": m_physics,
    "physics_nstep": m_physics_nstep,
    "env_step": m_env_step,
    "upstream_env_step": m_upstream_env_step,
    "reward": m_reward,
    "policy": m_policy,
    "rollout_action": m_rollout_action,
    "her_sample": m_her_sample,
    **{f"train_{r}": (lambda s, r=r: _m_train(r, s)) for r in TRAIN_RECIPES},
    **{f"train_profile_{p}": (lambda s, p=p: _m_profile(p, s)) for p in PROFILES},
    **{f"teleop_{k}": (lambda s, k=k: _m_teleop(k, False, s)) for k in ("script", "imu", "camera")},
    **{f"teleop_{k}_render": (lambda s, k=k: _m_teleop(k, True, s)) for k in ("script", "camera")},
}
"""Every measurement, by name: a function of its time budget (s) returning a dict."""

BUDGET_S: dict[str, float] = {
    "physics": 3,
    "physics_nstep": 3,
    "env_step": 3,
    "upstream_env_step": 3,
    "reward": 2,
    "policy": 4,
    "rollout_action": 3,
    "her_sample": 4,
    "train_ddpg": 20,
    "train_ddpg_compiled": 20,
    "train_ddpg_compiled_bf16": 20,
    "train_ddpg_compiled_bf16critic": 20,
    "train_ddpg_collector": 20,
    "train_ddpg_collector_bf16": 20,
    "train_ddpg_collector_bf16critic": 20,
    "train_ddpg_1to1": 20,
    **{f"train_profile_{p}": 100 for p in PROFILES},
    "train_tqc": 20,
    "train_sac": 20,
    "teleop_script": 5,
    "teleop_imu": 5,
    "teleop_camera": 5,
    "teleop_script_render": 5,
    "teleop_camera_render": 5,
}
"""Seconds of timing per measurement in a full run (``--quick``: a fifth)."""


def run_measurement(name: str, seconds: float) -> dict[str, Any]:
    """Run one measurement in this process; adds ``peak_rss_mb`` and ``wall_s``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    t0 = time.perf_counter()
    out = MEASUREMENTS[name](seconds)
    out["wall_s"] = time.perf_counter() - t0
    out["peak_rss_mb"] = _peak_rss_mb()
    return out


def _machine() -> dict[str, Any]:
    """:func:`efold_lib.common.machine_info` plus the load average when the bench starts."""
    info = machine_info()
    try:
        info["loadavg_start"] = os.getloadavg()
    except OSError:  # pragma: no cover
        pass
    return info


def run_bench(
    quick: bool = False, only: list[str] | None = None, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the measurements (all, or ``only``), each in a fresh ``spawn`` process, one after the other."""
    names = list(MEASUREMENTS) if not only else list(only)
    unknown = [n for n in names if n not in MEASUREMENTS]
    if unknown:
        raise ValueError(f"unknown measurement(s) {unknown}; choose from {', '.join(MEASUREMENTS)}")
    scale = 0.2 if quick else 1.0
    results: dict[str, Any] = {}
    t0 = time.time()
    machine = _machine()
    for name in names:
        budget = BUDGET_S.get(name, 3.0) * scale
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
            try:
                results[name] = pool.submit(run_measurement, name, budget).result()
            except Exception as exc:  # noqa: BLE001 - one failed measurement is reported, the rest go on
                results[name] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        if progress is not None:
            progress(f"{name}: {_short(results[name])}")
    try:
        machine["loadavg_end"] = os.getloadavg()
    except OSError:  # pragma: no cover
        pass
    out = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "quick": bool(quick),
        "machine": machine,
        "results": results,
        "ratios": ratios(results),
        "elapsed_s": time.time() - t0,
    }
    return out


def _short(r: dict[str, Any]) -> str:
    keys = [
        k
        for k in ("steps_per_s", "env_steps_per_s", "compute_ms_p99", "step_ms_p99", "speedup", "peak_rss_mb")
        if k in r
    ]
    if "error" in r:
        return r["error"]
    return ", ".join(f"{k} {r[k]:.3g}" for k in keys) if keys else json.dumps(r)[:120]


def ratios(results: dict[str, Any]) -> dict[str, float]:
    """The ratios that hold on a noisy machine (each from numbers of the same run)."""

    def get(name: str, key: str) -> float:
        v = results.get(name, {}).get(key)
        return float(v) if isinstance(v, (int, float)) else math.nan

    phys = get("physics", "steps_per_s")
    env = get("env_step", "steps_per_s")
    out = {
        "env_step_vs_physics": phys / env,  # >1: the env's Python costs on top of the physics
        "upstream_env_step_vs_ours": env / get("upstream_env_step", "steps_per_s"),
        "physics_nstep_speedup": get("physics_nstep", "steps_per_s") / phys,
    }
    for r in TRAIN_RECIPES:
        out[f"train_{r}_vs_env"] = get(f"train_{r}", "env_steps_per_s") / env
    base = results.get("train_profile_eager", {})
    for p in PROFILES:
        prof = results.get(f"train_profile_{p}", {})
        if "train_s" not in prof:
            continue
        out[f"profile_{p}_env_steps_per_s_vs_env"] = prof["env_steps"] / prof["train_s"] / env
        if "train_cpu_s" in base:
            out[f"profile_{p}_train_core_s_vs_eager"] = prof["train_cpu_s"] / base["train_cpu_s"]
            out[f"profile_{p}_epoch_core_s_vs_eager"] = prof["epoch_cpu_s"] / base["epoch_cpu_s"]
            if "parts" in prof and "parts" in base:
                out[f"profile_{p}_recipe_epoch_core_s_vs_eager"] = recipe_epoch_cpu_s(prof) / recipe_epoch_cpu_s(base)
    return out


RECIPE_EVAL_EVERY = 2
"""Every recipe file validates every second epoch (``eval_every = 2``), so a campaign's mean epoch pays half a
validation."""


def recipe_epoch_cpu_s(profile: dict[str, Any], eval_every: int = RECIPE_EVAL_EVERY) -> float:
    """The mean core-seconds of one epoch of a :func:`efold_lib.profiling.profile_epoch` result when the run
    validates every ``eval_every``-th epoch: the training, the checkpoint, and ``1 / eval_every`` of the validation."""
    if isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 1:
        raise ValueError(f"eval_every must be an int >= 1, got {eval_every!r}")
    parts = profile["parts"]
    return float(profile["train_cpu_s"]) + parts["validation"]["cpu_s"] / eval_every + parts["checkpoint"]["cpu_s"]


def bench_markdown(res: dict[str, Any]) -> str:
    """The bench as a Markdown table (for the README)."""
    m = res["machine"]
    r = res["results"]
    rt = {k: math.nan if v is None else v for k, v in res["ratios"].items()}  # JSON writes NaN as null
    lines = [
        f"Measured by `python -m efold_lib bench{' --quick' if res['quick'] else ''}` on {machine_label(m)}, "
        f"Python {m.get('python')}, MuJoCo {m.get('mujoco')}, torch {m.get('torch')}, "
        f"{res['created']}; load average at the start {m.get('loadavg_start')}.",
        "",
        "| measurement | result | peak RSS (MB) |",
        "|---|---|---:|",
    ]

    def row(name: str, text: str) -> None:
        if name not in r:  # a bench run with --only: no row for what it did not measure
            return
        lines.append(f"| {name} | {text} | {r.get(name, {}).get('peak_rss_mb', math.nan):.0f} |")

    def val(name: str, key: str) -> float:
        v = r.get(name, {}).get(key)
        return float(v) if isinstance(v, (int, float)) else math.nan

    row(
        "physics",
        f"{val('physics', 'steps_per_s'):.0f} control steps/s (20 x mj_step, "
        f"{val('physics', 'us_per_step'):.0f} us each)",
    )
    row("physics_nstep", f"{val('physics_nstep', 'steps_per_s'):.0f} control steps/s (mj_step nstep=20)")
    row(
        "env_step",
        f"{val('env_step', 'steps_per_s'):.0f} steps/s ({val('env_step', 'us_per_step'):.0f} us); "
        f"physics / env = {rt['env_step_vs_physics']:.2f}",
    )
    row(
        "upstream_env_step",
        f"{val('upstream_env_step', 'steps_per_s'):.0f} steps/s "
        f"({val('upstream_env_step', 'us_per_step'):.0f} us): ours is "
        f"{rt['upstream_env_step_vs_ours']:.2f}x faster",
    )
    row(
        "reward",
        f"vectorised {val('reward', 'vectorised_us_per_batch'):.0f} us per 256-goal batch vs "
        f"{val('reward', 'per_sample_loop_us_per_batch'):.0f} us one by one "
        f"({val('reward', 'speedup'):.0f}x faster vectorised)",
    )
    for name, p in r.get("policy", {}).items():
        if isinstance(p, dict) and "numpy_us" in p:
            lines.append(
                f"| policy {name}, batch 1 | NumPy {p['numpy_us']:.0f} us, torch {p['torch_us']:.0f} us "
                f"(NumPy {p.get('numpy_speedup', math.nan):.1f}x), `act` {p['act_us']:.0f} us | "
                f"{r['policy'].get('peak_rss_mb', math.nan):.0f} |"
            )
    ra = r.get("rollout_action", {})
    if "numpy_us" in ra:
        row(
            "rollout_action",
            f"training rollout action (DDPG, 1 env): SB3 torch predict {ra['torch_us']:.0f} us, "
            f"NumPy actor {ra['numpy_us']:.0f} us ({ra['speedup']:.1f}x; max diff "
            f"{ra['max_abs_diff']:.1e})",
        )
    hs = r.get("her_sample", {})
    if "sb3_us" in hs:
        row(
            "her_sample",
            f"a HER minibatch of 256 from a full 10^6-transition buffer: SB3's sample {hs['sb3_us']:.0f} us, the "
            f"cached sampler {hs['cached_us']:.0f} us ({hs['speedup']:.1f}x; "
            + ("the same batches)" if hs["same"] else "DIFFERENT batches)"),
        )
    for rec in TRAIN_RECIPES:
        n = f"train_{rec}"
        row(
            n,
            f"{val(n, 'env_steps_per_s'):.0f} env steps/s, {val(n, 'gradient_steps_per_s'):.0f} gradient "
            f"steps/s ({val(n, 'gradient_steps_per_env_step'):.2f} per env step); "
            f"{100 * rt.get(n + '_vs_env', math.nan):.1f} % of the bare env's rate; "
            f"{val(n, 'core_s_per_10k_steps'):.1f} core-s per 10,000 env steps"
            + (f"; learner {r[n]['learner']}" if "learner" in r.get(n, {}) else "")
            + (
                f" (the learner waited {100 * val(n, 'learner_wait_s') / val(n, 'seconds'):.0f} % of the time for "
                f"rollouts, the collector {100 * val(n, 'collector_idle_s') / val(n, 'seconds'):.0f} % for the learner)"
                if "learner_wait_s" in r.get(n, {})
                else ""
            ),
        )
    for p in PROFILES:
        n, x = f"train_profile_{p}", r.get(f"train_profile_{p}", {})
        if "train_s" not in x:
            continue
        k = x["scale_to_epoch"]
        text = (
            f"{x['learner']}: one epoch ({x['cycles']} cycles, {x['env_steps']:,} env steps, "
            f"{x['gradient_steps']:,} gradient steps): training {x['train_s']:.1f} s wall / {x['train_cpu_s']:.1f} "
            f"core-s, validated epoch {x['epoch_s']:.1f} s / {x['epoch_cpu_s']:.1f} core-s; per 10,000-step epoch "
            f"{x['train_cpu_s'] * k:.1f} core-s training; "
            f"{100 * rt.get(f'profile_{p}_env_steps_per_s_vs_env', math.nan):.1f}"
            f" % of the bare env's rate while learning"
        )
        if p != "eager" and f"profile_{p}_train_core_s_vs_eager" in rt:
            text += (
                f"; core-s vs eager: training {rt[f'profile_{p}_train_core_s_vs_eager']:.2f}x, validated epoch "
                f"{rt[f'profile_{p}_epoch_core_s_vs_eager']:.2f}x"
            )
            if f"profile_{p}_recipe_epoch_core_s_vs_eager" in rt:
                text += (
                    f", mean epoch with the recipes' validation every {RECIPE_EVAL_EVERY} epochs "
                    f"{rt[f'profile_{p}_recipe_epoch_core_s_vs_eager']:.2f}x"
                )
        if x.get("overlapped_validation_s"):
            text += (
                f"; validation overlapped in the second process, done {x['overlapped_validation_s']:.1f} s "
                "after the epoch's start (its own core-seconds, about the validation's, are not in this row)"
            )
        row(n, text)
    for n in MEASUREMENTS:
        if n.startswith("teleop_"):
            x = r.get(n, {})
            extra = f"; render error: {x['render_error']}" if x.get("render_error") else ""
            row(
                n,
                f"compute p50 {val(n, 'compute_ms_p50'):.2f} / p99 {val(n, 'compute_ms_p99'):.2f} ms, whole "
                f"step p50 {val(n, 'step_ms_p50'):.2f} / p99 {val(n, 'step_ms_p99'):.2f} ms, "
                f"{x.get('overruns_40ms', 'n/a')} steps over 40 ms{extra}",
            )
    profiles = {p: r[f"train_profile_{p}"] for p in PROFILES if "parts" in r.get(f"train_profile_{p}", {})}
    if profiles:
        from efold_lib.profiling import profile_markdown

        lines += [
            "",
            "Where one epoch's time goes (wall-clock seconds and % of the epoch; `rollout_other` is SB3's loop, "
            "the exploration noise and the input normaliser):",
            "",
            profile_markdown(profiles),
        ]
    return "\n".join(lines) + "\n"


def soak(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """:func:`efold_lib.soak.soak` (kept here so ``bench.soak`` goes on working)."""
    from efold_lib.soak import soak as _soak

    return _soak(*args, **kwargs)
