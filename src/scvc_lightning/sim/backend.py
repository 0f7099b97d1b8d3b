"""The offscreen OpenGL backend MuJoCo renders with, behind one check that fails with one clear error.

robosuite reads ``MUJOCO_GL`` once, when :mod:`robosuite.utils.binding_utils` is first imported, and falls back to
GLFW (which needs a display) when it is unset. Headless machines need ``egl`` (GPU or Mesa llvmpipe on CPU) or
``osmesa``; on Linux we therefore default an unset ``MUJOCO_GL`` to ``egl`` before robosuite is imported. A broken
backend otherwise surfaces as a deep PyOpenGL/EGL traceback (e.g. ``'NoneType' object has no attribute
'glGetError'``); :func:`import_robosuite` turns every such failure into a :class:`RenderBackendError`.
"""

from __future__ import annotations

import gc
import logging
import os
import platform
import sys
from types import ModuleType

from scvc_lightning.errors import SCVCError

_DEFAULT_LINUX_GL = "egl"
_PROBED = False


# robosuite's macros.py logs these three lines at import whenever no `macros_private.py` sits inside its installed
# package. The package relies on none of robosuite's private macros (it flips images once, in sim/render.py, and
# sets every env option it needs explicitly), so the advice does not apply; a user's own private file still loads.
_MACRO_ADVICE = ("No private macro file found!", "It is recommended to use a private macro file", "To setup, run:")


class _DropMacroAdvice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_MACRO_ADVICE)


_MACRO_FILTER = _DropMacroAdvice()


class RenderBackendError(SCVCError, RuntimeError):
    """MuJoCo offscreen rendering is unavailable; the message names ``MUJOCO_GL`` and the packages that fix it."""


def _backend_message(cause: BaseException) -> str:
    backend = os.environ.get("MUJOCO_GL", "<unset>")
    return (
        f"MuJoCo offscreen rendering failed with MUJOCO_GL={backend!r}: {type(cause).__name__}: {cause}\n"
        "Fix: set MUJOCO_GL=egl (GPU, or Mesa llvmpipe on CPU; needs the Debian package libegl1, plus "
        "libgl1-mesa-dri for llvmpipe) or MUJOCO_GL=osmesa (software; needs libosmesa6), e.g.\n"
        "    sudo apt-get install libegl1 libgl1-mesa-dri   # then: export MUJOCO_GL=egl\n"
        "    sudo apt-get install libosmesa6                # then: export MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa"
    )


def ensure_gl_default() -> None:
    """Default ``MUJOCO_GL`` to ``egl`` on Linux when unset (must run before robosuite is imported).

    Job runners hide the GPUs of a CPU job with an empty ``CUDA_VISIBLE_DEVICES`` (submitit's local executor,
    Slurm without ``--gpus``); robosuite's EGL context then parses ``""`` as a device id and fails. There,
    ``MUJOCO_EGL_DEVICE_ID`` (unless set) names EGL device 0, which on a machine without GPUs is Mesa's software
    device, the one EGL takes without either variable."""
    if platform.system() == "Linux" and not os.environ.get("MUJOCO_GL"):
        os.environ["MUJOCO_GL"] = _DEFAULT_LINUX_GL
    if (os.environ.get("MUJOCO_GL") == "egl" and os.environ.get("CUDA_VISIBLE_DEVICES") == ""
            and not os.environ.get("MUJOCO_EGL_DEVICE_ID")):
        os.environ["MUJOCO_EGL_DEVICE_ID"] = "0"


def import_robosuite(probe: bool = True) -> ModuleType:
    """Import robosuite with a working GL backend, or raise :class:`RenderBackendError`.

    ``probe`` also creates and frees one tiny offscreen GL context (once per process), so a backend that imports
    but cannot create a context fails here rather than deep inside env construction.
    """
    global _PROBED
    ensure_gl_default()
    logging.getLogger("robosuite_logs").addFilter(_MACRO_FILTER)  # before the import that logs (see _MACRO_ADVICE)
    try:
        import robosuite
        from robosuite.utils.binding_utils import GLContext
    except Exception as exc:  # PyOpenGL / EGL / OSMesa failures surface as assorted exception types
        raise RenderBackendError(_backend_message(exc)) from None
    if probe and not _PROBED:
        try:
            context = GLContext(max_width=8, max_height=8)
            context.make_current()
            context.free()
        except Exception as exc:
            message = _backend_message(exc)
            _discard_failed_context(exc)
            raise RenderBackendError(message) from None
        _PROBED = True
    return robosuite


def _discard_failed_context(exc: BaseException) -> None:
    """Collect a GL context whose constructor failed, now and quietly.

    MuJoCo's OSMesa/EGL context classes free themselves in ``__del__``, which raises AttributeError on an object
    whose ``__init__`` failed before setting its handles; Python reports that as an "Exception ignored in"
    traceback at whatever moment the half-built object is collected (often at exit, after our one clear error).
    The object lives on in the exception's traceback frames, so drop those and collect while ignoring exactly
    that report."""
    previous = sys.unraisablehook

    def hook(unraisable):
        obj = getattr(unraisable, "object", None)
        if isinstance(unraisable.exc_value, AttributeError) and "GLContext" in getattr(obj, "__qualname__", ""):
            return
        previous(unraisable)

    sys.unraisablehook = hook
    try:
        exc.__traceback__ = None
        exc.__context__ = None
        del exc
        gc.collect()
    finally:
        sys.unraisablehook = previous
