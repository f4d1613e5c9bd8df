"""Why a vehicle process stopped, told before it exits: a STATUSTEXT and an exit status.

A vehicle whose closed loop diverged (its state beyond what the wire can carry, the
in-process engine's ``diverged`` condition) sends the fusion center one STATUSTEXT
``diverged at step K`` (severity EMERGENCY) and exits with ``EXIT_DIVERGED``, so the fusion
center reports a ``diverged`` violation at step K and the launcher does not take the exit for
a crash.
"""

from __future__ import annotations

from mavwire.generated import mqs as mav

EXIT_DIVERGED = 3  # a vehicle process's exit status after it reported its divergence
DIVERGED_PREFIX = "diverged at step "


def encode_diverged(step: int) -> mav.MAVLink_statustext_message:
    """The STATUSTEXT a diverging vehicle sends at ``step`` (the step it could not carry)."""
    text = f"{DIVERGED_PREFIX}{int(step)}".encode("ascii")
    return mav.MAVLink_statustext_message(mav.MAV_SEVERITY_EMERGENCY, text)


def diverged_step(msg: mav.MAVLink_message) -> int | None:
    """The step of a divergence report, or None for any other frame."""
    if msg.get_type() != "STATUSTEXT" or msg.severity != mav.MAV_SEVERITY_EMERGENCY:
        return None
    text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
    tail = text.rstrip("\x00").removeprefix(DIVERGED_PREFIX)
    if tail == text or not tail.isdigit():
        return None
    return int(tail)
