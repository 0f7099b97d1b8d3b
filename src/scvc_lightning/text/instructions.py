"""The instructions to embed: from a text file (one per line) or from every sample's ``language`` in pair shards."""

from __future__ import annotations

import json
from pathlib import Path

from scvc_lightning.errors import SCVCError


class InstructionSourceError(SCVCError, ValueError):
    """No instruction could be read from the file or the shards named; the message says why."""


def read_instruction_file(path: str | Path) -> list[str]:
    """One instruction per line, surrounding whitespace stripped, blank lines skipped, in file order."""
    path = Path(path)
    if not path.is_file():
        raise InstructionSourceError(f"instruction file {path} does not exist; write one instruction per line")
    lines = [line.strip() for line in path.read_text(encoding="utf-8").splitlines()]
    instructions = [line for line in lines if line]
    if not instructions:
        raise InstructionSourceError(f"instruction file {path} has no instruction; write one per line")
    return instructions


def instructions_from_shards(shard_dir: str | Path) -> list[str]:
    """The distinct ``language`` of every sample in the shards of ``shard_dir`` (its ``index.json``), sorted."""
    from scvc_lightning.data.shards import load_index, tar_members

    index = load_index(Path(shard_dir))
    found: set[str] = set()
    for entry in index.entries():
        for name, data in tar_members(index.path(entry)):
            if name.endswith(".meta.json"):
                language = json.loads(data).get("language")
                if isinstance(language, str) and language.strip():
                    found.add(language)
    if not found:
        raise InstructionSourceError(f"no sample in the shards of {shard_dir} has a language instruction "
                                     "(meta.json 'language'); render the shards with their task instructions")
    return sorted(found)
