"""Every command of the README's bash blocks, run verbatim through the installed ``scvc`` entry point.

The commands run in README order, in one scratch copy of the repository (so a command may use what an earlier
one wrote, as a reader following the README would), each in a subprocess with the README's own environment
assignments. Only two things are added: a small step, episode or shard limit where a command would run long
(:data:`LIMITS`, appended after the command's own arguments), and nothing else. Set-up steps (``pip install``,
``apt-get``) are left to ``.ci/run``, which performs exactly them, and the test command itself is checked against
``.ci/run`` by ``tests/test_readme.py``. A README command that fails, or one of a kind this file does not know,
fails the suite.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

SETUP_PREFIXES = ("pip install", "sudo apt-get", "apt-get")  # performed by .ci/run before the suite
TEST_COMMAND = "python -m pytest"  # the suite itself (tests/test_readme.py pins it to .ci/run)

# `scvc <subcommand>` (longest prefix wins) -> the arguments appended to keep it short. Only limits.
LIMITS: dict[str, list[str]] = {
    "scvc fit": ["--trainer.max_steps", "2", "--trainer.limit_val_batches", "1", "--trainer.val_check_interval",
                 "2", "--data.num_workers", "0"],
    "scvc validate": ["--trainer.limit_val_batches", "1", "--data.num_workers", "0"],
    "scvc test": ["--trainer.limit_test_batches", "1", "--data.num_workers", "0"],
    "scvc eval": ["--trials", "2", "--tuples-per-bucket", "1"],
    "scvc render": ["--max-shards", "1"],
    "scvc experiment run": [],  # the smoke config is already a few minutes of every stage
}
COPY_IGNORE = shutil.ignore_patterns(".git", "runs", "data", "evals", "outputs", "__pycache__", ".pytest_cache",
                                     "*.egg-info", "wandb", "lightning_logs")


@dataclass(frozen=True)
class ReadmeCommand:
    line: int  # line number in README.md
    text: str  # the command as written (continuations joined)

    @property
    def id(self) -> str:
        return f"L{self.line}:{self.text[:60]}"


def readme_commands(text: str) -> list[ReadmeCommand]:
    """The commands of every ```bash block: one per line (backslash continuations joined, comments dropped)."""
    commands: list[ReadmeCommand] = []
    lines = text.splitlines()
    in_block = False
    pending, start = "", 0
    for number, line in enumerate(lines, start=1):
        if line.strip().startswith("```"):
            in_block = line.strip() == "```bash" if not in_block else False
            continue
        if not in_block:
            continue
        if not pending:
            start = number
        stripped = line.rstrip()
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = (pending + stripped).strip()
        pending = ""
        words = shlex.split(full, comments=True)
        if words:
            commands.append(ReadmeCommand(start, " ".join(shlex.quote(w) if _needs_quote(w) else w for w in words)))
    return commands


def _needs_quote(word: str) -> bool:
    return word not in ("&&", "||", "|", ";") and bool(re.search(r"[\s*?$`\"'<>|;&()]", word))


def segments(command: str) -> list[str]:
    """The parts of ``a && b`` that the test runs: set-up steps and the test command itself are left out."""
    parts = [p.strip() for p in command.split("&&")]
    return [p for p in parts if not _strip_env(p).startswith(SETUP_PREFIXES) and TEST_COMMAND not in p]


def _strip_env(part: str) -> str:
    """``A=1 B=2 scvc ...`` -> ``scvc ...``."""
    words = part.split()
    while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S*", words[0]):
        words = words[1:]
    return " ".join(words)


def limits_for(part: str) -> list[str]:
    bare = _strip_env(part)
    if not bare.startswith("scvc "):
        raise AssertionError(f"README command {part!r} is not an `scvc` command, a set-up step or the test command; "
                             "tests/test_readme_commands.py does not know how to run it")
    matches = [prefix for prefix in LIMITS if bare.startswith(prefix + " ") or bare == prefix]
    return LIMITS[max(matches, key=len)] if matches else []


