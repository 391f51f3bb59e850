"""The package's exceptions: one base, and the kinds a caller may want to tell apart.

Library code raises these with messages in the library's terms (parameter names of the
Python API, physical quantities); the command line prints them on one line, adds the
option names where they differ, and exits with status 2.
"""


class GranularSoundError(Exception):
    """Base of every error this package raises on purpose."""


class InputError(GranularSoundError, ValueError):
    """A user-supplied value, file or option that cannot be accepted.

    The message names the offending value and what would be accepted; it is raised before
    any work starts.
    """


class ComputationError(GranularSoundError, RuntimeError):
    """A computation that ran but could not reach its result (a budget spent, a divergence)."""


class MinimizationFailed(ComputationError):
    """FIRE ran out of its iteration budget (or stalled) before reaching the tolerance."""


class IntegrationDiverged(ComputationError):
    """The time integration blew up (a time step above the stability limit)."""
