"""The stand-in Pong player: it watches the ball and moves the operator's block like a human.

It drives a :class:`~efold_lib.teleop.operator.StandInOperator` in *chase* mode (the teleoperation
issue's human model: about 0.2 s reaction, minimum-jerk moves with bounded speed, tremor and sway),
so the block it moves is the same kind of human signal as in the teleoperation tests. Every
``look_s`` seconds it looks at the game and picks where the paddle should be:

* ball coming (or waiting to be served towards it): where the ball will cross the paddle's line,
  predicted with the wall bounces, plus a seeded estimation error whose standard deviation grows
  with the time left before the ball arrives (``error_fh_per_s`` field heights per second of
  look-ahead; a human's guess sharpens as the ball comes closer);
* ball going away: back to the middle of the field.

It then asks the operator to turn its block to the angle that puts the paddle there
(:meth:`Joystick.angle_for`), plus, when enabled, a correction by eye.

**Correcting by eye** (``feedback_gain``, default 0: off): a person playing Pong watches the paddle on
the screen, not their own hand. When, at a look, the paddle has come to rest (moved less than
``rest_fh`` since the previous look) while the aim has not changed, but it rests away from the aim,
the player turns the block further: the correction grows by ``feedback_gain`` times the angle
between where the paddle is and where it should be (an integral action, limited to
``max_correction_rad``). A new aim (the next ball, or back to the middle: a change of more than
0.1 fh) starts the correction again from zero. In direct play the paddle already follows the
player's block, so the correction stays small; in telemanipulated play it takes out a robot's
steady-state error, as a human would. ``feedback_gain=0`` (the default) gives the *open-loop* player,
in whose score every tracking error of the robot shows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from efold_lib.pong.game import Joystick, PongGame
from efold_lib.teleop.operator import StandInOperator

__all__ = ["DEFAULT_FEEDBACK_GAIN", "StandInPlayer"]

DEFAULT_FEEDBACK_GAIN = 0.0
"""The stand-in player's correction by eye per look (see the module docstring). 0, open loop, is what the
published tables use; measured here, correction by eye did not help a policy that stalls short of its goal
(``best`` + camera, seeds 0..4: 23 hits with gain 0.5 against 24 open loop for the epoch-152 ``best``, 20 against
21 for the earlier epoch-48 one, whose tracking MSE grew 10x, because the pushed goals lie further from where the
policy can bring the block)."""


class StandInPlayer:
    """Watches a :class:`PongGame`, moves a :class:`StandInOperator`'s block (see the module docstring).

    Args:
        joystick: the angle-to-paddle mapping (its inverse gives the block angle to aim for).
        seed: seed of the operator and of the estimation errors.
        look_s: time between two looks at the game (s).
        error_fh_per_s: standard deviation of the intercept estimate per second of look-ahead (fh/s).
        operator: the operator to drive (default a seeded stand-in without look-away pauses).
        feedback_gain: correction by eye per look, as a fraction of the remaining error (0 = open loop).
        max_correction_rad: limit of the correction (rad).
        rest_fh: the paddle counts as at rest when it moved less than this between two looks (fh).
    """

    def __init__(
        self,
        joystick: Joystick | None = None,
        seed: int = 0,
        look_s: float = 0.2,
        error_fh_per_s: float = 0.03,
        operator: StandInOperator | None = None,
        feedback_gain: float = DEFAULT_FEEDBACK_GAIN,
        max_correction_rad: float = 0.6,
        rest_fh: float = 0.02,
    ) -> None:
        for name, v, lo in (
            ("look_s", look_s, 0.0),
            ("error_fh_per_s", error_fh_per_s, None),
            ("feedback_gain", feedback_gain, None),
            ("max_correction_rad", max_correction_rad, None),
            ("rest_fh", rest_fh, None),
        ):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (v <= lo if lo is not None else v < 0):
                raise ValueError(f"{name} must be {'> 0' if lo is not None else '>= 0'}, got {v!r}")
        if feedback_gain > 1.0:
            raise ValueError(f"feedback_gain must be in [0, 1], got {feedback_gain!r}")
        self.joystick = joystick or Joystick()
        self.seed = int(seed)
        self.look_s = float(look_s)
        self.error_fh_per_s = float(error_fh_per_s)
        self.feedback_gain = float(feedback_gain)
        self.max_correction_rad = float(max_correction_rad)
        self.rest_fh = float(rest_fh)
        self.operator = operator or StandInOperator(
            seed=seed, start=self.joystick.center, pause_rate=0.0, target=self.joystick.center
        )
        self.reset()

    def reset(self) -> None:
        """Back to the start (same seed, same future)."""
        self.rng = np.random.default_rng([self.seed, 7])
        self.operator.reset()
        self.operator.set_target(self.joystick.center, 0.0)
        self._next_look = 0.0
        self.aim_y = 0.5
        self.looks = 0
        self.correction = 0.0
        self.corrections = 0
        self._seen_y: float | None = None

    def desired_paddle(self, game: PongGame) -> float:
        """Where the paddle should be now (fh), with the estimation error of this look."""
        y = game.intercept() if game.approaching() else None
        if y is None:
            return 0.5
        b = game.ball
        t_left = (b.x / abs(b.vx)) if (game.in_play and b.vx < 0) else 0.0
        err = self.error_fh_per_s * t_left * float(self.rng.standard_normal()) if self.error_fh_per_s else 0.0
        half = 0.5 * game.config.paddle_size
        return min(max(y + err, half), 1.0 - half)

    def update(self, game: PongGame, t: float) -> None:
        """Look at the game at control time ``t`` (s) when a look is due; retarget the operator."""
        if t + 1e-9 < self._next_look:
            return
        self._next_look = t + self.look_s
        self.looks += 1
        aim = self.desired_paddle(game)
        seen = float(game.player_y)
        if abs(aim - self.aim_y) > 0.1:
            self.correction = 0.0  # a new aim: start correcting afresh
        elif self.feedback_gain and self._seen_y is not None and abs(seen - self._seen_y) < self.rest_fh:
            js = self.joystick
            miss = js.angle_for(self.aim_y) - js.angle_for(seen)  # how much further the block must turn (rad)
            if abs(miss) > js.deadband_rad:
                c = self.correction + self.feedback_gain * miss
                self.correction = min(max(c, -self.max_correction_rad), self.max_correction_rad)
                self.corrections += 1
        self._seen_y = seen
        self.aim_y = aim
        self.operator.set_target(self.joystick.angle_for(aim) + self.correction, t)

    def angle(self, t: float) -> float:
        """The operator block's true angle (rad) at ``t`` (s): what a sensor on the operator's block sees."""
        return self.operator.angle(t)

    def describe(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "look_s": self.look_s,
            "error_fh_per_s": self.error_fh_per_s,
            "feedback_gain": self.feedback_gain,
            "max_correction_rad": self.max_correction_rad,
            "rest_fh": self.rest_fh,
            "operator": self.operator.describe(),
        }
