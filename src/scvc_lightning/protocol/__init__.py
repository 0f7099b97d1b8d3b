"""The carve-and-hold-out evaluation protocol of paper Sec. V: carve spec, official tasks and buckets, training and
held-out camera samplers, and the leak guard. Pure Python + numpy (no torch, Lightning or robosuite)."""

from scvc_lightning.protocol.buckets import (BucketAssignment, BucketError, UnknownTask, assign_buckets, bucket_of,
                                             official_camera_tuples)
from scvc_lightning.protocol.carve import IN_DIST, Axis, BucketRule, CarveError, CarveSpec, CoverageBand
from scvc_lightning.protocol.leak import (LeakError, LeakReport, ManifestError, Violation, assert_no_leak,
                                          check_rows, read_manifest, read_rows, read_shard_rows, scan_rows)
from scvc_lightning.protocol.marginal import FamilyMarginal, MarginalError, OfficialMarginal, fit_marginal
from scvc_lightning.protocol.sampler import coverage_report, sample_heldout_cameras, sample_training_cameras
from scvc_lightning.protocol.tasks import (CameraTask, OfficialTasks, TaskListError, TaskNameError, UnparsedTask,
                                           load_official_tasks, parse_task_name)

__all__ = [
    "IN_DIST", "Axis", "BucketAssignment", "BucketError", "BucketRule", "CameraTask", "CarveError", "CarveSpec",
    "CoverageBand", "FamilyMarginal", "LeakError", "LeakReport", "ManifestError", "MarginalError", "OfficialMarginal",
    "OfficialTasks", "TaskListError", "TaskNameError", "UnknownTask", "UnparsedTask", "Violation", "assert_no_leak",
    "assign_buckets", "bucket_of", "check_rows", "coverage_report", "fit_marginal", "load_official_tasks",
    "official_camera_tuples", "parse_task_name", "read_manifest", "read_rows", "read_shard_rows",
    "sample_heldout_cameras", "sample_training_cameras", "scan_rows",
]
