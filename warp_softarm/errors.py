"""Error types and their exit codes (docs/conventions.md section 4).

InputError -> exit 2 (bad input; the message names the field and the value).
SimulationDiverged, NotConverged -> exit 1 (a failure of the computation).
"""


class SoftArmError(Exception):
    """Base class of every error warp_softarm raises on purpose."""

    exit_code = 1


class InputError(SoftArmError, ValueError):
    """Bad user input: names the offending field and value.

    Args:
        field: dotted name of the input field (e.g. ``params.mu`` or ``--nodes``).
        value: the offending value, echoed in the message.
        reason: why it is rejected.
    """

    exit_code = 2

    def __init__(self, field: str, value, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        shown = repr(value)
        if len(shown) > 200:
            shown = shown[:197] + "..."
        super().__init__(f"invalid {field} = {shown}: {reason}")


class SimulationDiverged(SoftArmError):
    """The dynamics blew up (NaN or constraint error growth); says where and when."""

    exit_code = 1


class NotConverged(SoftArmError):
    """An iterative solver did not reach its tolerance."""

    exit_code = 1
