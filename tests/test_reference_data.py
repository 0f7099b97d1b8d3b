"""The reference data shipped in this repository is what its README says it is, and equals the upstream copies.

The packaged task classification must decompress to the sha256 its README states; the repository copies must equal
the project's upstream reference data in ``../shared/data/liberoplus`` byte for byte when that folder sits beside
the repository (a plain clone has none: those comparisons skip and name the path they looked for).
"""

from __future__ import annotations

import hashlib
import re

import pytest
from liberoplus_data import (CAMERA_POSE_VECTORS, SHARED_LIBEROPLUS, TASK_CLASSIFICATION, classification_bytes,
                             write_classification_json)


def stated_sha256(readme) -> str:
    """The one sha256 a README states, in backticks."""
    hashes = re.findall(r"sha256\s+`([0-9a-f]{64})`", readme.read_text())
    assert len(hashes) == 1, f"{readme} should state exactly one sha256, found {hashes}"
    return hashes[0]


def test_packaged_classification_decompresses_to_the_hash_its_readme_states():
    stated = stated_sha256(TASK_CLASSIFICATION.parent / "README.md")
    assert hashlib.sha256(classification_bytes()).hexdigest() == stated


def test_camera_vectors_have_the_hash_their_readme_states():
    stated = stated_sha256(CAMERA_POSE_VECTORS.parent / "README.md")
    assert hashlib.sha256(CAMERA_POSE_VECTORS.read_bytes()).hexdigest() == stated


def test_the_decompressed_copy_keeps_upstream_name_and_bytes(tmp_path):
    path = write_classification_json(tmp_path)
    assert path.name == "task_classification.json" and path.read_bytes() == classification_bytes()


@pytest.mark.parametrize("name, ours", [
    ("task_classification.json", classification_bytes),
    ("camera_pose_vectors.csv", CAMERA_POSE_VECTORS.read_bytes),
])
def test_repository_copies_equal_the_upstream_reference_data(name, ours):
    upstream = SHARED_LIBEROPLUS / name
    if not upstream.is_file():
        pytest.skip(f"no upstream reference copy at {upstream} to compare with (a plain clone has none)")
    assert ours() == upstream.read_bytes(), f"the repository's copy of {name} differs from {upstream}"
