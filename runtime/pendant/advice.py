"""Faults in plain language with what to do next, from the executive's state and message."""
from __future__ import annotations

#: (substring of the executive's message, what happened, what to do next); the first match wins.
_RULES = (
    ("supervisor: tcp speed", "the tool moved faster than allowed", "reset, then continue at a lower speed override"),
    ("workspace", "the tool left its allowed workspace", "reset, then jog back inside the workspace"),
    ("table", "the tool or an arm link came too close to the table", "reset, then jog upward (+z) away from the table"),
    ("keep-out", "an arm link entered a keep-out zone", "reset, then jog out of the zone"),
    ("deadline misses", "the control loop ran late several ticks in a row", "reset; if it repeats, stop other programs on this computer"),
    ("driver state is stale", "the arm stopped reporting its state", "check the arm's cable and controller, then reset"),
    ("reading the arm failed", "the connection to the arm was lost", "check the cable and the controller, then reset"),
    ("commanding the arm failed", "the arm did not accept a command", "check the controller for its own error, then reset"),
    ("non-finite", "a motion command was corrupt (not a number); nothing was sent", "reset; report the run that caused it"),
    ("reset refused: the arm is still moving", "the arm is still moving", "wait until it stands still, then reset again"),
    ("still braking", "the e-stop is still braking", "wait a moment, then reset"),
)
_BY_STATE = {
    "estop": ("e-stop: the arm braked and its drives are off", "make the cell safe, then acknowledge with reset (Ctrl+R)"),
    "protective_stop": ("protective stop: the arm was stopped and holds its position", "find the cause below, then reset (Ctrl+R)"),
    "fault": ("fault: the arm is stopped and nothing is sent to it", "fix the cause below, then reset (Ctrl+R)"),
}


def explain(state: str, message: str) -> dict | None:
    """``{"what", "next", "detail"}`` for a stop state, else None."""
    if state not in _BY_STATE:
        return None
    what, todo = _BY_STATE[state]
    low = message.lower()
    for key, cause, next_step in _RULES:
        if key in low:
            return {"what": f"{what}; {cause}", "next": next_step, "detail": message}
    return {"what": what, "next": todo, "detail": message}
