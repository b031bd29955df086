"""Pong in JupyterLab: the game next to the live hand, the operator on a slider or a webcam.

:class:`PongApp` wraps a :class:`~efold_lib.teleop.ui.TeleopApp` (slider, source dropdown, hand
view, strip chart, Start/Stop/E-stop/Reset, all at the 25 Hz control rate as an asyncio task) and
adds the game: after every control step the paddle moves to where the joystick puts it, the
telemanipulated block's angle (``telemanipulated``) or the operator's reading (``direct``), and the
game advances one step. The score is shown live; a dropped block ends the game as a failure;
"New game" starts the same seeded game again (press Start to play it). The game's length does not
depend on a notebook's budget: a notebook may let the stand-in play part of a game
(``play(max_seconds=...)``) and then start a full one for the student with :meth:`PongApp.new_game`.

In CI, :meth:`PongApp.start` with ``stand_in=True`` lets a :class:`~efold_lib.pong.player.StandInPlayer`
watch the ball and move the slider from code.
"""

from __future__ import annotations

import asyncio
from typing import Any

from efold_lib.goals import DT
from efold_lib.pong.game import Joystick, PongConfig, PongGame
from efold_lib.pong.match import CONTROL_MODES
from efold_lib.pong.player import StandInPlayer
from efold_lib.teleop.appstate import AppStateError
from efold_lib.teleop.sources import finite_number

__all__ = ["PongApp"]