COMMANDS = readme_commands(README.read_text())


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A copy of the repository as a reader has it after cloning (no runs, data or evals)."""
    root = tmp_path_factory.mktemp("readme") / "scvc_lightning"
    shutil.copytree(REPO, root, ignore=COPY_IGNORE, symlinks=True)
    return root


def _scvc_on_path() -> str:
    found = shutil.which("scvc")
    assert found is not None, "the `scvc` entry point is not installed: run the README's set-up (pip install -e .)"
    return found


@pytest.fixture(scope="module")
def results(workdir) -> dict[int, subprocess.CompletedProcess]:
    """Run every README command in order; a failed command's dependants still run (and fail on their own)."""
    scvc = Path(_scvc_on_path())
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONUNBUFFERED": "1",
           "PATH": f"{scvc.parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    env.pop("PYTEST_CURRENT_TEST", None)
    done: dict[int, subprocess.CompletedProcess] = {}
    for command in COMMANDS:
        for part in segments(command.text):
            script = part + "".join(" " + shlex.quote(a) for a in limits_for(part))
            start = time.perf_counter()
            proc = subprocess.run(["bash", "-c", script], cwd=workdir, env=env, capture_output=True, text=True,
                                  timeout=900)
            print(f"README line {command.line}: {time.perf_counter() - start:5.1f} s  {script}")
            done.setdefault(command.line, proc)
            if proc.returncode != 0:
                done[command.line] = proc
                break
            done[command.line] = proc
    return done


def test_the_readme_has_commands_and_each_is_known():
    assert len(COMMANDS) >= 10, [c.text for c in COMMANDS]
    for command in COMMANDS:
        for part in segments(command.text):
            limits_for(part)  # raises for a command kind this file cannot run


def test_the_parser_joins_continuations_and_drops_comments():
    text = "```bash\nscvc eval --config a.yaml \\\n    --out b   # a comment\nscvc protocol check shards/\n```\n"
    assert [c.text for c in readme_commands(text)] == ["scvc eval --config a.yaml --out b",
                                                      "scvc protocol check shards/"]
    assert segments("pip install torch==2.13.0 -e . && MUJOCO_GL=egl scvc fit --config x.yaml") == [
        "MUJOCO_GL=egl scvc fit --config x.yaml"]
    assert limits_for("MUJOCO_GL=egl scvc eval --config x") == LIMITS["scvc eval"]


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("command", COMMANDS, ids=[c.id for c in COMMANDS])
def test_readme_command_runs(command, results):
    if not segments(command.text):
        pytest.skip("set-up or test command only: run by .ci/run itself")
    proc = results[command.line]
    assert proc.returncode == 0, (f"README.md line {command.line}: `{command.text}` exited {proc.returncode}\n"
                                  f"--- stdout (end)\n{proc.stdout[-3000:]}\n--- stderr (end)\n{proc.stderr[-3000:]}")


@pytest.mark.slow
@pytest.mark.sim
def test_the_main_command_says_where_its_run_went(results, workdir):
    """The first fit of the README: one version folder for both loggers, and its last lines name it."""
    fit = next(c for c in COMMANDS if "scvc fit --config configs/method.yaml" in c.text)
    out = results[fit.line].stdout
    run_dir = re.search(r"^fit run directory: (\S+)$", out, flags=re.M)
    last = re.search(r"^last checkpoint: (\S+)$", out, flags=re.M)
    assert run_dir and last, out[-2000:]
    run = workdir / run_dir.group(1)
    assert (workdir / last.group(1)).is_file() and Path(last.group(1)).parent.parent == Path(run_dir.group(1))
    assert run.name == "version_0" and run.parent.name == "invariant-shared-matched-lambda2.0"
    # later README commands add versions under the same name (validate, bf16, resume); each keeps both loggers
    for version in run.parent.iterdir():
        assert list(version.glob("events.out.tfevents.*")) and (version / "hparams.yaml").is_file(), version
    for noise in ("LeafSpec", "IterableDataset", "litlogger", "args parameter", "Epoch 0/-", "macro file"):
        assert noise not in results[fit.line].stdout + results[fit.line].stderr, noise
