"""The package's one base exception: every error the package raises on purpose derives from :class:`SCVCError`.

A command catches this one name, prints the message (which names the problem and the fix) and exits non-zero;
``SCVC_DEBUG=1`` shows the traceback as well. Each subclass keeps the builtin base it had (``ValueError``,
``RuntimeError``, ...), so ``except ValueError`` around a call keeps working.
"""

from __future__ import annotations


class SCVCError(Exception):
    """Base class of every exception the package raises on purpose; the message names the problem and the fix."""