class PongApp:
    """The Pong app (see the module docstring).

    Args:
        policy: the telemanipulation policy (name or object; default ``"efold-authors"``).
        control: ``"telemanipulated"`` or ``"direct"`` (switchable in the app).
        config, joystick: the game's settings and angle-to-paddle mapping.
        seed: game, sensor and environment seed.
        size: side of the hand view (px); the game is drawn ``4/3 * size`` wide, ``size`` high.
        render: draw the hand (``False``: game, chart and status only).
        sources: the operator sources offered (see :class:`~efold_lib.teleop.ui.TeleopApp`).
    """

    def __init__(
        self,
        policy: Any = "efold-authors",
        control: str = "telemanipulated",
        config: PongConfig | None = None,
        joystick: Joystick | None = None,
        seed: int = 0,
        size: int = 240,
        render: bool = True,
        sources: tuple[str, ...] | None = None,
    ) -> None:
        import ipywidgets as W

        from efold_lib.teleop.ui import TeleopApp, encode_image

        if control not in CONTROL_MODES:
            raise ValueError(f"unknown control mode {control!r}; use one of {', '.join(CONTROL_MODES)}")
        self._encode = encode_image
        self.config = config or PongConfig()
        self.joystick = joystick or Joystick(paddle_size=self.config.paddle_size)
        self.seed = int(seed)
        self.game = PongGame(self.config, seed=self.seed)
        self.teleop = TeleopApp(policy, sources=sources, size=size, seed=seed, render=render)
        self.teleop.slider.min, self.teleop.slider.max = (-self.joystick.range_rad - 0.2, self.joystick.range_rad + 0.2)
        self.player: StandInPlayer | None = None
        self._stand_in = False  # the stand-in player drives the slider in this run
        self._teleop_view = self.teleop.loop.view
        self.teleop.loop.view = self._view
        self._paddle_angle = self.joystick.center

        self.control = W.ToggleButtons(
            options=list(CONTROL_MODES), value=control, description="control", style={"description_width": "60px"}
        )
        self.new_game_button = W.Button(description="New game", icon="repeat")
        self.new_game_button.on_click(lambda _: self.teleop._safe(self.new_game))
        self.game_image = W.Image(format="jpeg", width=int(size * 4 / 3), height=size)
        self.score = W.HTML()
        self.game_image.add_class("efold-game")
        self.score.add_class("efold-score")
        t = self.teleop
        t.actions.update(start=self.start, reset=self.new_game, close=self.close)  # the buttons act on the game
        side = [t.chart_image, t.legend] + ([t.browser_camera] if t.browser_camera is not None else [])
        self.widget = W.VBox(
            [
                W.HBox([self.control, self.new_game_button]),
                W.HBox([self.game_image, t.image]),
                self.score,
                W.VBox([t.slider, t.slider_help]),
                W.HBox([t.dropdown, t.lead_slider, t.leash_slider]),
                t.buttons,
                W.HBox(side),
                t.status,
            ]
        )
        self._game_w, self._game_h = int(size * 4 / 3), int(size)
        self._show_game()

    # ------------------------------------------------------------------ control
    @property
    def loop(self) -> Any:
        return self.teleop.loop

    def start(self, seconds: float | None = None, stand_in: bool = False) -> asyncio.Task:
        """Start (or continue) the game; ``stand_in``: the stand-in player moves the slider from code (otherwise
        the slider or the chosen sensor is the player)."""
        if self.game.over:
            raise AppStateError("the game is over: press New game")
        driver = None
        self._stand_in = bool(stand_in)
        if stand_in:
            if self.player is None:
                self.player = StandInPlayer(self.joystick, seed=self.seed)
            driver = self.player.operator
        return self.teleop.start(seconds, driver=driver)

    def stop(self) -> None:
        self.teleop.stop()

    def new_game(self) -> None:
        """Stop, reset the hand and the sensors, set up the same seeded game again (Start plays it)."""
        self.teleop.reset()
        self._stand_in = False
        self.game.reset()
        if self.player is not None:
            self.player.reset()
        self._paddle_angle = self.joystick.center
        self._show_game()

    async def play(self, stand_in: bool = True, max_seconds: float | None = None) -> dict[str, Any]:
        """Play the game to its end (or ``max_seconds`` of control time); returns :meth:`result`."""
        limit = max_seconds if max_seconds is not None else self.config.max_game_seconds()
        task = self.start(limit, stand_in=stand_in)
        await task
        self.stop()
        return self.result()

    def result(self) -> dict[str, Any]:
        """The game's score plus the loop's timing and the view's frame rate."""
        m = self.teleop.metrics()
        return {
            **self.game.score(),
            "over": self.game.over,
            "control": self.control.value,
            "source": m.get("source"),
            "loop_ms_p50": m.get("loop_ms_p50"),
            "loop_ms_p99": m.get("loop_ms_p99"),
            "overruns": m.get("overruns"),
            "fps": m.get("fps"),
            "frames": m.get("frames"),
            "render_error": m.get("render_error"),
        }

    def close(self) -> None:
        """Stop and close the game and its teleoperation app (also from the Close button). Idempotent."""
        self.teleop.close()
        self.widget.close()

    # ------------------------------------------------------------------ per step
    def _view(self, rec: Any, loop: Any) -> None:
        if self._teleop_view is not None:
            self._teleop_view(rec, loop)
        if self.game.over or rec.estop:
            return
        if rec.dropped or rec.diverged or rec.tipped:
            self.game.drop()
        else:
            if self.player is not None and self._stand_in:
                self.player.update(self.game, rec.t + DT)  # the time of the next step
            if self.control.value == "telemanipulated":
                self._paddle_angle = rec.angle
            elif rec.fresh and finite_number(rec.raw) is not None:  # direct: the operator's reading
                self._paddle_angle = finite_number(rec.raw)
            self.game.step(self.joystick.paddle(self._paddle_angle))
        if self.game.over:
            loop.stop("game over")
        self._show_game()

    def _show_game(self) -> None:
        self.game_image.value = self._encode(self.game.render(self._game_w, self._game_h), "jpeg")
        g = self.game
        state = "<b style='color:#b00'>GAME OVER</b>" if g.over else ""
        self.score.value = (
            f"<b>{self.control.value}</b> | hits <b style='color:#2e7d32'>{g.hits}</b> | failures "
            f"<b style='color:#c62828'>{g.failures}</b> | drops {g.drops} | ball {g.arrivals}"
            f"/{g.config.balls} | t {g.t:.1f} s {state}"
        )

    def _ipython_display_(self) -> None:  # pragma: no cover - Jupyter only
        from IPython.display import display

        display(self.widget)
