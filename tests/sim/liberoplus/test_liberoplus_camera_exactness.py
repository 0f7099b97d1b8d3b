"""The package's camera transform against the benchmark's own camera code, on all 1,599 official camera tasks.

No environment is built: each task's problem class (looked up by the benchmark from the task's BDDL) runs its
own ``_setup_camera`` into a recording arena, which gives the pose the benchmark compiles into the model.
"""

from __future__ import annotations

import numpy as np
import pytest

from scvc_lightning.cameras import perturbed_pose

pytestmark = pytest.mark.sim


class RecordingArena:
    """Stands in for the MJCF arena: keeps the poses the benchmark's camera code sets."""

    def __init__(self) -> None:
        self.cameras: dict[str, tuple[list[float], list[float]]] = {}

    def set_camera(self, camera_name, pos, quat, **_):
        self.cameras[camera_name] = (list(pos), list(quat))


def benchmark_pose(problem_class, h: str, v: str, s: str, er: str, ev: str):
    """The agentview pose the benchmark's ``_setup_camera`` sets for these task-name fields."""
    fields = type("CameraFields", (), {})()
    # the benchmark's env wrapper passes the name's fields as strings and the scale as int(S) / 100
    fields.horizon_view, fields.vertical_view, fields.scale_factor = h, v, float(int(s) / 100)
    fields.end_point_rot, fields.end_point_vertical = er, ev
    arena = RecordingArena()
    problem_class._setup_camera(fields, arena)
    pos, quat = arena.cameras["agentview"]
    return np.array(pos), np.array(quat) / np.linalg.norm(quat)  # MuJoCo compiles the unit quaternion


def test_every_official_camera_pose_is_reproduced_exactly(liberoplus_paths):
    import liberoplus.liberoplus.envs.bddl_utils as bddl_utils
    from liberoplus.liberoplus.envs.bddl_base_domain import TASK_MAPPING

    from scvc_lightning.sim.liberoplus.env import canonical_agentview
    from scvc_lightning.sim.liberoplus.tasks import catalogue

    tasks = catalogue().camera_tasks()
    assert len(tasks) == 1599
    worst: dict[str, float] = {}
    counts: dict[str, int] = {}
    for task in tasks:
        bddl = liberoplus_paths.bddl_files / task.suite / f"{task.base_task}.bddl"
        problem = TASK_MAPPING[bddl_utils.get_problem_info(str(bddl))["problem_name"]]
        fields = task.name.split("_view_")[1].split("_initstate_")[0].split("_")
        pos, quat = benchmark_pose(problem, *fields)
        p0, q0 = canonical_agentview(problem.__new__(problem))
        p, q = perturbed_pose(p0, q0, task.camera)
        error = max(np.abs(p - pos).max(), np.abs(q - quat).max())  # the quaternion's sign too
        worst[problem.__name__] = max(worst.get(problem.__name__, 0.0), error)
        counts[problem.__name__] = counts.get(problem.__name__, 0) + 1
    assert counts == {"Libero_Tabletop_Manipulation": 784, "Libero_Floor_Manipulation": 396,
                      "Libero_Living_Room_Tabletop_Manipulation": 195, "Libero_Kitchen_Tabletop_Manipulation": 178,
                      "Libero_Study_Tabletop_Manipulation": 46}
    assert all(e <= 1e-9 for e in worst.values()), worst


def test_built_tasks_carry_the_transformed_pose(built_tasks):
    """One built task per suite: the simulator's compiled agentview equals the package's transform."""
    from scvc_lightning.sim.env import set_agentview

    for suite, env in built_tasks.items():
        cam = env.agentview_id
        compiled = (env.sim.model.cam_pos[cam].copy(), env.sim.model.cam_quat[cam].copy())
        p, q = perturbed_pose(*env.canonical_agentview, env.benchmark_task.camera)
        np.testing.assert_allclose(compiled[0], p, atol=1e-9, rtol=0, err_msg=suite)
        np.testing.assert_allclose(compiled[1], q, atol=1e-9, rtol=0, err_msg=suite)
        # moving the camera with the package (as the pair renderer does) lands on the same compiled pose
        set_agentview(env, env.benchmark_task.camera)
        np.testing.assert_allclose(env.sim.data.cam_xpos[cam], compiled[0], atol=1e-9, rtol=0, err_msg=suite)
