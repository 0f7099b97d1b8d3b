"""The LIBERO-Plus reference data the tests read, all of it inside this repository (imported as `liberoplus_data`).

The task classification is the copy the package ships (gzip; ``load_official_tasks`` and every ``official_tasks``
option read it as it is); the camera test vectors live in ``tests/reference_data/liberoplus`` (its README). The
upstream copies in ``../shared/data/liberoplus`` are only compared with these, by ``tests/test_reference_data.py``.
"""

from __future__ import annotations

import gzip
from pathlib import Path

from scvc_lightning.protocol.tasks import packaged_classification

REPO_ROOT = Path(__file__).resolve().parents[1]
TASK_CLASSIFICATION = packaged_classification()  # liberoplus_task_classification.json.gz
CAMERA_POSE_VECTORS = REPO_ROOT / "tests" / "reference_data" / "liberoplus" / "camera_pose_vectors.csv"
SHARED_LIBEROPLUS = REPO_ROOT.parent / "shared" / "data" / "liberoplus"  # optional; absent in a plain clone


def classification_bytes() -> bytes:
    """The uncompressed bytes of the packaged ``task_classification.json``."""
    with gzip.open(TASK_CLASSIFICATION, "rb") as f:
        return f.read()


def write_classification_json(directory: Path) -> Path:
    """Write the packaged classification, uncompressed, as ``directory/task_classification.json`` (upstream's name)."""
    path = Path(directory) / "task_classification.json"
    path.write_bytes(classification_bytes())
    return path
