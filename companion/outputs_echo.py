"""Whether the base applied the auxiliary outputs asked of it: BASE_STATUS's echo against the requests.

Owns the comparison of the servo and relay outputs the base reports it applied (BASE_STATUS's extension
fields) with the ones the vehicle asked for, status by status, and the one typed problem it raises when they
disagree for longer than a short grace. The base may refuse a BASE_OUTPUTS (kill latched, watchdog tripped, a
pulse it does not make) or turn every output off by itself (watchdog); the vehicle then learns it here.

The grace counts BASE_STATUS frames (10 Hz), not time, so a busy companion that reads several at once is not
misled: an echo agrees when it equals a request in force at the previous status or asked since (the base
applies a BASE_OUTPUTS between two statuses, so the first status after a change may still show the old
state), and the problem is raised at the second status in a row that agrees with none. Then once: it is
raised again only after the echo agreed in between. So a repeat toggling faster than two statuses is
checked loosely: an echo of either of its states agrees. A base that does not report its outputs (firmware
before the extension fields) is never compared. Sans-IO and clock-free.
"""

from __future__ import annotations

import enum

from companion.outputs import AuxOutputs

__all__ = ["GRACE_STATUSES", "EchoProblem", "OutputsEcho"]

GRACE_STATUSES = 2  # consecutive disagreeing statuses that raise the problem (0.2 s at 10 Hz)


class EchoProblem(enum.Enum):
    """Why the outputs the base applied are not the ones asked for, as its BASE_STATUS flags say."""

    KILL_LATCHED = "kill_latched"  # the base holds every output off while its kill is latched
    WATCHDOG_TRIPPED = "watchdog_tripped"  # the command watchdog turned them off and refuses anything on
    NOT_APPLIED = "not_applied"  # neither: a BASE_OUTPUTS refused (a pulse it does not make) or never arrived


class OutputsEcho:
    """The last echo the base sent, and whether it disagrees with what was asked (see the module docstring)."""

    def __init__(self) -> None:
        self.applied: AuxOutputs | None = None  # the last echo; None: no status yet, or a base that does not echo
        self._recent: list[AuxOutputs] = []  # in force at the previous status, and asked since
        self._misses = 0
        self._raised = False

    def asked(self, outputs: AuxOutputs) -> None:
        """The outputs the vehicle asks the base for now (every control cycle)."""
        if not self._recent or self._recent[-1] != outputs:
            self._recent.append(outputs)

    def on_status(self, applied: AuxOutputs | None, requested: AuxOutputs, *, killed: bool,
                  watchdog_tripped: bool) -> EchoProblem | None:
        """A new BASE_STATUS with its echo (None: the base does not report one) while ``requested`` is asked:
        the problem when it is raised by this status, else None."""
        self.asked(requested)
        candidates, self._recent = self._recent, [requested]
        self.applied = applied
        if applied is None or applied in candidates:
            self._misses = 0
            self._raised = False
            return None
        self._misses += 1
        if self._misses < GRACE_STATUSES or self._raised:
            return None
        self._raised = True
        if killed:
            return EchoProblem.KILL_LATCHED
        return EchoProblem.WATCHDOG_TRIPPED if watchdog_tripped else EchoProblem.NOT_APPLIED
