"""The engage state machine of one drive-by-wire actuator (no JAX, no I/O).

Kits such as PACMod take control of a system only on a DISABLE -> ENABLE transition of its
command's ENABLE bit, and drop it on an operator override. Per actuator (a mapping's
``[[actuator]]``)::

    disengaged --request--> engaging --N frames with ENABLE = 0--> engaged
        ^                      |                                      |
        +------ override or fault report (or a request refused) ------+

* **disengaged**: the actuator's command messages carry ENABLE = 0. Left only on an explicit
  request (:func:`request`: the API ``VehicleLoop.request_engage``, the CLI, or a mapped CAN
  input), never on its own after an override or a fault; a request is refused while the latest
  report still shows the override or the fault.
* **engaging**: ``engage_frames`` frames of the actuator's messages go out with ENABLE = 0
  (:func:`sent`), then it is engaged.
* **engaged**: ENABLE follows the command's ``enable``. An override or fault report
  (:func:`report`) disengages at once, from engaging too.

Every function returns the new :class:`EngageState` and, when the state changed, the
:class:`Transition` to log (or None).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "DISENGAGED",
    "ENGAGING",
    "ENGAGED",
    "EngageState",
    "Transition",
    "initial",
    "request",
    "sent",
    "report",
]

DISENGAGED, ENGAGING, ENGAGED = "disengaged", "engaging", "engaged"


class EngageState(NamedTuple):
    """``state``; ``frames_left`` with ENABLE = 0 while engaging; the latest override and fault
    report values (True: active); ``reason`` of the last transition."""

    state: str = DISENGAGED
    frames_left: int = 0
    override: bool = False
    fault: bool = False
    reason: str = "start"


class Transition(NamedTuple):
    """One logged change: when, which actuator, from, to, why."""

    time: float
    actuator: str
    old: str
    new: str
    reason: str

    def to_dict(self) -> dict:
        return {"type": "engage", **self._asdict()}


def initial() -> EngageState:
    """Disengaged, nothing reported yet."""
    return EngageState()


def _move(s: EngageState, new: str, frames: int, reason: str, name: str, t: float):
    if new == s.state:
        return s._replace(frames_left=frames), None
    return (
        s._replace(state=new, frames_left=frames, reason=reason),
        Transition(t, name, s.state, new, reason),
    )


def request(
    s: EngageState, engage_frames: int, name: str, t: float, why: str = "request"
) -> tuple[EngageState, Transition | None]:
    """An explicit engage request: disengaged -> engaging (or engaged if ``engage_frames`` is 0);
    refused (logged, state kept) while an override or fault is reported; no-op otherwise."""
    if s.state != DISENGAGED:
        return s, None
    if s.override or s.fault:
        what = "override" if s.override else "fault"
        return s, Transition(t, name, s.state, s.state, f"{why} refused: {what} active")
    if engage_frames <= 0:
        return _move(s, ENGAGED, 0, why, name, t)
    return _move(s, ENGAGING, engage_frames, why, name, t)


def sent(s: EngageState, name: str, t: float) -> tuple[EngageState, Transition | None]:
    """One frame of the actuator's messages went out (with ENABLE = 0 while engaging)."""
    if s.state != ENGAGING:
        return s, None
    left = s.frames_left - 1
    if left <= 0:
        return _move(s, ENGAGED, 0, "engage frames sent", name, t)
    return s._replace(frames_left=left), None


def report(
    s: EngageState,
    override: bool | None,
    fault: bool | None,
    name: str,
    t: float,
    what: str = "",
) -> tuple[EngageState, Transition | None]:
    """A report with the actuator's override and/or fault signals (None: not in this report)."""
    if override is not None:
        s = s._replace(override=bool(override))
    if fault is not None:
        s = s._replace(fault=bool(fault))
    active = bool(override) or bool(fault)
    if active and s.state != DISENGAGED:
        kind = "override" if override else "fault"
        return _move(s, DISENGAGED, 0, f"{kind}{': ' + what if what else ''}", name, t)
    return s, None
