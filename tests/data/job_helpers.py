"""Job bodies for the executor tests: importable by the processes submitit starts (the tests put this folder on
their PYTHONPATH)."""

from __future__ import annotations

import os
import time

from scvc_lightning.jobs import Job, run_job


def _sleep(job: Job, directory, inputs) -> dict:
    start = time.time()
    time.sleep(float(job.settings["seconds"]))
    if job.settings.get("fail"):
        raise RuntimeError("told to fail")
    return {"start": start, "end": time.time(), "pid": os.getpid()}


def run_sleep_job(job_dict: dict, out: str) -> dict:
    return run_job(Job.from_dict(job_dict), out, _sleep)
