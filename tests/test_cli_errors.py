"""Bad input ends in one line, not a traceback: every error of the package (``SCVCError``) that reaches ``scvc``
prints ``scvc <verb>: <message>`` on stderr and exits 2; ``SCVC_DEBUG=1`` or ``scvc --debug`` adds the traceback."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import types
from pathlib import Path

import pytest
import torch
import yaml

from scvc_lightning import cli
from scvc_lightning.commands import DEBUG_ENV, error_message
from scvc_lightning.data.faults import CorruptSampleError
from scvc_lightning.data.shards import ShardError
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation.records import EpisodeRecord, append_record

REPO = Path(__file__).resolve().parents[1]
METHOD = REPO / "configs" / "method.yaml"


def scvc(args: list[str], cwd: Path, debug: bool = False) -> subprocess.CompletedProcess:
    """``scvc ARGS`` as a user runs it (``python -m scvc_lightning.cli``, this checkout's sources first)."""
    env = {k: v for k, v in os.environ.items() if k != DEBUG_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), *filter(None, [env.get("PYTHONPATH")])])
    if debug:
        env[DEBUG_ENV] = "1"
    return subprocess.run([sys.executable, "-m", "scvc_lightning.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def the_one_line(stderr: str, verb: str) -> str:
    """The error line: the last line of stderr, the only one that starts with ``scvc <verb>:``."""
    lines = stderr.strip().splitlines()
    assert lines, "nothing on stderr"
    ours = [line for line in lines if line.startswith(f"scvc {verb}: ")]
    assert ours == [lines[-1]], f"expected one closing `scvc {verb}:` line, got:\n{stderr[-3000:]}"
    return ours[0]


def fit_args(tmp_path: Path, shards: Path, num_workers: int, configs: tuple[Path, ...] = ()) -> list[str]:
    """``configs/method.yaml`` (then ``configs``) on ``shards``: logs and checkpoints into tmp_path, two steps, no
    sanity validation."""
    cfg = {"trainer": {
        "default_root_dir": str(tmp_path),
        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(tmp_path), "name": "run", "version": 0}}],
        "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                       "init_args": {"dirpath": str(tmp_path / "ckpt"), "save_last": True}}],
        "enable_progress_bar": False, "enable_model_summary": False,
    }}
    path = tmp_path / "override.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return ["--config", str(METHOD), *[a for c in configs for a in ("--config", str(c))], "--config", str(path),
            "--trainer.max_steps", "2",
            "--trainer.limit_val_batches", "1", "--trainer.num_sanity_val_steps", "0",
            "--data.num_workers", str(num_workers), "--data.batch_size", "4", "--data.shards", str(shards)]


# ----------------------------------------------------------------------------------------------------------------
# the contract, on a stand-in command


@pytest.fixture
def boom(monkeypatch):
    """A tool subcommand ``scvc boom`` whose main raises what the test puts in ``boom.raises``."""
    module = types.ModuleType("scvc_test_boom")
    module.raises = None

    def main(argv):
        raise module.raises

    module.main = main
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(cli.TOOL_SUBCOMMANDS, "boom", (module.__name__, "raises on purpose"))
    monkeypatch.setenv(DEBUG_ENV, "0")  # restored after the test, whatever `--debug` sets
    return module


def test_an_error_of_the_package_is_one_line_and_exit_2(boom, capsys):
    class Refused(SCVCError, ValueError):
        pass

    boom.raises = Refused("shards/index.json is missing; run `scvc render` first")
    assert cli.main(["boom"]) == 2
    captured = capsys.readouterr()
    assert captured.err == "scvc boom: shards/index.json is missing; run `scvc render` first\n"
    assert captured.out == ""


def test_a_multi_line_message_is_kept_without_a_traceback(boom, capsys):
    boom.raises = SCVCError("two tasks do not parse:\n  a: no camera\n  b: no camera")
    assert cli.main(["boom"]) == 2
    assert capsys.readouterr().err == "scvc boom: two tasks do not parse:\n  a: no camera\n  b: no camera\n"


