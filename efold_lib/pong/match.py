"""Pong games in the two control modes, and the paper's Table IV (Pong part).

========================  ===========================================================================
control mode              what moves the paddle
========================  ===========================================================================
``direct``                the operator's block angle *through the sensor* (simulated IMU or ArUco
                          camera on the stand-in player's block; the last valid reading is kept while
                          the sensor has none): the baseline, no robot in the loop
``telemanipulated``       the operator's angle through the same sensor is the end-effect goal of the
                          teleoperation loop (safety layer -> policy -> MuJoCo); the z angle of the
                          block *in the robot's hand* moves the paddle. A dropped block (or one turned
                          over on the palm, or a MuJoCo divergence) ends the game as a failure
========================  ===========================================================================

Game ``i`` of a series started with ``seed`` uses seed ``seed + i`` for the game (serves and
returns), the stand-in player, the sensor and the environment, in both modes: the two modes see
the same balls and the same player, ball for ball.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from typing import Any

import numpy as np

from efold_lib.common import machine_info, machine_label
from efold_lib.goals import DT
from efold_lib.paper import load_paper_tables
from efold_lib.paths import RESULTS_DIR
from efold_lib.pong.game import Joystick, PongConfig, PongGame
from efold_lib.pong.player import DEFAULT_FEEDBACK_GAIN, StandInPlayer
from efold_lib.teleop.sources import finite_number

__all__ = [
    "CONTROL_MODES",
    "PAPER_PONG",
    "PONG_SENSORS",
    "PONG_TABLE_DEFAULT",
    "play_game",
    "play_games",
    "pong_markdown",
    "pong_table",
]

CONTROL_MODES: tuple[str, ...] = ("direct", "telemanipulated")
PONG_SENSORS: tuple[str, ...] = ("imu", "camera", "none")
"""``none``: the operator's true angle, no sensor model (for comparisons only; the paper used IMU and camera)."""
PONG_TABLE_DEFAULT = RESULTS_DIR / "table4_pong.json"

_PAPER = load_paper_tables()
PAPER_PONG: dict[str, dict[str, int]] = _PAPER.pong
"""EFOLD, Table IV (Pong part): totals over 5 games with a human operator, as printed in the paper (``direct``,
``dense+camera``, ...; read from ``../shared/paper/efold-tables.json``, empty when that file is absent)."""


def _make_source(sensor: str, player: StandInPlayer, seed: int) -> Any:
    from efold_lib.teleop.sources import OperatorSource, SensorSource, make_camera_sensor, make_imu_sensor

    if sensor == "imu":
        return SensorSource(make_imu_sensor(seed=seed), player.operator, name="imu", calibrate_s=2.0)
    if sensor == "camera":
        return SensorSource(make_camera_sensor(seed=seed), player.operator, name="camera")
    if sensor == "none":
        return OperatorSource(player.operator, name="none")
    raise ValueError(f"unknown sensor {sensor!r}; use one of {', '.join(PONG_SENSORS)}")


