"""The benchmark's measuring parts: ABBA interleaving, paired ratios, the CPU peak-memory reading, the fairness of
the batched-vs-sequential comparison, and the table/command surface (the full run is `scvc bench`)."""

from __future__ import annotations

import pytest
import torch

from scvc_lightning.benchmarks import bootstrap, common, step, table
from scvc_lightning.commands import bench


def test_interleaving_alternates_order_and_counts_rounds() -> None:
    calls: list[str] = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    times = common.interleaved_times(fns, num_rounds=4, num_warmup=1, device=torch.device("cpu"))
    assert calls == ["a", "b"] + ["a", "b", "b", "a", "b", "a", "a", "b"]  # warm-up, then AB BA BA AB
    assert [len(t) for t in times.values()] == [4, 4] and all(x > 0 for t in times.values() for x in t)


def test_paired_ratio_is_the_median_of_round_ratios() -> None:
    # drift doubles both arms from round to round, the ratio within a round stays 1.5; one disturbed round
    # (ratio 15) does not move the median of three.
    assert common.paired_ratio([3.0, 6.0, 120.0], [2.0, 4.0, 8.0]) == pytest.approx(1.5)


def test_profiled_peak_sees_a_known_allocation() -> None:
    num_bytes = 64 * 2 ** 20

    def run() -> None:
        x = torch.empty(num_bytes, dtype=torch.uint8)
        x.fill_(1)
        del x
        y = torch.empty(num_bytes // 4, dtype=torch.uint8)  # smaller, after the free: the peak stays at 64 MiB
        y.fill_(1)

    peak = step.profiled_peak(run)
    assert num_bytes <= peak < num_bytes + 2 ** 20


def test_batched_and_sequential_branch_passes_compute_the_same_gradients() -> None:
    """The timed comparison is fair only if both variants do the same work: equal gradients (float tolerance)."""
    inputs = step._branch_inputs(torch.device("cpu"), batch_size=2)
    module = inputs[0]
    grads = []
    for batched in (True, False):
        step.make_branch_pass(*inputs, batched=batched)()
        grads.append({n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4, atol=1e-6, msg=name)


def test_train_step_is_seeded_like_the_module() -> None:
    """Two fresh modules with the same lambda give the same loss sequence (seeded noise per step index)."""
    batch = step.synthetic_batch(batch_size=2)
    losses = [[step.make_train_step(*step.build_module(2.0, torch.device("cpu")), batch)() for _ in range(1)]
              for _ in range(2)]
    assert losses[0] == losses[1]


def test_table_rows_and_bad_skip(capsys) -> None:
    rows = bootstrap.bench_bootstrap(repeats=1) + [common.not_measured("render", "no OpenGL")]
    text = table.markdown(rows, {"cpu": "2 cores"}, "scvc bench --quick", "Note: shared.")
    assert "| paired task bootstrap, 10,000 resamples x 1,599 tasks | " in text
    assert "| render | not measured: no OpenGL |" in text and "- cpu: 2 cores" in text and "Note: shared." in text
    with pytest.raises(SystemExit):
        bench.main(["--skip", "gpu"])
    assert ("--skip ['gpu']: choose from data, fit, render, eval, large, liberoplus, cosmos, cosmos2b"
            in capsys.readouterr().err)
    with pytest.raises(SystemExit):
        bench.main(["--only", "cosmos2b,gpu"])
    assert "--only ['gpu']: choose from step, data, fit" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--cosmos2b-batch", "0"])
    assert "--cosmos2b-batch 0: give a number of pairs >= 1" in capsys.readouterr().err


def test_three_arms_take_every_position_equally_often() -> None:
    calls: list[str] = []
    fns = {k: (lambda k=k: calls.append(k)) for k in "abc"}
    common.interleaved_times(fns, num_rounds=6, num_warmup=0, device=torch.device("cpu"))
    rounds = ["".join(calls[i:i + 3]) for i in range(0, 18, 3)]
    assert rounds == ["abc", "bca", "cab", "cba", "acb", "bac"]
    for position in range(3):
        assert sorted(r[position] for r in rounds) == ["a", "a", "b", "b", "c", "c"]


def test_cosmos_batched_and_sequential_branch_passes_compute_the_same_gradients(cosmos_extra) -> None:
    """The Cosmos rows compare equal work: the batched and the sequential passes give equal gradients."""
    from scvc_lightning.benchmarks import cosmos

    module, _ = cosmos.build_cosmos_module(2.0, torch.device("cpu"))
    batch = step.synthetic_batch(batch_size=2)
    grads = []
    for batched in (True, False):
        cosmos._branch_pass(module, batch, batched)()
        grads.append({n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4, atol=1e-6, msg=name)


def test_report_keeps_the_sections_after_the_marker(tmp_path) -> None:
    out = tmp_path / "benchmarks.md"
    table.write_report(out, "# Benchmarks\nfirst table\n")
    assert out.read_text() == "# Benchmarks\nfirst table\n"
    out.write_text(out.read_text() + f"\n{table.KEPT_MARKER}\n## Where the time goes\nprofile\n")
    table.write_report(out, "# Benchmarks\nsecond table\n")
    assert out.read_text() == f"# Benchmarks\nsecond table\n\n{table.KEPT_MARKER}\n## Where the time goes\nprofile\n"


def test_the_benchmarks_live_in_the_package_and_nothing_edits_sys_path() -> None:
    """One benchmarks home: no top-level ``benchmarks/`` to reach, and no module of src/ or tests/ edits sys.path."""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    assert not (repo / "benchmarks").exists()
    offenders = [str(p.relative_to(repo)) for root in ("src", "tests") for p in (repo / root).rglob("*.py")
                 if p != Path(__file__).resolve()
                 and any(f"sys.path.{verb}(" in p.read_text() for verb in ("insert", "append", "extend"))]
    assert offenders == []


def test_the_liberoplus_rows_run_official_camera_tasks() -> None:
    """The bench's LIBERO-Plus tasks are names of the packaged official classification (a typo is refused there)."""
    from scvc_lightning.benchmarks.liberoplus import TASKS
    from scvc_lightning.protocol.tasks import load_official_tasks, packaged_classification

    official = {task.name for task in load_official_tasks(packaged_classification()).tasks}
    assert len(TASKS) == 2 and set(TASKS) <= official


@pytest.mark.sim
def test_the_env_step_row_times_two_steps_that_end_in_one_state() -> None:
    from scvc_lightning.benchmarks.evaluation import bench_env_step

    (row,) = bench_env_step(quick=True)
    assert row.measured.endswith("ms / step") and row.reference.endswith("ms / step"), row
    assert float(row.ratio) > 0 and "both end in the same MuJoCo state" in row.note


GPU_COMMAND = "scvc bench --device cuda --only cosmos2b"


def test_device_cuda_without_a_gpu_is_refused_in_one_line(capsys, monkeypatch) -> None:
    """Before anything is measured: exit code 2 and one line naming the problem and what to do, from the command
    and from the `scvc` entry point."""
    from scvc_lightning import cli

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for run in (lambda: bench.main(["--device", "cuda", "--only", "cosmos2b"]),
                lambda: cli.main(["bench", "--device", "cuda"])):
        assert run() == 2
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1, err
        assert err.startswith("scvc bench: --device cuda, but torch sees no CUDA device")
        assert "run it on a machine with a GPU" in err and "--device cpu for the CPU rows" in err


def test_only_the_2b_rows_on_cpu_say_where_they_run(tmp_path, capsys) -> None:
    """`--only cosmos2b` keeps the 2B rows alone; on CPU they are one row naming the GPU command, in the table and
    in the JSON."""
    import json

    out, rows_json = tmp_path / "table.md", tmp_path / "rows.json"
    assert bench.main(["--device", "cpu", "--only", "cosmos2b", "--out", str(out), "--json", str(rows_json)]) == 0
    data = json.loads(rows_json.read_text())
    assert data["command"] == f"scvc bench --device cpu --only cosmos2b --out {out} --json {rows_json}"
    (row,) = data["rows"]
    assert row["figure"] == "Cosmos-Predict2-2B rows" and row["measured"].startswith("not measured: no CUDA device")
    assert GPU_COMMAND in row["measured"] and f"| Cosmos-Predict2-2B rows | {row['measured']} |" in out.read_text()
    assert data["facts"]["device"] == "CPU only" and "| figure | measured |" in capsys.readouterr().out


def test_the_gpu_check_script_stops_at_once_without_a_gpu(tmp_path, repo_root) -> None:
    """scripts/gpu_check.sh runs the documented command; with no CUDA device visible it ends with the one-line
    refusal and exit code 2, writing no table."""
    import os
    import stat
    import subprocess
    import sys

    script = repo_root / "scripts" / "gpu_check.sh"
    assert script.stat().st_mode & stat.S_IXUSR and GPU_COMMAND in script.read_text()
    shim = tmp_path / "bin" / "scvc"  # this checkout's scvc, whatever the installed entry point points at
    shim.parent.mkdir()
    shim.write_text(f"#!/bin/sh\nexec {sys.executable} -m scvc_lightning.cli \"$@\"\n")
    shim.chmod(0o755)
    env = {**os.environ, "PATH": f"{shim.parent}{os.pathsep}{os.environ['PATH']}", "CUDA_VISIBLE_DEVICES": "",
           "PYTHONPATH": os.pathsep.join([str(repo_root / "src"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(["bash", str(script), str(tmp_path / "out")], capture_output=True, text=True, env=env,
                          cwd=repo_root, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("scvc bench: --device cuda, but torch sees no CUDA device")
    assert not (tmp_path / "out" / "cosmos2b.md").exists()


@pytest.mark.parametrize("doc", ["docs/cosmos.md", "docs/benchmarks.md"])
def test_the_docs_give_the_gpu_command_and_say_it_has_not_run(doc, repo_root) -> None:
    text = (repo_root / doc).read_text()
    assert "scripts/gpu_check.sh" in text and GPU_COMMAND in text and "not run" in text
