"""Where every job of an experiment lives: its name, which is its folder under the experiment's ``--out``.

One layout for the plan that names the jobs, the job bodies that find each other's directories, and the report
that reads the evaluations back:

==========================================================  ======================================================
``data/<name>``                                             a training data source (adopted or rendered shards)
``reference``                                               the reference the arms start from
``fit/<variant>/lambda<l>/seed<s>``                         an :class:`Arm`'s fit
``eval/<variant>/lambda<l>/seed<s>/step<N>/<suite>/part<i>``  part i of an :class:`Evaluation` (a job array)
``merge/<variant>/lambda<l>/seed<s>/step<N>/<suite>``       the parts joined (only with more than one part)
``report``                                                  the statistics
==========================================================  ======================================================

An evaluation's episodes live in one run directory, ``eval/.../step<N>/<suite>/run`` (its parts in the
sub-folders the evaluation driver names), whichever job wrote them; its *result job* is the one whose outputs name
that directory once it is whole: the merge, or the only part.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

REFERENCE = "reference"
REPORT = "report"


def data_job(name: str) -> str:
    """The job of data source ``name``."""
    return f"data/{name}"


@dataclass(frozen=True)
class Arm:
    """One training run of the grid: recipe ``variant`` at consistency weight ``lambda_cv`` under training ``seed``."""

    variant: str
    lambda_cv: float
    seed: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "lambda_cv", float(self.lambda_cv))
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def key(self) -> str:
        return f"{self.variant}/lambda{self.lambda_cv:g}/seed{self.seed}"

    @property
    def fit_job(self) -> str:
        return f"fit/{self.key}"

    def to_dict(self) -> dict[str, Any]:
        return {"variant": self.variant, "lambda_cv": self.lambda_cv, "seed": self.seed}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Arm":
        return cls(data["variant"], data["lambda_cv"], data["seed"])


@dataclass(frozen=True)
class Evaluation:
    """The evaluation of ``arm``'s step-``step`` checkpoint on ``suite``, run in ``num_parts`` parts."""

    arm: Arm
    step: int
    suite: str
    num_parts: int

    @property
    def _stem(self) -> str:
        return f"{self.arm.key}/step{self.step}/{self.suite}"

    def part_job(self, index: int) -> str:
        if not 0 <= index < self.num_parts:
            raise IndexError(f"part {index} of an evaluation in {self.num_parts} parts")
        return f"eval/{self._stem}/part{index}"

    @property
    def part_jobs(self) -> tuple[str, ...]:
        return tuple(self.part_job(i) for i in range(self.num_parts))

    @property
    def merge_job(self) -> str | None:
        """The job that joins the parts; None for an evaluation in one part (nothing to join)."""
        return f"merge/{self._stem}" if self.num_parts > 1 else None

    @property
    def result_job(self) -> str:
        """The job whose outputs name the whole evaluation's run directory."""
        return self.merge_job or self.part_job(0)

    def run_dir(self, out: str | Path) -> Path:
        """The run directory of the whole evaluation under the experiment's ``out``."""
        return Path(out) / "eval" / self._stem / "run"

    def to_dict(self) -> dict[str, Any]:
        return {"arm": self.arm.to_dict(), "step": self.step, "suite": self.suite, "num_parts": self.num_parts}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Evaluation":
        return cls(Arm.from_dict(data["arm"]), int(data["step"]), data["suite"], int(data["num_parts"]))


@dataclass(frozen=True)
class Layout:
    """Every job of one experiment: its ``data`` sources, its ``arms`` (the grid's, then the A/A controls), each
    evaluated at every step of ``checkpoints`` on every suite of ``suites`` in ``num_parts`` parts."""

    data: tuple[str, ...]
    arms: tuple[Arm, ...]
    checkpoints: tuple[int, ...]
    suites: tuple[str, ...]
    num_parts: int

    @classmethod
    def of(cls, config: Any) -> "Layout":
        """The layout of an :class:`~scvc_lightning.experiment.config.ExperimentConfig`."""
        grid = config.grid
        arms = [Arm(v, lam, s) for v, spec in grid.variants.items() for lam in spec.lambdas for s in grid.seeds]
        first = next(iter(grid.variants))
        arms += [Arm(first, 0.0, s) for s in grid.aa_seeds]
        return cls(tuple(config.data), tuple(arms), tuple(config.arms.checkpoints), tuple(config.eval.suites),
                   config.eval.parts)

    def evaluations(self, arm: Arm | None = None) -> list[Evaluation]:
        """Every evaluation (of ``arm`` only, when given), by arm, then step, then suite."""
        return [Evaluation(a, step, suite, self.num_parts) for a in ((arm,) if arm else self.arms)
                for step in self.checkpoints for suite in self.suites]

    def evaluation(self, arm: Arm, step: int, suite: str) -> Evaluation:
        return Evaluation(arm, step, suite, self.num_parts)

    def jobs(self) -> list[str]:
        """Every job's name, in the plan's order."""
        names = [data_job(d) for d in self.data] + [REFERENCE]
        for arm in self.arms:
            names.append(arm.fit_job)
            for ev in self.evaluations(arm):
                names += [*ev.part_jobs, *([ev.merge_job] if ev.merge_job else [])]
        return names + [REPORT]

    def suites_by_job(self) -> dict[str, str]:
        """The suite of every evaluation part and merge job."""
        return {name: ev.suite for ev in self.evaluations()
                for name in (*ev.part_jobs, *([ev.merge_job] if ev.merge_job else []))}
