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


def cli_flag(field: str) -> str:
    """The command-line flag of a library argument: ``n_starts`` -> ``--n-starts``."""
    return "--" + field.replace("_", "-")


class flag_names:  # noqa: N801 (used as a context manager, like contextlib's)
    """Re-raise an InputError naming a library argument as naming its command-line flag.

    Library calls name their Python arguments (``grid``, ``n_starts``); the CLI wraps them in
    ``with flag_names("grid", "n_starts", out_dir="--out"):`` so that its messages name the flags
    the user typed (``--grid``, ``--n-starts``, ``--out``). Positional names map by
    :func:`cli_flag`, keywords give the flag; a dotted field (``deactivation_sets.interval``)
    is translated by its first part. Other errors pass unchanged.
    """

    def __init__(self, *names: str, **flags: str):
        self.flags = {**{name: cli_flag(name) for name in names}, **flags}

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if not isinstance(exc, InputError):
            return False
        head, dot, rest = exc.field.partition(".")
        flag = self.flags.get(head)
        if flag is None:
            return False
        raise InputError(flag + dot + rest, exc.value, exc.reason) from exc.__cause__
