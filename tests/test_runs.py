"""Run bookkeeping: atomic writes, file hashes, provenance, the settings check."""

from __future__ import annotations

import json
import subprocess

import pytest

from scvc_lightning.runs import (GitCommit, changed_keys, check_settings, first_difference, git_commit,
                                 machine_facts, sha256_file, write_atomic, write_json_atomic)


def test_write_atomic_replaces_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    write_atomic(path, "old")
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new"
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.txt"]


def test_write_atomic_without_overwrite_refuses_an_existing_file(tmp_path):
    path = tmp_path / "a.txt"
    write_atomic(path, "first", overwrite=False)
    with pytest.raises(FileExistsError):
        write_atomic(path, "second", overwrite=False)
    assert path.read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_write_json_atomic_format(tmp_path):
    write_json_atomic(tmp_path / "s.json", {"b": 1, "a": [1, 2]})
    assert (tmp_path / "s.json").read_text() == '{\n "a": [\n  1,\n  2\n ],\n "b": 1\n}\n'


def test_sha256_file_matches_the_published_digest(tmp_path):
    (tmp_path / "abc").write_bytes(b"abc")  # FIPS 180-2, appendix B.1
    assert sha256_file(tmp_path / "abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_git_commit_outside_and_inside_a_checkout(tmp_path):
    assert git_commit(tmp_path) is None
    try:
        subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.email=a@b", "-c", "user.name=a", "commit", "-q",
                        "--allow-empty", "-m", "x"], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("git is not usable here")
    clean = git_commit(tmp_path)
    assert isinstance(clean, GitCommit) and len(clean.sha) == 40 and not clean.dirty and str(clean) == clean.sha
    (tmp_path / "new.txt").write_text("untracked")
    dirty = git_commit(tmp_path)
    assert dirty.dirty and str(dirty) == clean.sha + "-dirty"


def test_machine_facts_keys():
    facts = machine_facts()
    assert set(facts) == {"platform", "python", "torch", "cpu_count", "cuda", "device"}
    assert isinstance(facts["cuda"], bool)


def test_first_difference_names_the_nested_key():
    assert first_difference({"a": 1, "b": {"c": 2, "d": 3}}, {"a": 1, "b": {"c": 2, "d": 4}}) == "b.d: 3 -> 4"
    assert first_difference({"a": 1}, {"a": 1, "z": 0}) == "z: None -> 0"
    assert first_difference([1], [2]) == "<all>: [1] -> [2]"
    assert first_difference({"a": (1, 2)}, {"a": (1, 2)}) is None
    assert changed_keys({"a": 1, "b": 2, "c": 3}, {"a": 1, "b": 0, "d": 3}) == ["b", "c", "d"]


def test_check_settings_stores_then_accepts_then_refuses(tmp_path):
    path = tmp_path / "run" / "settings.json"

    def refuse(stored):
        return ValueError(f"changed ({first_difference(stored, {'seed': 1, 'steps': [3]})})")

    assert check_settings(path, {"seed": 0, "steps": (3,)}, refuse) is False
    assert json.loads(path.read_text()) == {"seed": 0, "steps": [3]}
    assert check_settings(path, {"seed": 0, "steps": [3]}, refuse) is True  # tuples compare as their JSON
    with pytest.raises(ValueError, match=r"changed \(seed: 0 -> 1\)"):
        check_settings(path, {"seed": 1, "steps": [3]}, refuse)
    assert check_settings(path, {"seed": 5, "steps": [3]}, refuse, same=lambda s, c: s["steps"] == c["steps"])
    assert json.loads(path.read_text()) == {"seed": 0, "steps": [3]}  # a check never rewrites stored settings
