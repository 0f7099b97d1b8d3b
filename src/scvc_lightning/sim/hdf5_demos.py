"""LIBERO demonstration files as :class:`~scvc_lightning.sim.episodes.Episode` objects, in either of two layouts.

The layout LIBERO's dataset scripts write (one file per task, e.g. ``put_the_bowl_on_top_of_the_cabinet_demo.hdf5``)::

    data                      attrs: env_name, problem_info (JSON: problem_name, language_instruction, ...),
                              bddl_file_name (.../bddl_files/<suite>/<task>.bddl), bddl_file_content,
                              env_args (JSON: env_name, problem_name, bddl_file, env_kwargs), macros_image_convention
    data/demo_<N>             attrs: num_samples, model_file (MJCF), init_state
    data/demo_<N>/states      float64 (T, 1 + nq + nv)   flattened MuJoCo state before each action
    data/demo_<N>/actions     float (T, 7)               OSC_POSE deltas, 20 Hz (as executed)
    data/demo_<N>/intended_actions  float (T, 7)         optional: DART labels (scvc demos); read instead
    data/demo_<N>/obs/...     agentview_rgb, eye_in_hand_rgb (T, H, W, 3), ee_pos, ee_ori, gripper_states, ...

The LIBERO-Cosmos-Policy layout (the release's demonstrations, LIBERO's demos replayed at 256 px with no-op actions
and failures dropped: NVlabs/cosmos-policy ``experiments/robot/libero/regenerate_libero_dataset.py``), one file
``<task>_demo.hdf5`` per task, the task named by the file alone (no attributes)::

    data/demo_<N>/states        (T, 1 + nq + nv)   the state before each action (the first is the original demo's)
    data/demo_<N>/actions       (T, 7)             the original demo's actions
    data/demo_<N>/robot_states  (T, 9)             gripper qpos (2), eef position (3), eef quaternion x-y-z-w (4)
    data/demo_<N>/rewards, dones (T,)              1 at the last step
    data/demo_<N>/obs/agentview_rgb_jpeg, eye_in_hand_rgb_jpeg   (T,) variable-length uint8: JPEG bytes
                                                   (quality 95) of the 256 px renders, flipped vertically
    data/demo_<N>/obs/gripper_states, joint_states, ee_states, ee_pos, ee_ori

The instruction is the task name with underscores as spaces, LIBERO-10's ``<SCENE>_SCENE<n>_`` prefix dropped (the
release's ``LIBERODataset`` rule; :func:`scvc_lightning.sim.liberoplus.tasks.instruction`). The file records no
scene (``model_file``), so fixtures stand where the benchmark's reset puts them.

Only ``states`` and ``actions`` are read: every image is re-rendered from the restored state under the cameras a
pair needs (the recorded images are of the original LIBERO camera, in the GL read-out orientation). A demo of T
recorded states gives an episode of T - 1 actions (the state after the last action is not recorded). The task is
the file's BDDL stem; it must be a base task of the LIBERO-Plus camera track. Values follow
:mod:`scvc_lightning.sim.episodes` (sparse terminal reward, discount 0.99), with success read from the benchmark's
own predicates at the last state. Fixtures (top-level bodies without joints: cabinets, stoves, racks) are not part
of a state; the benchmark's reset samples their places. Each demo's recorded scene (``model_file``) says where they
stood, and :func:`apply_fixture_poses` puts them there before its states are restored.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scvc_lightning.errors import SCVCError
from scvc_lightning.sim.episodes import DISCOUNT, Episode, monte_carlo_returns, rescale_value

_DEMO = re.compile(r"^demo_(\d+)$")
LAYOUTS = ("libero", "cosmos_policy")
COSMOS_POLICY_MEMBERS = ("states", "actions", "robot_states")  # per demo, beside obs/*_rgb_jpeg
COSMOS_POLICY_IMAGES = ("agentview_rgb_jpeg", "eye_in_hand_rgb_jpeg")
PROPRIO_LAYOUTS = ("scvc", "cosmos_policy")  # scvc: sim.env.proprio (8-d); cosmos_policy: the release's (9-d)


class DemoFileError(SCVCError, ValueError):
    """A demonstration file that is not in LIBERO's layout; the message names the file, the problem and the fix."""


@dataclass(frozen=True)
class DemoFile:
    path: Path
    task: str  # the base task (BDDL stem)
    suite: str | None  # the BDDL's folder, when the file records it
    language: str  # the file's instruction (for reference; pairs use the benchmark's)
    demos: tuple[str, ...]  # demo group names, in numeric order
    layout: str = "libero"  # one of LAYOUTS

    @property
    def num_demos(self) -> int:
        return len(self.demos)


def _h5py():
    try:
        import h5py
    except ImportError:
        raise DemoFileError("reading LIBERO demonstration files needs h5py, installed by the extra: "
                            'pip install -e ".[liberoplus]"') from None
    return h5py


