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


class OutputExists(InputError):
    """An output file (or a checkpoint, or a study folder) that is already there.

    ``path`` names it. The library's message says what is there; the command line adds the
    option that replaces it (``--overwrite``) or continues it (``--resume``) where that applies
    (``resumable``).
    """

    def __init__(self, path, message: str | None = None, resumable: bool = False):
        self.path = str(path)
        self.resumable = bool(resumable)
        super().__init__(message or f"output {self.path!r} exists")


class NotInEquilibrium(InputError):
    """A packing above the force tolerance that the caller did not allow to be relaxed."""


class OutputError(GranularSoundError, OSError):
    """An output that could not be written although it was checked writable beforehand
    (the disk filled up, the folder went away, its permissions changed)."""


class GranularSoundWarning(UserWarning):
    """Something the package did on its own that the user should know about (e.g. runs
    whose time steps or wave vectors differ slightly, merged into one group)."""
