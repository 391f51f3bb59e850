"""The command line: ``granular-sound COMMAND ...`` (typer).

Each command is a thin layer over the library. Every error the package raises on purpose
(:class:`~granular_sound.errors.GranularSoundError`: bad input, refused outputs, sizes that
cannot fit in memory, failed computations) is printed on one line ``error: ...`` (no
traceback) with exit status 2; an existing output gets the option that replaces it, a packing
out of balance the options that relax it. Ctrl-C exits with 130 after one line saying how
to resume.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading

import typer

from granular_sound.cli import (
    analysis_commands,
    dynamics_commands,
    matrix_commands,
    packing_commands,
    study_commands,
)
from granular_sound.cli.common import overwrite_hint
from granular_sound.errors import GranularSoundError, NotInEquilibrium, OutputExists

app = typer.Typer(
    name="granular-sound",
    help="Sound damping in jammed frictionless granular packings (Saitoh & Mizuno).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _commands in (packing_commands, matrix_commands, dynamics_commands, analysis_commands,
                  study_commands):
    _commands.register(app)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app; a GranularSoundError becomes one line and exit 2."""
    try:
        rv = app(args=argv, standalone_mode=False)
        if isinstance(rv, int) and rv:
            return _exit(rv)
    except OutputExists as exc:
        typer.echo(f"error: {_one_line(exc)}: {overwrite_hint(exc)}", err=True)
        return _exit(2)
    except NotInEquilibrium as exc:
        typer.echo(f"error: {_one_line(exc)}; let the command relax it (--relax) or raise "
                   "--tolerance", err=True)
        return _exit(2)
    except GranularSoundError as exc:
        typer.echo(f"error: {_one_line(exc)}", err=True)
        return _exit(2)
    except MemoryError as exc:
        typer.echo(f"error: out of memory{': ' + _one_line(exc) if str(exc) else ''} (the "
                   "estimate before the work was too low: choose a smaller size)", err=True)
        return _exit(2)
    except typer.Exit as exc:
        return _exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("interrupted", err=True)
        return _exit(130)
    except Exception as exc:
        # usage errors of typer's click layer (bad option values, missing options)
        if hasattr(exc, "format_message") and hasattr(exc, "exit_code"):
            hint = ""
            param = getattr(exc, "param", None)
            if param is not None and getattr(param, "opts", None):
                hint = f"{'/'.join(param.opts)}: "
            typer.echo(f"error: {hint}{_one_line(exc.format_message())}", err=True)
            return _exit(2)
        raise
    return _exit(0)


def _exit(code: int) -> int:
    if __name__ == "__main__" or sys.argv and sys.argv[0].endswith("granular-sound"):
        _leave(code)
    return code


def _leave(code: int) -> None:
    """End the process with ``code``, skipping only the interpreter's teardown.

    NOTE: the teardown frees every module one by one: 0.5-1 s once numba, xarray and
    pandas are loaded (2 s on a loaded machine), spent on nothing a command still needs.
    The exit handlers (``atexit``: logging, multiprocessing, weakref finalizers) run and the
    output is flushed first; while a thread other than a daemon one runs, the process exits
    the normal way, which waits for it.
    """
    main_thread = threading.main_thread()
    if any(t is not main_thread and not t.daemon and t.is_alive()
           for t in threading.enumerate()):
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(code)


if __name__ == "__main__":
    main()
