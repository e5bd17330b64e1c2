"""What every command-line tool shares: XLA's CPU set-up, the ``--debug`` flag, and bad input
answered by one ``PROG: error: ...`` line and exit status 2 instead of a traceback."""

from __future__ import annotations

import argparse
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path

from sgl_jax import runtime

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2

# Exceptions that mean "the input is wrong" (files, flags, config keys, data): exit 2.
# DataError and config errors are ValueError/KeyError subclasses.
BAD_INPUT: tuple[type[BaseException], ...] = (OSError, KeyError, ValueError)


class BadInput(Exception):
    """Input a tool rejects with this exact message (exit status 2)."""


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--debug", action="store_true", help="show the Python traceback of an error"
    )


def message(error: BaseException) -> str:
    """The error's text without KeyError's quotes, or its type when it has none."""
    if isinstance(error, KeyError) and error.args:
        return str(error.args[0])
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        return f"{error.filename}: {error.strerror}"
    return str(error) or type(error).__name__


def run(
    prog: str,
    body: Callable[[], int],
    debug: bool,
    bad_input: tuple[type[BaseException], ...] = (),
    failures: tuple[type[BaseException], ...] = (),
) -> int:
    """``body()``'s exit code; errors become one line on stderr (``debug``: also the traceback).

    ``BAD_INPUT`` + ``bad_input`` and :class:`BadInput` exit 2, ``failures`` (e.g. a diverged
    training) exit 1 with their message, anything else exits 1 naming its type.
    """
    with warnings.catch_warnings():
        # Called in-process after JAX started (tests, notebooks), the caller's flags stand.
        warnings.simplefilter("ignore")
        runtime.configure_xla_for_cpu()  # before JAX starts its backend (console scripts too)
    try:
        return body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (BadInput, *BAD_INPUT, *bad_input) as error:
        _print(prog, f"error: {message(error)}", debug)
        return EXIT_BAD_INPUT
    except failures as error:
        _print(prog, message(error), debug)
        return EXIT_FAILED
    except Exception as error:  # noqa: BLE001 - a tool never ends in a bare traceback
        _print(
            prog,
            f"failed: {type(error).__name__}: {message(error)} (--debug shows the traceback)",
            debug,
        )
        return EXIT_FAILED


def _print(prog: str, text: str, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    print(f"{prog}: {text}", file=sys.stderr)


def writable_dir(path: str | Path, what: str) -> Path:
    """``path`` if it is, or can be created as, a writable folder; else :class:`BadInput`.

    Nothing is created: a file is opened and removed in ``path`` or in its nearest existing
    parent, so a run that then fails on other input leaves no empty workdir behind.
    """
    path = Path(path)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        if not existing.is_dir():
            raise NotADirectoryError(20, "Not a directory", str(existing))
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise BadInput(f"cannot write to the {what} {path}: {reason} ({existing})") from None
    return path