def play_game(
    control: str = "telemanipulated",
    sensor: str = "camera",
    policy: Any = "efold-authors",
    seed: int = 0,
    config: PongConfig | None = None,
    joystick: Joystick | None = None,
    player: StandInPlayer | None = None,
    env: Any = None,
    max_seconds: float | None = None,
    keep_trace: bool = False,
    on_step: Callable[[PongGame, Any], None] | None = None,
    feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
) -> dict[str, Any]:
    """Play one game headless with the stand-in player; returns its score and measurements.

    Args:
        control: ``direct`` or ``telemanipulated`` (see the module docstring).
        sensor: ``imu``, ``camera`` or ``none``.
        policy: a policy name or object (``telemanipulated`` only).
        seed: the game's seed (game, player, sensor and environment).
        config, joystick: the game's settings and the angle-to-paddle mapping (defaults as documented there;
            the joystick's paddle size follows the game's).
        player: the stand-in player (default :class:`StandInPlayer` seeded ``seed``).
        env: an environment for telemanipulated play (default a new dense one, no time limit; closed after).
        max_seconds: a guard on the game's length (default 4 x the time the balls need at full rallies).
        keep_trace: also return per-step arrays (``t``, ``operator``, ``command``, ``block``, ``paddle``,
            ``aim``, ``ball_y``).
        on_step: called after every step with ``(game, record)`` (record: the teleop step record or ``None``).
        feedback_gain: the default player's correction by eye (0 = open loop; see :class:`StandInPlayer`).

    Returns:
        ``{control, sensor, policy, seed, hits, failures, drops, dropped, opponent_misses, steps, seconds,
        paddle_rms_fh, ...}``; telemanipulated play adds the loop's ``mse``, ``saturation_pct``,
        ``loop_ms_p50``/``p99`` and ``stopped_reason``.
    """
    if control not in CONTROL_MODES:
        raise ValueError(f"unknown control mode {control!r}; use one of {', '.join(CONTROL_MODES)}")
    if sensor not in PONG_SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; use one of {', '.join(PONG_SENSORS)}")
    cfg = config or PongConfig()
    js = joystick or Joystick(paddle_size=cfg.paddle_size)
    if abs(js.paddle_size - cfg.paddle_size) > 1e-12:
        raise ValueError(f"joystick paddle_size {js.paddle_size} differs from the game's {cfg.paddle_size}")
    game = PongGame(cfg, seed=seed)
    pl = player or StandInPlayer(js, seed=seed, feedback_gain=feedback_gain)
    pl.reset()
    source = _make_source(sensor, pl, seed)
    limit = max_seconds if max_seconds is not None else cfg.max_game_seconds()
    n_max = int(math.ceil(limit / DT))

    trace: dict[str, list[float]] = {k: [] for k in ("t", "operator", "command", "block", "paddle", "aim", "ball_y")}
    loop = None
    own_env = False
    pol_name = None
    if control == "telemanipulated":
        from efold_lib.teleop.loop import TeleopLoop

        if isinstance(policy, str):
            from efold_lib.policies import load_policy

            pol_name, policy = policy, load_policy(policy)
        else:
            pol_name = str(getattr(policy, "name", None) or type(policy).__name__)
        if env is None:
            from efold_lib.env import make_env

            env, own_env = make_env(reward="dense", max_steps=None, goal_rate=True), True
        loop = TeleopLoop(policy, source, env=env, seed=seed, initial_angle=js.center, keep_actions=True)
    else:
        source.reset()
    paddle_angle = js.center
    err2: list[float] = []
    wall0 = time.perf_counter()
    try:
        for k in range(n_max):
            if game.over:
                break
            t = k * DT
            pl.update(game, t)
            rec = None
            if loop is not None:
                rec = loop.step()
                if rec.dropped or rec.diverged or rec.tipped:
                    game.drop()
                    if on_step is not None:
                        on_step(game, rec)
                    break
                paddle_angle = rec.angle
                command = finite_number(rec.raw) if rec.fresh else None
            else:
                cmd = source.read(t)
                command = finite_number(cmd.value) if cmd.fresh else None
                if command is not None:
                    paddle_angle = command
            y = js.paddle(paddle_angle)
            game.step(y)
            err2.append((game.player_y - pl.aim_y) ** 2)
            if keep_trace:
                trace["t"].append(t)
                trace["operator"].append(pl.operator.angle(t))
                trace["command"].append(math.nan if command is None else command)
                trace["block"].append(float(paddle_angle))
                trace["paddle"].append(game.player_y)
                trace["aim"].append(pl.aim_y)
                trace["ball_y"].append(game.ball.y)
            if on_step is not None:
                on_step(game, rec)
        timed_out = not game.over
        out: dict[str, Any] = {
            "control": control,
            "sensor": sensor,
            "policy": pol_name if loop is not None else None,
            "seed": int(seed),
            **game.score(),
            "dropped": game.drops > 0,
            "timed_out": bool(timed_out),
            "paddle_rms_fh": float(np.sqrt(np.mean(err2))) if err2 else math.nan,
            "wall_s": time.perf_counter() - wall0,
        }
        if loop is not None:
            m = loop.metrics()
            out.update(
                {
                    k: m.get(k)
                    for k in (
                        "mse",
                        "mse_operator",
                        "saturation_pct",
                        "latency_steps",
                        "loop_ms_p50",
                        "loop_ms_p99",
                        "overruns",
                        "hold_events",
                        "stopped_reason",
                    )
                }
            )
    finally:
        if loop is not None:
            loop.close()
        if own_env:
            env.close()
    if keep_trace:
        out["trace"] = {k: np.asarray(v) for k, v in trace.items()}
    return out


