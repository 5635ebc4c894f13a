"""What every command (``urbanvla-<name>``, ``python -m urbanvla_jax.<name>``) shares: a bad
file is one line, a bad number is refused by ``argparse``.

    def main(argv=None) -> int:
        return cli.run(_export, argv, prog="python -m urbanvla_jax.export")

``run`` calls the command and turns the errors a user's input causes (``USER_ERRORS``: a
``ValueError`` such as a ``BundleError``, ``DatasetError``, ``DamagedCheckpoint``, a JSON or
UTF-8 decode error; an ``OSError`` about a named file or connection; a ``KeyError`` of a field a
file lacks) into ``prog: error: message`` on stderr and exit status 1. ``argparse`` keeps exit
status 2 for a bad argument (its usage and one line). ``SystemExit`` and ``KeyboardInterrupt``
pass as they are. With ``URBANVLA_TRACEBACK=1`` in the environment the error is raised again,
traceback and all (for developers).

The ``type=`` helpers (``finite_float``, ``positive_float``, ``non_negative_float``,
``positive_fraction``, ``positive_int``, ``non_negative_int``, ``port``) refuse nan, inf and numbers out
of range while the arguments are parsed. This module imports the standard library alone, so any
command's parser can use it before jax is imported.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence

TRACEBACK_ENV = "URBANVLA_TRACEBACK"
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, KeyError)
# What a path was expected to be, by the OSError its use raised.
_EXPECTED_PATH = {
    FileNotFoundError: "expected an existing path",
    FileExistsError: "expected a directory, or a path that does not exist yet",
    IsADirectoryError: "expected a file",
    NotADirectoryError: "expected a directory (or a path through directories)",
    PermissionError: "expected a path this user may read (or write, for an output)",
}

Command = Callable[[Sequence[str] | None], int]


def error_line(error: BaseException) -> str:
    """``error`` as one line: its message, or for an ``OSError`` about a file the file, what went
    wrong and what was expected; for a ``KeyError`` the missing key."""
    if isinstance(error, OSError) and error.filename is not None:
        path = str(error.filename) if error.filename2 is None else f"{error.filename} -> {error.filename2}"
        expected = next((text for kind, text in _EXPECTED_PATH.items() if isinstance(error, kind)), None)
        message = f"{path}: {error.strerror or type(error).__name__}"
        message = f"{message} ({expected})" if expected else message
    elif isinstance(error, KeyError) and len(error.args) == 1:
        key = error.args[0]            # a key, or a message raised as a KeyError
        message = key if isinstance(key, str) and " " in key else f"missing field {key!r}"
    else:
        message = str(error)
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    return "; ".join(lines) or type(error).__name__


def run(command: Command, argv: Sequence[str] | None, *, prog: str,
        errors: tuple[type[BaseException], ...] = ()) -> int:
    """``command(argv)``'s exit status; 1, with ``prog: error: <error_line>`` on stderr, for one of
    ``USER_ERRORS`` or ``errors`` (the command's own failures that are no bug, e.g. a run that
    stopped on non-finite steps). Raised again when ``$URBANVLA_TRACEBACK`` is set (not 0)."""
    try:
        return command(argv)
    except (*USER_ERRORS, *errors) as e:
        if os.environ.get(TRACEBACK_ENV, "0") not in ("", "0"):
            raise
        print(f"{prog}: error: {error_line(e)}", file=sys.stderr)
        return 1


def _number(text: str, kind: type, expected: str, accept: Callable[[float], bool]):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not (math.isfinite(value) and accept(value)):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """A finite number (not nan, not inf)."""
    return _number(text, float, "a finite number", lambda v: True)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _number(text, float, "a finite number > 0", lambda v: v > 0)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return _number(text, float, "a finite number >= 0", lambda v: v >= 0)


def positive_fraction(text: str) -> float:
    """A number in (0, 1]."""
    return _number(text, float, "a number in (0, 1]", lambda v: 0 < v <= 1)


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _number(text, int, "an integer >= 1", lambda v: v >= 1)


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return _number(text, int, "an integer >= 0", lambda v: v >= 0)


def port(text: str) -> int:
    """A TCP port: an integer in [0, 65535] (0: any free one)."""
    return _number(text, int, "a TCP port in [0, 65535]", lambda v: 0 <= v <= 65535)
