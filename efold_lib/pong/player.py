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
(:meth:`Joystick.angle_for`). The player is *open loop*: it does not look at where the paddle
actually is, so in telemanipulated play every tracking error of the robot shows in the score (a
real player would also correct by eye).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from efold_lib.pong.game import Joystick, PongGame
from efold_lib.teleop.operator import StandInOperator

__all__ = ["StandInPlayer"]


class StandInPlayer:
    """Watches a :class:`PongGame`, moves a :class:`StandInOperator`'s block (see the module docstring).

    Args:
        joystick: the angle-to-paddle mapping (its inverse gives the block angle to aim for).
        seed: seed of the operator and of the estimation errors.
        look_s: time between two looks at the game (s).
        error_fh_per_s: standard deviation of the intercept estimate per second of look-ahead (fh/s).
        operator: the operator to drive (default a seeded stand-in without look-away pauses).
    """

    def __init__(self, joystick: Joystick | None = None, seed: int = 0, look_s: float = 0.2,
                 error_fh_per_s: float = 0.03, operator: StandInOperator | None = None) -> None:
        if not (math.isfinite(look_s) and look_s > 0):
            raise ValueError(f"look_s must be > 0, got {look_s!r}")
        if not (math.isfinite(error_fh_per_s) and error_fh_per_s >= 0):
            raise ValueError(f"error_fh_per_s must be >= 0, got {error_fh_per_s!r}")
        self.joystick = joystick or Joystick()
        self.seed = int(seed)
        self.look_s = float(look_s)
        self.error_fh_per_s = float(error_fh_per_s)
        self.operator = operator or StandInOperator(seed=seed, start=self.joystick.center, pause_rate=0.0,
                                                    target=self.joystick.center)
        self.reset()

    def reset(self) -> None:
        """Back to the start (same seed, same future)."""
        self.rng = np.random.default_rng([self.seed, 7])
        self.operator.reset()
        self.operator.set_target(self.joystick.center, 0.0)
        self._next_look = 0.0
        self.aim_y = 0.5
        self.looks = 0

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
        self.aim_y = self.desired_paddle(game)
        self.operator.set_target(self.joystick.angle_for(self.aim_y), t)

    def angle(self, t: float) -> float:
        """The operator block's true angle (rad) at ``t`` (s): what a sensor on the operator's block sees."""
        return self.operator.angle(t)

    def describe(self) -> dict[str, Any]:
        return {"seed": self.seed, "look_s": self.look_s, "error_fh_per_s": self.error_fh_per_s,
                "operator": self.operator.describe()}
