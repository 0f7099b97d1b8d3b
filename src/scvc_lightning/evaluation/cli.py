"""Re-export for ``scvc_lightning.bench``, which imports the evaluation from here; the library is
:mod:`scvc_lightning.evaluation.bucketed` and the command :mod:`scvc_lightning.commands.eval`."""

from scvc_lightning.evaluation.bucketed import EvalConfig, EvalConfigError, evaluate  # noqa: F401
