"""The ``scvc`` tools' commands: argparse, printing and exit codes over the library modules that do the work.

A command that meets an error of the package (:class:`scvc_lightning.errors.SCVCError`, or a builtin error it
expects, such as a missing file) ends with :func:`fail`: one line ``scvc <verb>: <message>`` on stderr and a
non-zero exit code, :data:`EXIT_BAD_INPUT` unless the command's own convention says otherwise. ``SCVC_DEBUG=1`` (or
``scvc --debug <verb> ...``) prints the traceback above that line.
"""

from __future__ import annotations

import os
import re
import sys
import traceback

EXIT_BAD_INPUT = 2  # every command's code for input it cannot use
DEBUG_ENV = "SCVC_DEBUG"

# torch re-raises a DataLoader worker's exception as the same type, its message replaced by
# "Caught <Type> in DataLoader worker process N.\nOriginal Traceback (most recent call last):\n..." (torch._utils)
_REPLAYED = re.compile(r"Caught \w+ in .*?\.\nOriginal Traceback \(most recent call last\):\n", re.DOTALL)
_TRACEBACK_HEADER = "Traceback (most recent call last):"


def debug_requested() -> bool:
    """Whether ``SCVC_DEBUG`` asks for tracebacks (set and not ``0``)."""
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def error_message(err: BaseException) -> str:
    """The message of ``err`` as its raiser wrote it: for an exception that a DataLoader worker raised and torch
    re-raised in the main process, the original message, without the worker's traceback that torch prepends."""
    text = str(err)
    if _REPLAYED.match(text):
        cls = type(err)
        name = cls.__qualname__
        if cls.__module__ not in ("builtins", "__main__"):  # as traceback names the type on its last line
            name = f"{cls.__module__}.{name}"
        last = text.rfind(_TRACEBACK_HEADER)  # the last exception of a chain is the one re-raised
        start = text.find(f"\n{name}: ", last)
        if start >= 0:
            text = text[start + len(name) + 3:]
    return text.strip() or type(err).__name__


def fail(prog: str, err: BaseException, code: int = EXIT_BAD_INPUT) -> int:
    """Print ``prog: message`` on stderr (the traceback above it when :func:`debug_requested`); returns ``code``."""
    if debug_requested():
        traceback.print_exception(err, file=sys.stderr)
    print(f"{prog}: {error_message(err)}", file=sys.stderr)
    return code
