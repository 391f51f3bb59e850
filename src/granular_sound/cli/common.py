"""What every command shares: the write policy with option names, warnings on stderr.

The library's messages name Python parameters; these helpers put the command's option
(``--out``, ``--figure``) in front and say which option replaces or continues an existing
output (``--overwrite``, ``--resume``).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import typer

from granular_sound.errors import GranularSoundWarning, InputError, OutputExists


def overwrite_hint(exc: OutputExists) -> str:
    """The options that deal with an existing output."""
    if exc.resumable:
        return "pass --overwrite to replace it or --resume to continue its run"
    return "pass --overwrite to replace it"


def check_outputs(outputs: Iterable[tuple[str, Path | None, str | None]], *,
                  inputs: Iterable[str | os.PathLike] = (), overwrite: bool = False,
                  resumable: bool = False) -> None:
    """The write policy (:func:`granular_sound.io.atomic.check_output`) for each
    (option, path, kind) before any work; messages start with the option. Two options
    naming one file are refused too."""
    from granular_sound.io.atomic import check_distinct, check_output

    outputs = [(flag, p, kind) for flag, p, kind in outputs if p is not None]
    inputs = [i for i in inputs if i is not None]
    try:
        check_distinct(p for _, p, _ in outputs)
    except InputError as exc:
        flags = ", ".join(flag for flag, _, _ in outputs)
        raise InputError(f"{flags}: {exc}") from None
    for flag, path, kind in outputs:
        try:
            check_output(path, overwrite=overwrite, inputs=inputs, kind=kind)
        except OutputExists as exc:
            exc.resumable = resumable
            raise InputError(f"{flag}: {exc}: {overwrite_hint(exc)}") from None
        except InputError as exc:
            raise InputError(f"{flag}: {exc}") from None


@contextlib.contextmanager
def option(flag: str) -> Iterator[None]:
    """Prefix the InputError raised inside with the option it is about."""
    try:
        yield
    except OutputExists:
        raise
    except InputError as exc:
        if str(exc).startswith(flag):
            raise
        raise InputError(f"{flag}: {exc}") from None


@contextlib.contextmanager
def warnings_to_stderr() -> Iterator[None]:
    """Show the package's warnings as 'warning: ...' lines on stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GranularSoundWarning)
        try:
            yield
        finally:
            seen = set()
            for w in caught:
                if not issubclass(w.category, GranularSoundWarning):
                    warnings.showwarning(w.message, w.category, w.filename, w.lineno)
                elif str(w.message) not in seen:
                    seen.add(str(w.message))
                    typer.echo(f"warning: {w.message}", err=True)