def play_games(
    control: str = "telemanipulated",
    sensor: str = "camera",
    policy: Any = "efold-authors",
    games: int = 5,
    seed: int = 0,
    config: PongConfig | None = None,
    joystick: Joystick | None = None,
    progress: Callable[[str], None] | None = None,
    feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
) -> dict[str, Any]:
    """``games`` games (seeds ``seed .. seed + games - 1``); returns ``{"games": [...], "totals": {...}}`` with totals
    ``{games, hits, failures, drops, drop_rate, hit_rate}`` (``hit_rate`` = hits / (hits + failures))."""
    if isinstance(games, bool) or not isinstance(games, int) or games < 1:
        raise ValueError(f"games must be an integer >= 1, got {games!r}")
    pol = policy
    if control == "telemanipulated" and isinstance(policy, str):
        from efold_lib.policies import load_policy

        pol = load_policy(policy)
        pol.name = getattr(pol, "name", None) or policy
    env = None
    if control == "telemanipulated":
        from efold_lib.env import make_env

        env = make_env(reward="dense", max_steps=None, goal_rate=True)
    rows = []
    try:
        for i in range(games):
            r = play_game(
                control,
                sensor,
                pol,
                seed=seed + i,
                config=config,
                joystick=joystick,
                env=env,
                feedback_gain=feedback_gain,
            )
            if control == "telemanipulated" and isinstance(policy, str):
                r["policy"] = policy
            rows.append(r)
            if progress is not None:
                progress(
                    f"{control} {sensor} {r['policy'] or ''} game {i + 1}/{games}: {r['hits']} hits, "
                    f"{r['failures']} failures{' (drop)' if r['dropped'] else ''}"
                )
    finally:
        if env is not None:
            env.close()
    return {"games": rows, "totals": totals(rows)}


