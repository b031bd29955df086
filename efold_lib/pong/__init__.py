"""Pong with the telemanipulated block as a joystick (the paper's extension test).

* :mod:`efold_lib.pong.game` -- a small deterministic Pong at the control rate and the
  :class:`Joystick` that maps a block angle to the paddle;
* :mod:`efold_lib.pong.player` -- the stand-in player: watches the ball and moves the operator's
  block like a human (reaction time, minimum-jerk moves, tremor);
* :mod:`efold_lib.pong.match` -- games in the two control modes, ``direct`` (the operator's block
  through the sensor drives the paddle) and ``telemanipulated`` (the operator's angle is the
  policy's goal; the robot's block drives the paddle), and the paper's Table IV Pong part;
* :mod:`efold_lib.pong.ui` -- :class:`PongApp`, the game next to the live hand in JupyterLab;
* ``python -m efold_lib pong`` / ``pong-table`` (:mod:`efold_lib.pong.cli`).
"""

from __future__ import annotations

from typing import Any

from efold_lib.pong.game import GameEvent, Joystick, PongConfig, PongGame, predict_intercept
from efold_lib.pong.match import CONTROL_MODES, PAPER_PONG, play_game, play_games, pong_markdown, pong_table
from efold_lib.pong.player import StandInPlayer

__all__ = [
    "CONTROL_MODES",
    "PAPER_PONG",
    "GameEvent",
    "Joystick",
    "PongApp",
    "PongConfig",
    "PongGame",
    "StandInPlayer",
    "play_game",
    "play_games",
    "pong_markdown",
    "pong_table",
    "predict_intercept",
]


def __getattr__(name: str) -> Any:
    if name == "PongApp":  # ipywidgets only when asked for
        from efold_lib.pong.ui import PongApp

        return PongApp
    raise AttributeError(f"module 'efold_lib.pong' has no attribute {name!r}")