def read_demo_file(path: str | Path) -> DemoFile:
    """The task and the demos of one LIBERO HDF5 file (metadata only)."""
    path = Path(path)
    if not path.is_file():
        raise DemoFileError(f"demonstration file {str(path)!r} does not exist; LIBERO's files are "
                            "<suite>/<task>_demo.hdf5 (docs/liberoplus.md says where to get them)")
    h5py = _h5py()
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise DemoFileError(f"{path} is not an HDF5 file ({exc})") from None
    with handle as f:
        if "data" not in f:
            raise DemoFileError(f"{path}: no 'data' group; LIBERO's (robomimic) layout is data/demo_N/{{states, "
                                "actions, obs}}")
        data = f["data"]
        demos = sorted((k for k in data if _DEMO.match(k)), key=lambda k: int(_DEMO.match(k).group(1)))
        if not demos:
            raise DemoFileError(f"{path}: 'data' holds no demo_N groups")
        for key in demos:
            for member in ("states", "actions"):
                if member not in data[key]:
                    raise DemoFileError(f"{path}: data/{key} has no '{member}' dataset")
        bddl = data.attrs.get("bddl_file_name")
        if bddl is None:
            env_args = json.loads(data.attrs.get("env_args", "{}"))
            bddl = env_args.get("bddl_file") or env_args.get("env_kwargs", {}).get("bddl_file_name")
        if not bddl:
            if is_cosmos_policy_layout(data[demos[0]]):
                return _cosmos_policy_file(path, demos, data)
            raise DemoFileError(f"{path}: neither data.attrs['bddl_file_name'] nor env_args names the task's BDDL "
                                "file (LIBERO's layout carries both), and data/" + demos[0] + " is not in the "
                                "LIBERO-Cosmos-Policy layout either (states, actions, robot_states, "
                                "obs/agentview_rgb_jpeg, obs/eye_in_hand_rgb_jpeg)")
        bddl = Path(str(bddl))
        info = json.loads(data.attrs.get("problem_info", "{}"))
    return DemoFile(path=path, task=bddl.stem, suite=bddl.parent.name or None,
                    language=str(info.get("language_instruction", "")), demos=tuple(demos))


def is_cosmos_policy_layout(demo: Any) -> bool:
    """Whether an HDF5 demo group has the LIBERO-Cosmos-Policy members (module docstring)."""
    return all(m in demo for m in COSMOS_POLICY_MEMBERS) and "obs" in demo and \
        all(m in demo["obs"] for m in COSMOS_POLICY_IMAGES)


def task_of_file_name(path: Path) -> str:
    """The task of a LIBERO-Cosmos-Policy file: its name without ``_demo.hdf5`` (the release writes
    ``{task.name}_demo.hdf5``)."""
    stem = path.name[: -len(".hdf5")] if path.name.endswith(".hdf5") else path.stem
    if not stem.endswith("_demo"):
        raise DemoFileError(f"{path}: a LIBERO-Cosmos-Policy file is named <task>_demo.hdf5, as the release "
                            "writes it; the task is read from the name")
    return stem[: -len("_demo")]


def _cosmos_policy_file(path: Path, demos: list[str], data: Any) -> DemoFile:
    from scvc_lightning.sim.liberoplus.tasks import SUITES, instruction

    task = task_of_file_name(path)
    # the release's suite folders are named after the suite (e.g. libero_spatial_no_noops_rerendered)
    suite = next((s for s in SUITES if path.parent.name == s or path.parent.name.startswith(s + "_")), None)
    for key in demos:
        missing = [m for m in COSMOS_POLICY_MEMBERS if m not in data[key]]
        if missing:
            raise DemoFileError(f"{path}: data/{key} lacks {missing} of the LIBERO-Cosmos-Policy layout")
    return DemoFile(path=path, task=task, suite=suite, language=instruction(task), demos=tuple(demos),
                    layout="cosmos_policy")


def cosmos_policy_proprio(env: Any) -> np.ndarray:
    """float32 (9,): the release's ``robot_states``, gripper finger qpos (2), eef position (3, world, m), eef
    quaternion x-y-z-w (4), as robosuite's ``robot0_gripper_qpos``, ``robot0_eef_pos`` and ``robot0_eef_quat``
    observables give them (``regenerate_libero_dataset.py``; the evaluation's ``prepare_observation``)."""
    robot = env.raw.robots[0]
    data = env.sim.data
    gripper = np.array([data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes], dtype=np.float64)
    eef_pos = np.array(data.site_xpos[robot.eef_site_id], dtype=np.float64)
    wxyz = np.array(data.get_body_xquat(robot.robot_model.eef_name), dtype=np.float64)
    return np.concatenate([gripper, eef_pos, wxyz[1:], wxyz[:1]]).astype(np.float32)


