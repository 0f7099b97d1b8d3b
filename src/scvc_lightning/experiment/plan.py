"""The plan: every job of an experiment, in dependency order, as data (:class:`scvc_lightning.jobs.Job`).

Names and directories come from the :class:`~scvc_lightning.experiment.layout.Layout`, a fit's settings from its
:class:`~scvc_lightning.experiment.fits.FitRecipe`, an evaluation's from its suite
(:mod:`~scvc_lightning.experiment.suites`). A job's settings are everything that decides its result, so a job
done with other settings is refused, never silently rerun (:mod:`scvc_lightning.jobs`).
"""

from __future__ import annotations

from scvc_lightning.experiment.config import AdoptedReference, ExperimentConfig
from scvc_lightning.experiment.fits import arm_recipe, reference_recipe
from scvc_lightning.experiment.layout import REFERENCE, REPORT, Layout, data_job
from scvc_lightning.experiment.suites import suite_settings
from scvc_lightning.jobs import Job
from scvc_lightning.runs import sha256_file


def plan(config: ExperimentConfig) -> list[Job]:
    """Every job of the experiment, in dependency order (the table of :mod:`~scvc_lightning.experiment.layout`)."""
    layout = Layout.of(config)
    jobs = [Job(data_job(name), source.kind, source.to_settings()) for name, source in config.data.items()]
    ref = config.reference
    if isinstance(ref, AdoptedReference):
        jobs.append(Job(REFERENCE, ref.kind, {"ckpt": str(ref.init), "sha256": sha256_file(ref.init)}))
    else:
        recipe = reference_recipe(config)
        jobs.append(Job(REFERENCE, "fit", recipe.to_settings(), needs=(recipe.data_job,),
                        cost=f"{recipe.steps} steps"))
    suites = {suite: suite_settings(config, suite) for suite in layout.suites}
    for arm in layout.arms:
        recipe = arm_recipe(config, arm)
        jobs.append(Job(arm.fit_job, "fit", recipe.to_settings(), needs=(recipe.data_job, REFERENCE),
                        cost=f"{recipe.steps} steps"))
        for ev in layout.evaluations(arm):
            identity = {"arm": arm.to_dict(), "step": ev.step, "suite": ev.suite, "eval": suites[ev.suite]}
            jobs += [Job(name, "eval", {**identity, "part": [i, ev.num_parts]}, needs=(arm.fit_job,), array="eval",
                         cost=f"part {i + 1} of {ev.num_parts}") for i, name in enumerate(ev.part_jobs)]
            if ev.merge_job:
                jobs.append(Job(ev.merge_job, "merge", {**identity, "parts": ev.num_parts},
                                needs=(arm.fit_job, *ev.part_jobs)))
    results = tuple(ev.result_job for ev in layout.evaluations())
    jobs.append(Job(REPORT, "report", {"experiment": config.to_dict()},
                    needs=(*(arm.fit_job for arm in layout.arms), *results)))
    return jobs
