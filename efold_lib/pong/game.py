"""A small deterministic Pong, stepped at the control rate, and the joystick that maps a block angle to a paddle.

The field is the unit square: ``x`` from 0 (the player's side, left) to 1 (the opponent's side,
right), ``y`` from 0 (bottom) to 1 (top); units are *field heights* (fh), times are seconds and one
:meth:`PongGame.step` is one control period (:data:`~efold_lib.goals.DT` = 0.04 s).

========================  ===========================================================================
element                   behaviour
========================  ===========================================================================
ball                      a point of radius ``ball_radius`` moving at ``ball_speed`` fh/s along x
                          (constant, so every crossing of the field takes ``1 / ball_speed`` s); it
                          bounces off the top and bottom walls (mirror reflection, exact within a step)
serve                     from the field's centre towards the player, at a seeded angle in
                          ``+-serve_angle_deg`` from the horizontal
player paddle             at ``x = 0``, its centre set each step by the joystick (:class:`Joystick`)
hit                       the ball reaches ``x = 0`` with its centre within half a paddle plus the
                          ball's radius of the paddle's centre: it is returned, leaving at an angle
                          proportional to the offset from the paddle's centre (up to
                          ``bounce_angle_deg``, the classic Pong "english")
failure                   the ball passes the player's paddle: a miss; the next ball is served
opponent                  a paddle at ``x = 1`` that moves towards the ball at most ``opponent_speed``
                          fh/s while the ball comes to it, and back to the centre otherwise; it returns
                          the ball at a seeded angle in ``+-opponent_aim_deg``; a ball it misses is
                          counted in ``opponent_misses`` and re-served towards the player
game                      ``balls`` arrivals of the ball at the player's side (each a hit or a
                          failure); a dropped block ends the game early and counts as one failure
========================  ===========================================================================

Everything random (serve and return angles) comes from ``numpy.random.default_rng(seed)``: the same seed gives
the same game for the same paddle trajectory, so two control modes can be compared ball for ball.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from efold_lib.goals import DT

__all__ = ["GameEvent", "Joystick", "PongConfig", "PongGame", "predict_intercept", "reflect_into"]


@dataclass
class PongConfig:
    """The game's settings (field heights ``fh``, seconds, degrees)."""

    ball_speed: float = 0.4
    """Horizontal ball speed (fh/s): one crossing of the field takes ``1 / ball_speed`` s (2.5 s by default)."""
    paddle_size: float = 0.2
    """Length of the player's paddle (fh). The opponent's paddle has the same length."""
    ball_radius: float = 0.015
    """Radius of the ball (fh)."""
    balls: int = 5
    """Arrivals of the ball at the player's side per game (each one hit or one failure)."""
    serve_angle_deg: float = 35.0
    """Serves leave at a uniform angle in ``+-serve_angle_deg`` from the horizontal."""
    bounce_angle_deg: float = 45.0
    """A return off the paddle's tip leaves at this angle; off its centre, horizontally."""
    opponent_speed: float = 0.6
    """Top speed of the opponent's paddle (fh/s)."""
    opponent_aim_deg: float = 40.0
    """The opponent returns the ball at a seeded uniform angle in ``+-opponent_aim_deg`` (it aims; the player's
    returns follow the paddle physics)."""
    serve_delay_s: float = 1.0
    """Pause before each serve (s): the ball waits at the centre."""
    dt: float = DT
    """Time of one step (s): the control period."""

    def __post_init__(self) -> None:
        for name in (
            "ball_speed",
            "paddle_size",
            "ball_radius",
            "serve_angle_deg",
            "bounce_angle_deg",
            "opponent_speed",
            "opponent_aim_deg",
            "serve_delay_s",
            "dt",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"PongConfig.{name} must be a finite number, got {v!r}")
        if not 0 < self.ball_speed <= 5:
            raise ValueError(f"ball_speed must be in (0, 5] field heights per second, got {self.ball_speed}")
        if not 0 < self.paddle_size < 1:
            raise ValueError(f"paddle_size must be in (0, 1) field heights, got {self.paddle_size}")
        if not 0 <= self.ball_radius < 0.1:
            raise ValueError(f"ball_radius must be in [0, 0.1), got {self.ball_radius}")
        if not all(0 <= a < 80 for a in (self.serve_angle_deg, self.bounce_angle_deg, self.opponent_aim_deg)):
            raise ValueError("serve_angle_deg, bounce_angle_deg and opponent_aim_deg must be in [0, 80)")
        if self.opponent_speed < 0 or self.serve_delay_s < 0 or self.dt <= 0:
            raise ValueError("opponent_speed and serve_delay_s must be >= 0, dt > 0")
        if isinstance(self.balls, bool) or not isinstance(self.balls, int) or self.balls < 1:
            raise ValueError(f"balls must be an integer >= 1, got {self.balls!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def max_game_seconds(self) -> float:
        """A guard on a game's length (s): 4 x the time ``balls`` full rallies (there and back) plus serves need."""
        return 4.0 * self.balls * (2.0 / self.ball_speed + self.serve_delay_s)


@dataclass
class Joystick:
    """Block angle (rad) -> paddle centre (fh): the end effect used as a joystick.

    The angle is wrapped to (-pi, pi], then a dead-band around ``center`` is removed and the rest is
    scaled linearly so that ``center +- range_rad`` puts the paddle against the bottom / top wall;
    angles beyond are clipped (the paddle stays in the field). Positive angles (counter-clockwise seen
    from above) move the paddle up. A non-finite angle gives ``None`` (the caller keeps the paddle where
    it was)::

        u = clip((|a - center| - deadband) / (range_rad - deadband), 0, 1) * sign(a - center)
        y = 0.5 + u * (1 - paddle_size) / 2
    """

    range_rad: float = 1.0
    """Angle (rad) from ``center`` that moves the paddle to a wall."""
    deadband_rad: float = 0.02
    """Angles within this distance (rad) of ``center`` leave the paddle in the middle: tremor does not move it."""
    center: float = 0.0
    """The angle (rad) of the paddle's middle position."""
    paddle_size: float = 0.2
    """Paddle length (fh): the travel is ``1 - paddle_size``."""

    def __post_init__(self) -> None:
        for name in ("range_rad", "deadband_rad", "center", "paddle_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"Joystick.{name} must be a finite number, got {v!r}")
        if not 0 < self.range_rad <= math.pi:
            raise ValueError(f"range_rad must be in (0, pi], got {self.range_rad}")
        if not 0 <= self.deadband_rad < self.range_rad:
            raise ValueError(f"deadband_rad must be in [0, range_rad), got {self.deadband_rad}")
        if not 0 < self.paddle_size < 1:
            raise ValueError(f"paddle_size must be in (0, 1), got {self.paddle_size}")

    @property
    def travel(self) -> float:
        """Distance (fh) the paddle centre can move from the middle to either side."""
        return 0.5 * (1.0 - self.paddle_size)

    def paddle(self, angle: Any) -> float | None:
        """Paddle centre (fh) for a block angle (rad); ``None`` for a non-finite or non-numeric angle."""
        try:
            a = float(angle)
        except (TypeError, ValueError, OverflowError):
            return None
        if isinstance(angle, (bool, str)) or not math.isfinite(a):
            return None
        d = math.remainder(a - self.center, 2 * math.pi)
        mag = min(max((abs(d) - self.deadband_rad) / (self.range_rad - self.deadband_rad), 0.0), 1.0)
        half = 0.5 * self.paddle_size
        return min(max(0.5 + math.copysign(mag, d) * self.travel, half), 1.0 - half)

    def angle_for(self, y: float) -> float:
        """The block angle (rad) that puts the paddle centre at ``y`` (clipped to the reachable range): the
        inverse of :meth:`paddle`, on the edge of the dead-band for the middle."""
        u = min(max((float(y) - 0.5) / self.travel, -1.0), 1.0)
        if u == 0.0:
            return self.center
        return self.center + math.copysign(self.deadband_rad + abs(u) * (self.range_rad - self.deadband_rad), u)


def reflect_into(y: float, lo: float, hi: float) -> float:
    """Fold ``y`` into ``[lo, hi]`` by mirror reflections at both walls (the path of a bouncing ball)."""
    span = hi - lo
    if span <= 0:
        return lo
    p = (y - lo) % (2 * span)
    return lo + (p if p <= span else 2 * span - p)


def predict_intercept(x: float, y: float, vx: float, vy: float, x_target: float, radius: float = 0.0) -> float | None:
    """Where (``y``, fh) a ball at (``x``, ``y``) moving at (``vx``, ``vy``) crosses ``x_target``, with wall
    bounces; ``None`` if it moves away from ``x_target``."""
    if vx == 0 or (x_target - x) * vx < 0:
        return None
    t = (x_target - x) / vx
    return reflect_into(y + vy * t, radius, 1.0 - radius)


@dataclass
class GameEvent:
    """Something that happened in one step."""

    kind: str
    """``serve``, ``hit``, ``miss``, ``opponent_hit``, ``opponent_miss``, ``drop`` or ``game_over``."""
    t: float
    """Game time (s) at the end of the step."""
    y: float | None = None
    """Where it happened (fh), when it has a place."""


@dataclass
class _Ball:
    x: float = 0.5
    y: float = 0.5
    vx: float = 0.0
    vy: float = 0.0


class PongGame:
    """One seeded game (see the module docstring).

    Call :meth:`step` with the player's paddle centre once per control period until :attr:`over`.
    ``hits``, ``failures``, ``drops`` and ``opponent_misses`` count the game so far.
    """

    def __init__(self, config: PongConfig | None = None, seed: int = 0) -> None:
        self.config = config or PongConfig()
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        """Start the game over with the same seed (the same serves)."""
        c = self.config
        self.rng = np.random.default_rng(self.seed)
        self.t = 0.0
        self.k = 0
        self.ball = _Ball()
        self.player_y = 0.5
        self.opponent_y = 0.5
        self.hits = 0
        self.failures = 0
        self.drops = 0
        self.opponent_misses = 0
        self.over = False
        self.events: list[GameEvent] = []
        self._serve_at = c.serve_delay_s
        self._serving = True

    # ------------------------------------------------------------------ state
    @property
    def arrivals(self) -> int:
        """Balls that reached the player's side so far (hits + misses)."""
        return self.hits + self.failures - self.drops

    @property
    def in_play(self) -> bool:
        """The ball is moving (not waiting for a serve)."""
        return not self._serving and not self.over

    def approaching(self) -> bool:
        """The ball moves towards the player (or waits to be served towards the player)."""
        return self._serving or self.ball.vx < 0

    def intercept(self) -> float | None:
        """Where the ball will cross the player's line (fh), if it is coming; the centre while a serve waits."""
        if self._serving:
            return 0.5
        b = self.ball
        return predict_intercept(b.x, b.y, b.vx, b.vy, 0.0, self.config.ball_radius)

    def state(self) -> dict[str, Any]:
        """The game's state as plain numbers."""
        b = self.ball
        return {
            "t": self.t,
            "ball": (b.x, b.y),
            "velocity": (b.vx, b.vy),
            "player_y": self.player_y,
            "opponent_y": self.opponent_y,
            "hits": self.hits,
            "failures": self.failures,
            "drops": self.drops,
            "opponent_misses": self.opponent_misses,
            "over": self.over,
        }

    def score(self) -> dict[str, Any]:
        """``{hits, failures, drops, opponent_misses, arrivals, steps, seconds}`` of the game so far."""
        return {
            "hits": self.hits,
            "failures": self.failures,
            "drops": self.drops,
            "opponent_misses": self.opponent_misses,
            "arrivals": self.arrivals,
            "steps": self.k,
            "seconds": self.t,
        }

    # ------------------------------------------------------------------ dynamics
    def _serve(self) -> None:
        c = self.config
        ang = math.radians(float(self.rng.uniform(-c.serve_angle_deg, c.serve_angle_deg)))
        self.ball = _Ball(0.5, 0.5, -c.ball_speed, c.ball_speed * math.tan(ang))
        self._serving = False
        self.events.append(GameEvent("serve", self.t, 0.5))

    def _queue_serve(self) -> None:
        self._serving = True
        self._serve_at = self.t + self.config.serve_delay_s
        self.ball = _Ball()

    def _end_if_done(self) -> None:
        if self.arrivals >= self.config.balls and not self.over:
            self.over = True
            self.events.append(GameEvent("game_over", self.t))

    def drop(self) -> None:
        """The robot lost the block (dropped it, or it turned over on the palm): one failure, and the game ends."""
        if self.over:
            return
        self.failures += 1
        self.drops += 1
        self.over = True
        self.events.append(GameEvent("drop", self.t))
        self.events.append(GameEvent("game_over", self.t))

    def step(self, paddle_y: float | None) -> list[GameEvent]:
        """Advance one control period with the player's paddle centre at ``paddle_y`` (fh; ``None`` or non-finite:
        the paddle stays where it was; clipped to the field). Returns this step's events."""
        if self.over:
            return []
        c = self.config
        n0 = len(self.events)
        half = 0.5 * c.paddle_size
        if paddle_y is not None and isinstance(paddle_y, (int, float)) and math.isfinite(paddle_y):
            self.player_y = min(max(float(paddle_y), half), 1.0 - half)
        self.t += c.dt
        self.k += 1
        if self._serving:
            self._move_opponent(towards=0.5)
            if self.t + 1e-9 >= self._serve_at:
                self._serve()
            return self.events[n0:]
        b = self.ball
        x_new = b.x + b.vx * c.dt
        if b.vx < 0 and x_new <= 0.0:
            frac = b.x / (b.x - x_new)  # fraction of the step at which it reaches the player's line
            y_cross = reflect_into(b.y + b.vy * c.dt * frac, c.ball_radius, 1.0 - c.ball_radius)
            if abs(y_cross - self.player_y) <= half + c.ball_radius:
                off = max(-1.0, min(1.0, (y_cross - self.player_y) / (half + c.ball_radius)))
                ang = math.radians(c.bounce_angle_deg) * off
                self.hits += 1
                self.events.append(GameEvent("hit", self.t, y_cross))
                rest = (1.0 - frac) * c.dt
                vy = c.ball_speed * math.tan(ang)
                self.ball = _Ball(
                    c.ball_speed * rest,
                    reflect_into(y_cross + vy * rest, c.ball_radius, 1.0 - c.ball_radius),
                    c.ball_speed,
                    vy,
                )
                self._fix_vy_after_fold(y_cross, vy, rest)
            else:
                self.failures += 1
                self.events.append(GameEvent("miss", self.t, y_cross))
                self._queue_serve()
            self._end_if_done()
            self._move_opponent(towards=0.5)
            return self.events[n0:]
        if b.vx > 0 and x_new >= 1.0:
            frac = (1.0 - b.x) / (x_new - b.x)
            y_cross = reflect_into(b.y + b.vy * c.dt * frac, c.ball_radius, 1.0 - c.ball_radius)
            self._move_opponent(towards=y_cross)
            if abs(y_cross - self.opponent_y) <= half + c.ball_radius:
                ang = math.radians(float(self.rng.uniform(-c.opponent_aim_deg, c.opponent_aim_deg)))
                rest = (1.0 - frac) * c.dt
                vy = c.ball_speed * math.tan(ang)
                self.ball = _Ball(
                    1.0 - c.ball_speed * rest,
                    reflect_into(y_cross + vy * rest, c.ball_radius, 1.0 - c.ball_radius),
                    -c.ball_speed,
                    vy,
                )
                self._fix_vy_after_fold(y_cross, vy, rest)
                self.events.append(GameEvent("opponent_hit", self.t, y_cross))
            else:
                self.opponent_misses += 1
                self.events.append(GameEvent("opponent_miss", self.t, y_cross))
                self._queue_serve()
            return self.events[n0:]
        # free flight with wall bounces
        y_raw = b.y + b.vy * c.dt
        y_new = reflect_into(y_raw, c.ball_radius, 1.0 - c.ball_radius)
        self._fix_vy_after_fold(b.y, b.vy, c.dt)
        self.ball.x, self.ball.y = x_new, y_new
        if self.ball.vx > 0:
            target = predict_intercept(self.ball.x, self.ball.y, self.ball.vx, self.ball.vy, 1.0, c.ball_radius)
            self._move_opponent(towards=0.5 if target is None else target)
        else:
            self._move_opponent(towards=0.5)
        return self.events[n0:]

    def _fix_vy_after_fold(self, y0: float, vy: float, dt: float) -> None:
        """Flip ``vy`` when the straight path from ``y0`` over ``dt`` bounced an odd number of times."""
        c = self.config
        lo, hi = c.ball_radius, 1.0 - c.ball_radius
        span = hi - lo
        if span <= 0 or vy == 0:
            return
        p = (y0 + vy * dt - lo) % (2 * span)
        going_up = vy > 0
        if p > span:  # in the mirrored half: direction reversed
            going_up = not going_up
        self.ball.vy = abs(vy) if going_up else -abs(vy)

    def _move_opponent(self, towards: float) -> None:
        c = self.config
        half = 0.5 * c.paddle_size
        step = c.opponent_speed * c.dt
        d = min(max(towards, half), 1.0 - half) - self.opponent_y
        self.opponent_y += max(-step, min(step, d))

    # ------------------------------------------------------------------ view
    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """The field as an RGB uint8 image (H, W, 3), drawn with NumPy (no OpenGL): paddles, ball, score."""
        w, h = int(width), int(height)
        if w < 32 or h < 32:
            raise ValueError("render size must be at least 32x32")
        img = np.full((h, w, 3), 20, np.uint8)
        img[:, w // 2 : w // 2 + 1 : 1, :] = 70  # centre line
        c = self.config
        pw = max(2, w // 60)

        def rows(yc: float, half: float) -> slice:
            top = int(round((1.0 - (yc + half)) * (h - 1)))
            bot = int(round((1.0 - (yc - half)) * (h - 1)))
            return slice(max(0, top), min(h, bot + 1))

        img[rows(self.player_y, 0.5 * c.paddle_size), 0:pw] = (66, 165, 245)
        img[rows(self.opponent_y, 0.5 * c.paddle_size), w - pw : w] = (200, 200, 200)
        b = self.ball
        r = max(2, int(round(c.ball_radius * h)))
        cx = int(round(b.x * (w - 1)))
        cy = int(round((1.0 - b.y) * (h - 1)))
        ys, xs = slice(max(0, cy - r), min(h, cy + r + 1)), slice(max(0, cx - r), min(w, cx + r + 1))
        yy, xx = np.ogrid[ys, xs]
        img[ys, xs][(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = (255, 213, 79)
        # score bar along the top: one green pixel block per hit, red per failure
        s = max(3, h // 40)
        x0 = w // 2 - (self.hits + self.failures) * (s + 1) // 2
        for i in range(self.hits + self.failures):
            col = (102, 187, 106) if i < self.hits else (239, 83, 80)
            xa = x0 + i * (s + 1)
            if 0 <= xa and xa + s < w:
                img[2 : 2 + s, xa : xa + s] = col
        return img