def proprio_reader(layout: str) -> Callable[[Any], np.ndarray]:
    """The function that reads proprio of ``layout`` (:data:`PROPRIO_LAYOUTS`) from an env."""
    from scvc_lightning.sim.env import proprio

    readers = {"scvc": proprio, "cosmos_policy": cosmos_policy_proprio}
    if layout not in readers:
        raise DemoFileError(f"proprio layout {layout!r} is not one of {PROPRIO_LAYOUTS}")
    return readers[layout]



def fixture_poses(model_xml: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (pos (3,), quat (4,) w-x-y-z) of every top-level body without joints in an MJCF string."""
    import xml.etree.ElementTree as ET

    try:
        world = ET.fromstring(model_xml).find("worldbody")
    except ET.ParseError as exc:
        raise DemoFileError(f"a demo's model_file is not valid MJCF ({exc})") from None
    out = {}
    for body in (world if world is not None else []):
        if body.tag != "body" or body.get("name") is None or body.find("joint") is not None \
                or body.find("freejoint") is not None:
            continue
        pos = np.array([float(v) for v in body.get("pos", "0 0 0").split()])
        quat = np.array([float(v) for v in body.get("quat", "1 0 0 0").split()])
        out[body.get("name")] = (pos, quat)
    return out


def apply_fixture_poses(env: Any, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> int:
    """Place the env's fixtures as ``poses`` says (bodies of the same name only); returns how many moved."""
    import mujoco

    model = env.sim.model
    moved = 0
    for name, (pos, quat) in poses.items():
        body = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body < 0 or int(model.body_jntnum[body]) != 0:
            continue
        model.body_pos[body] = pos
        model.body_quat[body] = quat / np.linalg.norm(quat)
        moved += 1
    env.sim.forward()
    return moved


def load_demo(demo_file: DemoFile, index: int) -> tuple[np.ndarray, np.ndarray, str | None]:
    """(states (T, D) float64, actions (T, 7) float32, model_file or None) of the ``index``-th demo."""
    if not 0 <= index < demo_file.num_demos:
        raise DemoFileError(f"{demo_file.path}: demo {index} does not exist ({demo_file.num_demos} demos)")
    with _h5py().File(demo_file.path, "r") as f:
        group = f["data"][demo_file.demos[index]]
        states = np.asarray(group["states"], dtype=np.float64)
        # DART demos (scvc demos) keep the expert's own actions beside the executed ones: those are the labels
        key = "intended_actions" if "intended_actions" in group else "actions"
        actions = np.asarray(group[key], dtype=np.float32)
        model_xml = group.attrs.get("model_file")
    if states.ndim != 2 or actions.shape != (states.shape[0], 7) or states.shape[0] < 2:
        raise DemoFileError(f"{demo_file.path}: {demo_file.demos[index]} has states {states.shape} and actions "
                            f"{actions.shape}; expected (T, D) and (T, 7) with T >= 2")
    return states, actions, (None if model_xml is None else str(model_xml))


def demo_episode(env: Any, demo_file: DemoFile, index: int, *, split_kind: str = "demo",
                 proprio_layout: str = "scvc") -> Episode:
    """Restore every state of demo ``index`` in ``env`` (the task's LIBERO-Plus env) into an :class:`Episode`,
    its proprio read in ``proprio_layout`` (:data:`PROPRIO_LAYOUTS`) from each restored state."""
    from scvc_lightning.sim.env import restore_state

    proprio = proprio_reader(proprio_layout)

    if env.task != demo_file.task:
        raise DemoFileError(f"{demo_file.path} records task {demo_file.task!r}, the env is {env.task!r}")
    states, actions, model_xml = load_demo(demo_file, index)
    if model_xml is not None:
        apply_fixture_poses(env, fixture_poses(model_xml))
    expected = 1 + env.sim.model.nq + env.sim.model.nv
    if states.shape[1] != expected:
        raise DemoFileError(f"{demo_file.path}: {demo_file.demos[index]} states have {states.shape[1]} values but "
                            f"the LIBERO-Plus scene of {env.task} has {expected} (1 + nq + nv); the file was "
                            "recorded in another scene")
    props, successes = [], []
    for state in states:
        restore_state(env, state)
        props.append(proprio(env))
        successes.append(env.success())
    actions = np.clip(actions[:-1], -1.0, 1.0)  # T - 1 actions between the T recorded states
    success = bool(successes[-1])
    rewards = np.zeros(len(actions), dtype=np.float64)
    rewards[-1] = 1.0 if success else 0.0
    values = rescale_value(monte_carlo_returns(rewards, DISCOUNT))
    return Episode(task=env.task, language=env.language, kind=split_kind, index=int(index), seed=-1, noise_std=0.0,
                   discount=DISCOUNT, success=success, states=states, actions=actions.astype(np.float32),
                   proprio=np.stack(props).astype(np.float32), rewards=rewards.astype(np.float32),
                   env_rewards=rewards.astype(np.float32), successes=np.asarray(successes, dtype=bool),
                   values=values.astype(np.float32))
