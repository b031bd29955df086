"""Tests of efold_lib.pong: game physics and scoring, the joystick, the stand-in player, both control modes, CLI."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from efold_lib.goals import DT
from efold_lib.pong import Joystick, PongConfig, PongGame, StandInPlayer, play_game, play_games, predict_intercept
from efold_lib.pong.game import reflect_into
from efold_lib.pong.match import pong_markdown, pong_table, totals


def _play(game: PongGame, paddle) -> PongGame:
    while not game.over:
        game.step(paddle(game))
    return game


def _perfect(game: PongGame) -> float:
    y = game.intercept()
    return 0.5 if y is None else y


# ---------------------------------------------------------------------------- physics
def test_reflect_into_mirrors_at_both_walls():
    assert reflect_into(0.5, 0.0, 1.0) == pytest.approx(0.5)
    assert reflect_into(1.2, 0.0, 1.0) == pytest.approx(0.8)
    assert reflect_into(-0.3, 0.0, 1.0) == pytest.approx(0.3)
    assert reflect_into(2.25, 0.0, 1.0) == pytest.approx(0.25)  # two bounces
    assert reflect_into(0.9, 0.1, 0.9) == pytest.approx(0.9)


def test_ball_flies_straight_and_bounces_off_walls_exactly():
    cfg = PongConfig(ball_speed=0.5, serve_delay_s=0.0)
    g = PongGame(cfg, seed=0)
    g.step(0.5)  # serves
    b = g.ball
    x0, y0, vx, vy = b.x, b.y, b.vx, b.vy
    assert vx == pytest.approx(-0.5) and abs(vy) <= 0.5 * math.tan(math.radians(cfg.serve_angle_deg)) + 1e-12
    g.step(0.5)
    assert g.ball.x == pytest.approx(x0 + vx * DT)
    assert g.ball.y == pytest.approx(reflect_into(y0 + vy * DT, cfg.ball_radius, 1 - cfg.ball_radius))
    # force a ball at the top wall: after the step it is mirrored and moves down
    g.ball.x, g.ball.y, g.ball.vx, g.ball.vy = 0.5, 1 - cfg.ball_radius - 0.001, -0.5, 0.2
    g.step(0.5)
    assert g.ball.y == pytest.approx(1 - cfg.ball_radius - (0.2 * DT - 0.001))
    assert g.ball.vy == pytest.approx(-0.2)


def test_predicted_intercept_is_where_the_ball_arrives():
    for seed in range(10):
        g = PongGame(PongConfig(serve_delay_s=0.0), seed=seed)
        g.step(0.5)
        pred = g.intercept()
        assert pred is not None
        events = []
        while not events:
            events = [e for e in g.step(0.5) if e.kind in ("hit", "miss")]
        assert events[0].y == pytest.approx(pred, abs=1e-9)
    assert predict_intercept(0.5, 0.5, 0.3, 0.1, 0.0) is None  # moving away


def test_a_perfect_paddle_returns_every_ball_a_still_paddle_misses_some():
    hits = fails = 0
    for seed in range(10):
        g = _play(PongGame(seed=seed), _perfect)
        assert (g.hits, g.failures, g.drops) == (g.config.balls, 0, 0)
        s = _play(PongGame(seed=seed), lambda _: 0.5)
        hits, fails = hits + s.hits, fails + s.failures
        assert s.hits + s.failures == s.config.balls  # a game is `balls` arrivals
    assert fails > 10 and hits > 0


def test_games_are_seed_reproducible_and_seeds_differ():
    a = _play(PongGame(seed=3), _perfect)
    b = _play(PongGame(seed=3), _perfect)
    c = _play(PongGame(seed=4), _perfect)
    assert [(e.kind, e.t, e.y) for e in a.events] == [(e.kind, e.t, e.y) for e in b.events]
    assert [(e.kind, e.y) for e in a.events] != [(e.kind, e.y) for e in c.events]
    g = PongGame(seed=3)
    _play(g, _perfect)
    g.reset()
    assert g.score()["steps"] == 0 and _play(g, _perfect).events[-1].t == a.events[-1].t


def test_hit_off_the_paddle_tip_leaves_at_the_bounce_angle():
    cfg = PongConfig(serve_delay_s=0.0, serve_angle_deg=0.0)
    g = PongGame(cfg, seed=0)
    g.step(0.5)
    half = cfg.paddle_size / 2 + cfg.ball_radius
    while g.hits == 0:
        g.step(0.5 - half + 1e-9)  # ball arrives at y = 0.5: the paddle's top tip
    assert g.ball.vx > 0
    assert abs(g.ball.vy / g.ball.vx) == pytest.approx(math.tan(math.radians(cfg.bounce_angle_deg)), rel=1e-6)


def test_bad_paddle_input_keeps_the_paddle_and_config_validates():
    g = PongGame(seed=0)
    g.step(0.7)
    for junk in (None, math.nan, math.inf, "up"):
        g.step(junk)
        assert g.player_y == pytest.approx(0.7)
    g.step(5.0)
    assert g.player_y == pytest.approx(1 - g.config.paddle_size / 2)  # clipped to the field
    for bad in ({"ball_speed": 0}, {"paddle_size": 1.5}, {"balls": 0}, {"ball_speed": math.nan}, {"balls": 2.5}):
        with pytest.raises(ValueError):
            PongConfig(**bad)


def test_a_drop_ends_the_game_as_one_failure():
    g = PongGame(seed=0)
    for _ in range(30):
        g.step(0.5)
    g.drop()
    assert g.over and g.failures == 1 and g.drops == 1 and g.hits == 0
    assert g.step(0.5) == []  # nothing moves any more
    assert [e.kind for e in g.events][-2:] == ["drop", "game_over"]


def test_render_draws_paddles_and_ball():
    g = PongGame(seed=0)
    img = g.render(160, 120)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert (img[:, :3] == (66, 165, 245)).all(axis=-1).sum() > 10  # player paddle on the left
    assert (img == (255, 213, 79)).all(axis=-1).sum() > 4  # ball


# ---------------------------------------------------------------------------- joystick
def test_joystick_bounds_deadband_and_inverse():
    js = Joystick(range_rad=1.0, deadband_rad=0.05, paddle_size=0.2)
    ys = np.array([js.paddle(a) for a in np.linspace(-10, 10, 2001)])
    assert ys.min() >= 0.1 - 1e-12 and ys.max() <= 0.9 + 1e-12
    assert js.paddle(0.0) == 0.5 and js.paddle(0.049) == 0.5 and js.paddle(-0.049) == 0.5
    assert js.paddle(1.0) == pytest.approx(0.9) and js.paddle(-1.0) == pytest.approx(0.1)
    assert js.paddle(3.0) == pytest.approx(0.9)  # clipped, not wrapped into the other side before pi
    assert js.paddle(0.3 + 2 * math.pi) == pytest.approx(js.paddle(0.3))  # angles wrap
    a = np.linspace(-1, 1, 201)
    assert np.all(np.diff([js.paddle(x) for x in a]) >= 0)  # monotone
    for y in (0.1, 0.3, 0.5, 0.77, 0.9):
        assert js.paddle(js.angle_for(y)) == pytest.approx(y)
    for junk in (None, math.nan, -math.inf, "1.0", True):
        assert js.paddle(junk) is None
    for bad in ({"range_rad": 0}, {"range_rad": 4.0}, {"deadband_rad": 1.0}, {"center": math.nan}):
        with pytest.raises(ValueError):
            Joystick(**bad)


# ---------------------------------------------------------------------------- player and modes
def test_stand_in_player_reacts_like_a_human():
    js = Joystick()
    p = StandInPlayer(js, seed=0, error_fh_per_s=0.0)
    g = PongGame(PongConfig(serve_delay_s=0.0), seed=1)
    g.step(0.5)
    p.update(g, 0.0)
    assert p.aim_y == pytest.approx(g.intercept())
    target = js.angle_for(p.aim_y)
    angles = np.array([p.angle(k * DT) for k in range(76)])  # queried every control step, as in a game
    assert np.all(np.abs(angles[:4] - js.center) < 0.03)  # still within the reaction time (0.2 s)
    assert abs(angles[-1] - target) < 0.03  # arrived after a human-like move
    assert np.max(np.abs(np.diff(angles))) < 2.5 * DT + 0.01  # bounded speed (2.5 rad/s), plus tremor


def test_player_corrects_by_eye_only_when_asked():
    js = Joystick()
    for seed in range(50):  # a serve that needs the paddle well away from the middle
        g = PongGame(PongConfig(serve_delay_s=0.0), seed=seed)
        g.step(0.5)
        if g.approaching() and abs(g.intercept() - 0.5) > 0.2:
            break
    assert abs(g.intercept() - 0.5) > 0.2
    targets = {}
    for gain in (0.0, 0.5):
        p = StandInPlayer(js, seed=0, error_fh_per_s=0.0, feedback_gain=gain)
        aim_angle = None
        for k in range(12):  # the ball frozen; the paddle rests short of the aim (a robot's steady-state error)
            g.player_y = 0.5 + 0.5 * (p.aim_y - 0.5)
            p.update(g, 0.2 * k)
            aim_angle = js.angle_for(p.aim_y)
        targets[gain] = (p.operator.target, aim_angle, p.correction, p.corrections)
    t0, a0, c0, n0 = targets[0.0]
    assert t0 == pytest.approx(a0) and c0 == 0.0 and n0 == 0  # open loop: exactly the aimed angle
    t1, a1, c1, n1 = targets[0.5]
    assert n1 > 0 and c1 * (a1 - js.center) > 0  # turns further, in the direction of the aim
    assert abs(c1) <= 0.6 + 1e-12 and t1 == pytest.approx(a1 + c1)  # bounded
    with pytest.raises(ValueError):
        StandInPlayer(js, feedback_gain=math.nan)
    with pytest.raises(ValueError):
        StandInPlayer(js, feedback_gain=1.5)


@pytest.mark.parametrize("sensor", ["imu", "camera"])
def test_direct_play_is_finite_and_seed_reproducible(sensor):
    cfg = PongConfig(balls=3)
    a = play_game("direct", sensor, seed=2, config=cfg, keep_trace=True)
    b = play_game("direct", sensor, seed=2, config=cfg)
    assert a["hits"] + a["failures"] == 3 and not a["dropped"] and not a["timed_out"]
    for k in ("hits", "failures", "steps", "paddle_rms_fh"):
        assert a[k] == b[k]
    tr = a["trace"]
    assert np.isfinite(tr["paddle"]).all() and np.isfinite(tr["block"]).all()
    assert a["hits"] >= 2  # the stand-in returns most balls when it drives the paddle directly


def test_telemanipulated_play_runs_headless_and_is_reproducible():
    cfg = PongConfig(balls=2)
    a = play_game("telemanipulated", "camera", "efold-authors", seed=1, config=cfg, keep_trace=True)
    b = play_game("telemanipulated", "camera", "efold-authors", seed=1, config=cfg)
    assert a["hits"] + a["failures"] == 2 and not a["dropped"]
    for k in ("hits", "failures", "steps"):
        assert a[k] == b[k]
    assert a["mse"] == pytest.approx(b["mse"])
    assert np.isfinite(a["trace"]["block"]).all() and math.isfinite(a["mse"]) and a["loop_ms_p50"] > 0
    # the paddle follows the robot's block, not the operator's: they differ while the robot lags
    assert np.max(np.abs(a["trace"]["block"] - a["trace"]["operator"])) > 0.01


class _Dropper:
    """Every actuator at its lower limit: the hand tips the block off the palm within about 3 s."""

    name = "dropper"

    def act(self, obs):
        return -np.ones(20)


def test_a_dropped_block_ends_telemanipulated_play_as_a_failure():
    r = play_game("telemanipulated", "imu", _Dropper(), seed=0)
    assert r["dropped"] and r["drops"] == 1 and r["failures"] >= 1
    assert r["hits"] + r["failures"] < PongConfig().balls + 1
    assert "drop" in r["stopped_reason"]
    t = totals([r, {**r, "drops": 0, "failures": 0, "hits": 5}])
    assert t["drop_rate"] == 0.5 and t["games"] == 2


def test_play_games_totals_and_table_markdown(tmp_path):
    res = play_games("direct", "imu", None, games=2, seed=0, config=PongConfig(balls=2))
    assert res["totals"]["games"] == 2 and res["totals"]["hits"] == sum(g["hits"] for g in res["games"])
    assert [g["seed"] for g in res["games"]] == [0, 1]
    with pytest.raises(ValueError):
        play_games("direct", "imu", None, games=0)
    with pytest.raises(ValueError):
        play_game("joystick")
    out = tmp_path / "pong.json"
    table = pong_table(
        games=1, sensors=("imu",), policies=("efold-authors", "no-such-policy"), out=out, config=PongConfig(balls=1)
    )
    data = json.loads(out.read_text())
    assert [r["control"] for r in data["rows"]] == ["direct", "telemanipulated"]
    assert data["missing_policies"] and data["paper"]["direct"] == {"hits": 25, "failures": 0}
    md = pong_markdown(table)
    assert "| direct | imu |" in md and "| telemanipulated | imu | efold-authors |" in md
    assert out.with_suffix(".md").read_text() == md


# ---------------------------------------------------------------------------- CLI and app
def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "efold_lib", *args], capture_output=True, text=True, timeout=300)


def test_cli_pong_writes_json(tmp_path):
    out = tmp_path / "p.json"
    r = _cli("pong", "--control", "direct", "--sensor", "camera", "--games", "2", "--seed", "5", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["totals"]["games"] == 2 and [g["seed"] for g in data["games"]] == [5, 6]
    for k in ("games", "hits", "failures", "drops", "drop_rate"):
        assert k in data["totals"]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == data["totals"]


def test_cli_pong_bad_input_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a policy")
    for args in (
        ["--policy", str(bad)],
        ["--policy", "no-such-policy"],
        ["--ball-speed", "nan"],
        ["--deadband", "5"],
        ["--games", "0"],
    ):
        r = _cli("pong", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr
        if args[0] in ("--policy", "--deadband"):
            assert len(r.stderr.strip().splitlines()) == 1


def test_pong_app_plays_a_short_game_with_the_stand_in():
    pytest.importorskip("ipywidgets")
    from efold_lib.pong import PongApp

    app = PongApp("efold-authors", config=PongConfig(balls=1, ball_speed=1.0, serve_delay_s=0.2), render=False)
    try:
        res = asyncio.run(app.play(stand_in=True))
        assert res["over"] and res["arrivals"] == 1 and res["hits"] + res["failures"] == 1
        assert "hits" in app.score.value and app.game_image.value[:2] == b"\xff\xd8"  # a JPEG
        app.new_game()
        assert app.game.score()["steps"] == 0 and not app.game.over
    finally:
        app.close()
