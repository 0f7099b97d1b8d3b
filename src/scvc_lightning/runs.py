"""Run bookkeeping shared by render, eval and the experiment: durable files, hashes, provenance, settings checks.

A run directory is resumable only if what it holds can be trusted after a crash and belongs to one set of settings:

- :func:`write_atomic` puts a whole file in place or leaves the old one (temp file in the same directory, fsync,
  rename, fsync of the directory), so a killed writer never leaves half a file under the final name.
- :func:`check_settings` stores the settings a directory was started with and refuses a later call with other
  ones, naming the first setting that changed (:func:`first_difference`), instead of mixing two runs in one place.
- :func:`sha256_file`, :func:`git_commit` and :func:`machine_facts` record what a result was computed from.
"""

from __future__ import annotations

import hashlib
import json
import operator
import os
import platform
import subprocess
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes | str, *, overwrite: bool = True) -> None:
    """Write ``data`` to ``path`` durably and atomically; creates the parent directory if needed.

    The bytes go to a unique temporary name in the same directory, are flushed and fsynced, then renamed over
    ``path`` (``overwrite=True``) or hard-linked to it, which raises :class:`FileExistsError` if ``path`` exists,
    even against a concurrent writer of the same name (``overwrite=False``). The directory is fsynced last, so the
    new name survives a power cut. A ``str`` is written as UTF-8.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
        _fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: str | Path, data: Any) -> None:
    """:func:`write_atomic` of ``data`` as indented JSON with sorted keys and a final newline."""
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class GitCommit:
    """``HEAD`` of a checkout; ``dirty`` when it has uncommitted or untracked files."""

    sha: str
    dirty: bool

    def __str__(self) -> str:
        return self.sha + ("-dirty" if self.dirty else "")


def git_commit(where: str | Path) -> GitCommit | None:
    """The commit of the git checkout holding ``where``; None outside a checkout (or without git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain"], cwd=where,
                                capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return GitCommit(head.stdout.strip(), bool(status.stdout.strip()))


def machine_facts() -> dict[str, Any]:
    """Where a number was measured: ``platform``, ``python``, ``torch``, ``cpu_count``, ``cuda`` (bool) and
    ``device`` (the first GPU's name, or ``"CPU only"``)."""
    import torch

    cuda = torch.cuda.is_available()
    return {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu_count": os.cpu_count(), "cuda": cuda,
            "device": torch.cuda.get_device_name(0) if cuda else "CPU only"}


def canonical(data: Any) -> Any:
    """``data`` as it reads back from JSON (tuples become lists, keys strings), so stored and current compare."""
    return json.loads(json.dumps(data, sort_keys=True))


def first_difference(stored: Any, current: Any, where: str = "") -> str | None:
    """``"a.b: old -> new"`` for the first (sorted) nested key whose value differs; None when they are equal."""
    if stored == current:
        return None
    if isinstance(stored, dict) and isinstance(current, dict):
        for key in sorted(set(stored) | set(current)):
            if stored.get(key) != current.get(key):
                return first_difference(stored.get(key), current.get(key), f"{where}.{key}" if where else key)
    return f"{where or '<all>'}: {stored!r} -> {current!r}"


def changed_keys(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """The sorted top-level keys whose values differ between two settings mappings."""
    return sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))


def check_settings(path: str | Path, current: Any, refuse: Callable[[Any], Exception],
                   same: Callable[[Any, Any], bool] = operator.eq) -> bool:
    """Refuse to resume a run whose stored settings differ from ``current``; record them on the first call.

    If ``path`` holds JSON that is not ``same`` as ``canonical(current)`` (equal, unless the caller says which
    parts decide), raises ``refuse(stored)``: the caller's error, whose message names the changed setting (e.g.
    with :func:`first_difference`). If ``path`` does not exist, writes ``current`` there with
    :func:`write_json_atomic`. Returns True when the settings were already stored, False when this call stored them.
    """
    path = Path(path)
    current = canonical(current)
    if path.is_file():
        stored = json.loads(path.read_text())
        if not same(stored, current):
            raise refuse(stored)
        return True
    write_json_atomic(path, current)
    return False