def totals(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Totals of a list of game results."""
    hits = sum(int(r["hits"]) for r in rows)
    fails = sum(int(r["failures"]) for r in rows)
    drops = sum(int(r["drops"]) for r in rows)
    n = len(rows)
    return {
        "games": n,
        "hits": hits,
        "failures": fails,
        "drops": drops,
        "drop_rate": drops / n if n else math.nan,
        "hit_rate": hits / (hits + fails) if hits + fails else math.nan,
        "opponent_misses": sum(int(r["opponent_misses"]) for r in rows),
    }


def pong_table(
    games: int = 5,
    sensors: Sequence[str] = ("imu", "camera"),
    policies: Sequence[str] = ("dense", "sparse", "best", "efold-authors"),
    seed: int = 0,
    out: str | os.PathLike[str] | None = PONG_TABLE_DEFAULT,
    config: PongConfig | None = None,
    joystick: Joystick | None = None,
    progress: Callable[[str], None] | None = None,
    skip_missing: bool = True,
    feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
) -> dict[str, Any]:
    """The paper's Table IV (Pong part) with the stand-in player: ``games`` games of direct play per sensor and of
    telemanipulated play per {sensor} x {policy}, on the same seeds; written as JSON to ``out`` (and a Markdown table
    next to it) unless ``out`` is ``None``.

    The result also checks the issue's target: telemanipulated hits with ``best`` and the camera within 10 % of
    direct hits, with no drops (``result["target"]``)."""
    from efold_lib.policies import PolicyLoadError, load_policy

    cfg = config or PongConfig()
    js = joystick or Joystick(paddle_size=cfg.paddle_size)
    t0 = time.time()
    rows: list[dict[str, Any]] = []
    missing: list[str] = []
    for sensor in sensors:
        r = play_games("direct", sensor, None, games, seed, cfg, js, progress, feedback_gain)
        rows.append({"control": "direct", "sensor": sensor, "policy": None, **r})
    for pol in policies:
        try:
            load_policy(pol)
        except (PolicyLoadError, FileNotFoundError) as exc:
            if not skip_missing:
                raise
            missing.append(f"{pol}: {exc}")
            continue
        for sensor in sensors:
            r = play_games("telemanipulated", sensor, pol, games, seed, cfg, js, progress, feedback_gain)
            rows.append({"control": "telemanipulated", "sensor": sensor, "policy": pol, **r})
    direct = {r["sensor"]: r["totals"] for r in rows if r["control"] == "direct"}
    for r in rows:
        d = direct.get(r["sensor"])
        r["totals"]["hits_vs_direct"] = (r["totals"]["hits"] / d["hits"]) if d and d["hits"] else math.nan
    target = None
    best = next((r for r in rows if r["policy"] == "best" and r["sensor"] == "camera"), None)
    if best is not None and "camera" in direct:
        ratio = best["totals"]["hits_vs_direct"]
        target = {
            "policy": "best",
            "sensor": "camera",
            "hits": best["totals"]["hits"],
            "direct_hits": direct["camera"]["hits"],
            "hits_vs_direct": ratio,
            "drops": best["totals"]["drops"],
            "met": bool(math.isfinite(ratio) and ratio >= 0.9 and best["totals"]["drops"] == 0),
        }
    import gymnasium

    result = {
        "what": "EFOLD Table IV, Pong part: stand-in player, direct vs telemanipulated play on the same seeds",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info() | {"gymnasium": gymnasium.__version__},
        "games_per_condition": games,
        "seed": seed,
        "game": cfg.to_dict(),
        "joystick": {"range_rad": js.range_rad, "deadband_rad": js.deadband_rad, "center": js.center},
        "player": StandInPlayer(js, seed=seed, feedback_gain=feedback_gain).describe(),
        "rows": [
            {k: v for k, v in r.items() if k != "games"}
            | {
                "per_game": [
                    {
                        k: g[k]
                        for k in ("seed", "hits", "failures", "drops", "opponent_misses", "seconds", "paddle_rms_fh")
                    }
                    for g in r["games"]
                ]
            }
            for r in rows
        ],
        "paper": PAPER_PONG,
        "target": target,
        "missing_policies": missing,
        "elapsed_s": time.time() - t0,
    }
    if out is not None:
        from efold_lib.common import write_json

        p = write_json(result, out)
        p.with_suffix(".md").write_text(pong_markdown(result), encoding="utf-8")
        result["path"] = str(p)
    return result


def _player_line(player: dict[str, Any]) -> str:
    g = float(player.get("feedback_gain", 0.0))
    if g > 0:
        return (
            f"Stand-in player: corrects by eye (feedback gain {g:g} per {player.get('look_s', 0.2):g} s look, "
            f"at most {player.get('max_correction_rad', 0.0):g} rad), as a person watching the paddle would."
        )
    return "Stand-in player: open loop (aims the block, never corrects for where the paddle actually is)."


def pong_markdown(result: dict[str, Any]) -> str:
    """The Pong table as Markdown: ours (stand-in player) next to the paper's (a human)."""
    lines = [
        f"# Table IV (Pong part): {result['games_per_condition']} games per condition, stand-in player",
        "",
        f"Generated by `python -m efold_lib pong-table` on {machine_label(result['machine'])}, {result['created']}. "
        f"Game seeds {result['seed']}.."
        f"{result['seed'] + result['games_per_condition'] - 1}, the same for every row.",
        "",
        _player_line(result.get("player", {})),
        "",
        "| control | sensor | policy | hits | failures | drops | hits vs direct | paper hits / failures |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for r in result["rows"]:
        t = r["totals"]
        key = "direct" if r["control"] == "direct" else f"{r['policy']}+{r['sensor']}"
        paper = result["paper"].get(key)
        ptxt = f"{paper['hits']} / {paper['failures']}" if paper else ("not in the paper" if result["paper"] else "")
        ratio = t.get("hits_vs_direct")
        rtxt = f"{100 * ratio:.0f} %" if isinstance(ratio, float) and math.isfinite(ratio) else "n/a"
        lines.append(
            f"| {r['control']} | {r['sensor']} | {r['policy'] or '-'} | {t['hits']} | {t['failures']} | "
            f"{t['drops']} | {rtxt} | {ptxt} |"
        )
    tg = result.get("target")
    if tg:
        lines += [
            "",
            f"Target (best policy, camera: hits within 10 % of direct play, no drops): "
            f"{tg['hits']} vs {tg['direct_hits']} hits ({100 * tg['hits_vs_direct']:.0f} %), "
            f"{tg['drops']} drops: **{'met' if tg['met'] else 'not met'}**.",
        ]
    if not result["paper"]:
        lines += ["", f"No paper column: {_PAPER.missing or 'the paper numbers were not recorded with this table'}."]
    if result.get("missing_policies"):
        lines += ["", "Missing policies: " + "; ".join(result["missing_policies"])]
    return "\n".join(lines) + "\n"
