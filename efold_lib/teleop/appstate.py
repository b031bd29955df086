"""The live apps' Start / Stop / E-stop / Reset logic as a small state machine, free of widgets.

=============  ===========================================================================
state          meaning
=============  ===========================================================================
``idle``       ready after construction or Reset: nothing has run since; Start begins at t = 0
``running``    the control loop is stepping
``stopped``    paused by Stop (or a timed run that finished): Start continues where it stopped
``estopped``   the emergency stop is latched: the hand is frozen; only Reset clears it
``ended``      the session ended by itself (block dropped or turned over, simulation diverged,
               game over): only Reset starts over
``closed``     the app was closed: nothing more happens
=============  ===========================================================================

Transitions (an event not listed for a state raises :class:`AppStateError`, whose message says
what to press instead):

* ``start``: idle, stopped -> running; running -> running (already running: nothing happens);
* ``stop``: running -> stopped; idle, stopped, estopped, ended stay as they are;
* ``estop``: idle, running, stopped, ended, estopped -> estopped;
* ``reset``: every state but closed -> idle;
* ``end``: running -> ended (the loop stopped itself; the reason is kept in :attr:`AppState.reason`);
* ``finish``: running -> stopped (a timed run used up its seconds);
* ``close``: every state -> closed.
"""

from __future__ import annotations

__all__ = ["STATES", "AppState", "AppStateError"]

STATES: tuple[str, ...] = ("idle", "running", "stopped", "estopped", "ended", "closed")

_TABLE: dict[str, dict[str, str]] = {
    "start": {"idle": "running", "stopped": "running", "running": "running"},
    "stop": {"running": "stopped", "idle": "idle", "stopped": "stopped", "estopped": "estopped", "ended": "ended"},
    "estop": {s: "estopped" for s in ("idle", "running", "stopped", "estopped", "ended")},
    "reset": {s: "idle" for s in STATES if s != "closed"},
    "end": {"running": "ended"},
    "finish": {"running": "stopped"},
    "close": {s: "closed" for s in STATES},
}

EVENTS: tuple[str, ...] = tuple(_TABLE)


class AppStateError(RuntimeError):
    """An event that the current state does not allow (Start while the E-stop is latched, say)."""


class AppState:
    """The current state of a live app and its transitions (see the module docstring)."""

    def __init__(self) -> None:
        self.state = "idle"
        self.reason: str | None = None
        """Why the session ended (state ``ended``), else ``None``."""
        self.history: list[tuple[str, str, str]] = []
        """``(event, from, to)`` of every transition so far."""

    def can(self, event: str) -> bool:
        """Whether ``event`` is allowed now."""
        return self.state in _TABLE.get(event, {})

    def fire(self, event: str, reason: str | None = None) -> str:
        """Apply ``event``; returns the new state. Raises :class:`AppStateError` when the state does not allow it,
        ``ValueError`` for an unknown event."""
        if event not in _TABLE:
            raise ValueError(f"unknown event {event!r}; use one of {', '.join(EVENTS)}")
        new = _TABLE[event].get(self.state)
        if new is None:
            raise AppStateError(self._refusal(event))
        old, self.state = self.state, new
        if event == "end":
            self.reason = reason
        elif new != old:
            self.reason = None
        self.history.append((event, old, new))
        return new

    def _refusal(self, event: str) -> str:
        if self.state == "closed":
            return f"the app is closed: {event} does nothing (make a new app)"
        if self.state == "estopped":
            return "the E-stop is latched: press Reset first"
        if self.state == "ended":
            return f"the session ended ({self.reason or 'stopped by itself'}): press Reset first"
        return f"{event} is not possible while {self.state}"

    def __repr__(self) -> str:
        return f"AppState({self.state!r})"
