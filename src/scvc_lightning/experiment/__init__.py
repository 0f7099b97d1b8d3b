"""``scvc experiment plan|run``: the held-out viewpoint experiment as a grid of seeds x lambdas x recipes.

    scvc experiment plan configs/experiment/grid_lift.yaml [--out DIR]     # the jobs, their cost, what is done
    scvc experiment run configs/experiment/grid_lift.yaml --out DIR        # submit them (submitit), then the report

An experiment YAML (``configs/experiment/grid_lift.yaml`` documents every key) names training ``seeds`` (at least
3), recipe ``variants`` (overlays on one base fit config) with their ``lambdas`` (0 is each variant's control),
the checkpoints to evaluate, two evaluation suites (the nominal camera; the carve buckets), and the endpoints,
fixed before anything is evaluated. The package, from the bottom up:

=============  ===================================================================================================
``config``     the YAML's typed sections, each validated as it is read (:func:`parse_experiment`)
``layout``     every job's name and directory: an :class:`Arm`'s fit, its :class:`Evaluation` parts and merges
``fits``       :class:`FitRecipe`: everything that decides a fit, and the one place its ``scvc fit`` config is made
``suites``     the ``scvc eval`` settings of the ``nominal`` and ``buckets`` suites
``load``       :func:`load_experiment`: the sections, then the checks across them
``plan``       :func:`plan`: the jobs (:mod:`scvc_lightning.jobs`), in dependency order
``bodies``     what each kind of job does (adopt or render the data, adopt or fit the reference, fit, evaluate a
               part, merge, report), given a :class:`JobContext`
``run``        :func:`run_experiment`: the plan through :mod:`scvc_lightning.executor` (submitit)
=============  ===================================================================================================

Every job keeps the semantics of :mod:`scvc_lightning.jobs`: done jobs are skipped, a cut-off fit resumes from its
``last.ckpt`` and an evaluation part from its ``episodes.jsonl``, changed settings are refused by name. The
statistics are :mod:`scvc_lightning.report.experiment`'s, which is handed the config and the layout and imports
nothing of this package. Paths in an experiment YAML are relative to it.
"""

from scvc_lightning.experiment.bodies import BODIES, JobContext, run_body, run_job_entry
from scvc_lightning.experiment.config import (MIN_SEEDS, SUITES, AdoptedReference, ArmSettings, Endpoints,
                                              EvalSettings, ExecutorSettings, ExperimentConfig, ExperimentError,
                                              FittedReference, Grid, Interaction, RenderSource, ShardSource,
                                              StatsSettings, Variant, parse_experiment)
from scvc_lightning.experiment.fits import (SEED_KEYS, FitRecipe, arm_recipe, check_fits_differ_in_lambda_and_seed,
                                            reference_recipe)
from scvc_lightning.experiment.layout import REFERENCE, REPORT, Arm, Evaluation, Layout, data_job
from scvc_lightning.experiment.load import check_experiment, load_experiment
from scvc_lightning.experiment.plan import plan
from scvc_lightning.experiment.run import run_experiment
from scvc_lightning.experiment.suites import suite_settings

__all__ = [
    "BODIES", "MIN_SEEDS", "REFERENCE", "REPORT", "SEED_KEYS", "SUITES", "AdoptedReference", "Arm", "ArmSettings",
    "Endpoints", "EvalSettings", "Evaluation", "ExecutorSettings", "ExperimentConfig", "ExperimentError",
    "FitRecipe", "FittedReference", "Grid", "Interaction", "JobContext", "Layout", "RenderSource", "ShardSource",
    "StatsSettings", "Variant", "arm_recipe", "check_experiment", "check_fits_differ_in_lambda_and_seed", "data_job",
    "load_experiment", "parse_experiment", "plan", "reference_recipe", "run_body", "run_experiment", "run_job_entry",
    "suite_settings",
]
