"""The difference against the training step (report/experiment.py: budget_series and budget.png)."""

from __future__ import annotations

from types import SimpleNamespace

from scvc_lightning.report.experiment import budget_series, figures


def interval(delta: float) -> dict[str, float]:
    return {"delta": delta, "low": delta - 5.0, "high": delta + 4.0}


def results() -> dict:
    def rows(deltas: dict[str, float]) -> dict:
        return {bucket: {"hierarchical": interval(sum(deltas.values()) / len(deltas)),
                         "cell_only": interval(sum(deltas.values()) / len(deltas)),
                         "per_step": {step: interval(d) for step, d in deltas.items()}}
                for bucket in ("nominal", "c2_azimuth/extrap")}

    return {"variants": {"paper_lr": {"0.1": {"rows": rows({"10000": -1.0, "5000": -3.0})},
                                      "2.0": {"rows": rows({"1000": -9.0, "500": -6.0, "10000": -2.0})}}}}


def test_the_series_reads_each_checkpoint_in_step_order_with_its_own_interval():
    series = budget_series(results(), "c2_azimuth/extrap")
    assert [s["label"] for s in series] == ["paper_lr lambda 0.1", "paper_lr lambda 2.0"]
    assert series[0]["steps"] == [5000, 10000] and series[0]["delta"] == [-3.0, -1.0]
    assert series[1]["steps"] == [500, 1000, 10000]  # numerically, not as strings ("1000" < "500")
    assert series[1]["delta"] == [-6.0, -9.0, -2.0]
    assert series[1]["low"] == [-11.0, -14.0, -7.0] and series[1]["high"] == [-2.0, -5.0, 2.0]
    assert budget_series(results(), "c1_dolly/extrap") == []  # a bucket no suite evaluated: no line


def test_the_budget_figure_is_written_only_with_several_checkpoints(tmp_path):
    def config(checkpoints):
        return SimpleNamespace(endpoints=SimpleNamespace(primary=["c2_azimuth/extrap"]),
                               arms=SimpleNamespace(checkpoints=checkpoints))

    several = figures(config([5000, 10000]), results(), tmp_path)
    assert set(several) == {"dose_response", "endpoints", "budget"}
    assert (tmp_path / "budget.png").stat().st_size > 0
    (tmp_path / "budget.png").unlink()
    one = figures(config([10000]), results(), tmp_path)
    assert "budget" not in one and not (tmp_path / "budget.png").exists()