@pytest.mark.parametrize("how", ["env", "flag"])
def test_the_debug_switch_shows_the_traceback_above_the_line(boom, capsys, monkeypatch, how):
    boom.raises = SCVCError("bad input")
    if how == "env":
        monkeypatch.setenv(DEBUG_ENV, "1")
    assert cli.main(["boom"] if how == "env" else ["--debug", "boom"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and "SCVCError: bad input" in err
    assert err.endswith("\nscvc boom: bad input\n")


def test_any_other_exception_is_a_bug_and_keeps_its_traceback(boom):
    boom.raises = KeyError("a bug")
    with pytest.raises(KeyError):
        cli.main(["boom"])


def test_a_report_subcommand_names_itself(monkeypatch, capsys):
    from scvc_lightning.commands import report

    def main(argv):
        raise SCVCError("no such run")

    module = types.ModuleType("scvc_test_report_boom")
    module.main = main
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(report.SUBCOMMANDS, "boom", (module.__name__, ""))
    monkeypatch.setenv(DEBUG_ENV, "0")
    assert cli.main(["report", "boom"]) == 2
    assert capsys.readouterr().err == "scvc report boom: no such run\n"


class _Failing(torch.utils.data.IterableDataset):
    def __iter__(self):
        try:
            raise OSError("read failed")
        except OSError as exc:
            raise CorruptSampleError("shard a.tar, sample k: checksum mismatch.\nFix: regenerate it") from exc


def test_an_error_a_dataloader_worker_raised_reads_as_its_raiser_wrote_it():
    """torch re-raises a worker's exception as the same type, the worker's traceback (and its cause's) pasted
    into the message; the line shows the original message only."""
    loader = torch.utils.data.DataLoader(_Failing(), num_workers=1, batch_size=None)
    with pytest.raises(CorruptSampleError) as info:
        next(iter(loader))
    assert "DataLoader worker process 0" in str(info.value)  # what torch does (the case being handled)
    assert error_message(info.value) == "shard a.tar, sample k: checksum mismatch.\nFix: regenerate it"
    assert error_message(ShardError("  as written  ")) == "as written"
    assert error_message(SCVCError()) == "SCVCError"


# ----------------------------------------------------------------------------------------------------------------
# the cases of issue 25, as a user meets them


@pytest.mark.slow
def test_fit_with_a_missing_shard_directory(tmp_path):
    missing = tmp_path / "nonexistent"
    proc = scvc(["fit", "--config", str(METHOD), "--data.shards", str(missing)], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr + proc.stdout
    line = the_one_line(proc.stderr, "fit")
    assert f"shard directory {missing} does not exist" in line and "scvc render" in line


@pytest.mark.slow
def test_fit_with_a_missing_shard_directory_and_debug_shows_the_traceback(tmp_path):
    missing = tmp_path / "nonexistent"
    proc = scvc(["fit", "--config", str(METHOD), "--data.shards", str(missing)], cwd=tmp_path, debug=True)
    assert proc.returncode == 2
    assert "Traceback (most recent call last)" in proc.stderr and "ShardError" in proc.stderr
    assert f"shard directory {missing} does not exist" in the_one_line(proc.stderr, "fit")


def corrupt_every_train_shard(shards: Path) -> list[str]:
    """Flip one payload byte of one sample's actions in every training shard (sizes unchanged, so the cheap
    set-up check passes and the damage is found when the sample is read). Every shard, so that the first batch
    meets one whatever order the shards are read in. Returns the damaged shards' names."""
    index = json.loads((shards / "index.json").read_text())
    damaged = []
    for entry in index["shards"]:
        if entry["split"] != "train":
            continue
        path = shards / entry["name"]
        with tarfile.open(path) as tar:
            member = next(m for m in tar.getmembers() if m.name.endswith(".actions.npy"))
        data = bytearray(path.read_bytes())
        data[member.offset_data + member.size - 2] ^= 0x01
        path.write_bytes(bytes(data))
        damaged.append(entry["name"])
    return damaged


@pytest.mark.slow
@pytest.mark.parametrize("num_workers", [0, 1])
def test_fit_on_a_corrupted_shard(tmp_path, num_workers):
    """In the main process (0 workers) and in a DataLoader worker (1), whose error torch re-raises here."""
    shards = tmp_path / "shards"
    shutil.copytree(REPO / "shards", shards)
    damaged = corrupt_every_train_shard(shards)
    proc = scvc(["fit", *fit_args(tmp_path, shards, num_workers)], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr + proc.stdout and "DataLoader worker" not in proc.stderr
    line = the_one_line(proc.stderr, "fit")
    assert "checksum mismatch" in line and "on_corrupt='skip'" in line
    assert any(name in line for name in damaged)


def truncated_reference(tmp_path: Path) -> Path:
    ckpt = tmp_path / "truncated.ckpt"
    ckpt.write_bytes((REPO / "checkpoints" / "lift_reference.ckpt").read_bytes()[:3_000_000])
    return ckpt


def test_eval_of_a_truncated_checkpoint(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(DEBUG_ENV, raising=False)
    ckpt = truncated_reference(tmp_path)
    code = cli.main(["eval", "--config", str(REPO / "configs" / "lift" / "eval_nominal.yaml"), "--ckpt", str(ckpt),
                     "--out", str(tmp_path / "eval")])
    assert code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = the_one_line(err, "eval")
    assert f"{ckpt} is not a checkpoint torch can read" in line and "scvc fit" in line


def test_eval_of_a_truncated_checkpoint_with_debug(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(DEBUG_ENV, "1")
    ckpt = truncated_reference(tmp_path)
    assert cli.main(["eval", "--config", str(REPO / "configs" / "lift" / "eval_nominal.yaml"), "--ckpt", str(ckpt),
                     "--out", str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "CheckpointFitError" in err
    assert f"{ckpt} is not a checkpoint torch can read" in the_one_line(err, "eval")


# ----------------------------------------------------------------------------------------------------------------
# scvc report curve reads a checkpoint's step without unpickling it


class _RunsCode:
    """Unpickling this opens (creates) ``path``: what any code a checkpoint carries could do."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return open, (str(self.path), "w")


def _eval_dir_of(tmp_path: Path, ckpt: Path) -> Path:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "eval_config.json").write_text(json.dumps({"config": {}, "ckpt": {"path": str(ckpt), "sha256": "x"}}))
    append_record(out / "episodes.jsonl", EpisodeRecord(task_id="Lift_nominal", env_task="Lift",
                                                        camera=[0, 0, 100, 0, 0], bucket="nominal", trial=0, seed=0,
                                                        success=True, steps=40))
    return out


def test_report_curve_refuses_a_checkpoint_that_carries_code(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(DEBUG_ENV, raising=False)
    marker = tmp_path / "the_checkpoint_ran_code"
    ckpt = tmp_path / "step=5.ckpt"
    torch.save({"global_step": 5, "extra": _RunsCode(marker)}, ckpt)
    out = _eval_dir_of(tmp_path, ckpt)
    assert cli.main(["report", "curve", str(out), "--out", str(tmp_path / "c.png")]) == 2
    line = the_one_line(capsys.readouterr().err, "report curve")
    assert str(ckpt) in line and "weights_only=True" in line
    assert not marker.exists()


def test_report_curve_reads_the_step_of_the_shipped_and_of_a_fresh_lightning_checkpoint(tmp_path, capsys):
    from scvc_lightning.report.curve import checkpoint_step

    provenance = json.loads((REPO / "checkpoints" / "lift_reference.json").read_text())
    assert checkpoint_step(REPO / "checkpoints" / "lift_reference.ckpt") == provenance["source"]["global_step"] == 7000
    tiny = {"model": {"denoiser": {"class_path": "scvc_lightning.denoisers.ReferenceDenoiser", "init_args": {
        "num_frames": 7, "frame_channels": 192, "frame_height": 8, "frame_width": 8, "patch_size": 4, "dim": 16,
        "depth": 1, "num_heads": 2}}}}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(tiny))
    assert cli.main(["fit", *fit_args(tmp_path, REPO / "shards", 0, (tmp_path / "tiny.yaml",)),
                     "--trainer.max_steps", "1"]) == 0
    last = tmp_path / "ckpt" / "last.ckpt"
    assert capsys.readouterr().out.strip().splitlines()[-2:] == [
        f"fit run directory: {tmp_path / 'run' / 'version_0'}", f"last checkpoint: {last}"]
    assert checkpoint_step(last) == 1


@pytest.mark.parametrize("given, expected", [([], True), (["--weights_only", "false"], False)])
def test_fit_reads_its_ckpt_path_with_weights_only_unless_told_otherwise(tmp_path, monkeypatch, given, expected):
    """Lightning passes ``weights_only=None`` on to ``torch.load``, which torch < 2.6 takes as ``False``."""
    import lightning.pytorch as pl

    seen = {}

    def fit(self, model, train_dataloaders=None, val_dataloaders=None, datamodule=None, ckpt_path=None,
            weights_only=None):
        seen["weights_only"] = weights_only

    monkeypatch.setattr(pl.Trainer, "fit", fit)
    cli.lightning_cli(["fit", *fit_args(tmp_path, REPO / "shards", 0), *given])
    assert seen == {"weights_only": expected}
