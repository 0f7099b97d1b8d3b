"""Demonstrations of LIBERO base tasks by the scripted expert, written in LIBERO's own file format.

    scvc demos --config configs/libero/demos.yaml [--workers 2]           # <out>/<suite>/<task>_demo.hdf5
    scvc demos --config configs/libero/demos.yaml --measure               # the experts on the official init states

Each demo starts from a fresh placement of the task's objects and fixtures: the benchmark's own reset (its
placement samplers) under a seeded generator, never one of the 50 official initial states, which evaluation uses.
The expert (:class:`~scvc_lightning.sim.liberoplus.experts.LiberoPickPlaceExpert`) drives the benchmark's env through
its OSC_POSE controller with DART noise (each executed arm action perturbed by N(0, ``noise_std``^2), the intended
action recorded as the label, as for Lift), until the benchmark's success predicate has held for a few steps
after the object was released. A demo that does not succeed is drawn again from the next placement (``attempt``
in its attributes); LIBERO's files hold successful demos only.

The file is LIBERO's (robomimic) layout, which :mod:`scvc_lightning.sim.hdf5_demos` reads and ``scvc render``
renders into pairs unchanged::

    data        attrs: env_name, problem_info (problem_name, domain_name, language_instruction), bddl_file_name,
                bddl_file_content, env_args (env_name, problem_name, bddl_file, env_kwargs), macros_image_convention,
                num_demos, total
    data/demo_N attrs: num_samples, model_file (the scene's MJCF with its fixtures where they stood), init_state,
                       seed, attempt, noise_std
                states (T, 1 + nq + nv), actions (T, 7) as executed (a replay of them from init_state
                follows the demo), intended_actions (T, 7) the DART labels (the expert's own action at each
                state; training takes these), rewards (T,), dones (T,), robot_states (T, 9),
                obs/{ee_pos, ee_ori, ee_states, gripper_states, joint_states}

Images are not stored (``scvc render`` re-renders every image from the states, under the cameras a pair needs);
LIBERO's own files add ``obs/agentview_rgb`` and ``obs/eye_in_hand_rgb``. Resumable per demo: each finished demo is
saved on its own (``<work>/<task>/demo_N.npz``, atomically) and a rerun records only the missing ones, then the
HDF5 file is assembled from them and put in place atomically.
"""

from __future__ import annotations

import io
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import write_atomic
from scvc_lightning.seeding import derive_seed

MAX_ATTEMPTS = 5  # placements tried per demo before the task is reported as not scriptable there


class DemoWriteError(SCVCError, RuntimeError):
    """A demo the expert could not record; names the task, the demo and what happened."""


def scene_xml(env: Any) -> str:
    """The scene as MJCF with the fixtures where this episode's reset put them (a demo's ``model_file``)."""
    import mujoco

    root = ET.fromstring(env.raw.model.get_xml())
    model = env.sim.model
    for body in root.find("worldbody"):
        if body.tag == "body" and body.get("name") and body.find("joint") is None and body.find("freejoint") is None:
            i = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_BODY, body.get("name"))
            if i >= 0:
                body.set("pos", " ".join(repr(float(v)) for v in model.body_pos[i]))
                body.set("quat", " ".join(repr(float(v)) for v in model.body_quat[i]))
    return ET.tostring(root, encoding="unicode")


def demo_seed(seed: int, task: str, index: int, attempt: int) -> int:
    return derive_seed(seed, "libero-demo", task, index, attempt)


def record_demo(env: Any, index: int, *, seed: int, noise_std: float, max_steps: int, num_hold_steps: int = 5,
                kind: str = "demo") -> tuple[Any, int, int]:
    """(episode, placement seed, attempt) of the first successful attempt of demo ``index``."""
    from scvc_lightning.sim.episodes import record_episode
    from scvc_lightning.sim.experts import NoisyExpert
    from scvc_lightning.sim.liberoplus.experts import LiberoPickPlaceExpert

    for attempt in range(MAX_ATTEMPTS):
        placement = demo_seed(seed, env.task, index, attempt)
        expert: Any = LiberoPickPlaceExpert()
        if noise_std > 0:
            expert = NoisyExpert(expert, noise_std=noise_std, seed=placement ^ 0x5EED,
                                 labels="intended" if kind == "demo" else "executed")
        episode = record_episode(env, expert, kind=kind, index=index, seed=placement, max_steps=max_steps,
                                 num_hold_steps=num_hold_steps, noise_std=noise_std)
        if episode.success or kind != "demo":
            return episode, placement, attempt
    raise DemoWriteError(f"{env.task}: demo {index} failed from {MAX_ATTEMPTS} placements; the expert does not "
                         "script this task reliably (scvc demos --measure shows its success rate)")


def _save_part(path: Path, env: Any, episode: Any, placement: int, attempt: int, noise_std: float) -> None:
    robot = env.raw.robots[0]
    joints = np.asarray(robot._ref_joint_pos_indexes)
    buffer = io.BytesIO()
    executed = episode.executed_actions if episode.executed_actions is not None else episode.actions
    np.savez(buffer, states=episode.states, actions=executed, intended_actions=episode.actions,
             proprio=episode.proprio,
             joint_states=episode.states[:, 1 + joints], success=episode.success, model_file=scene_xml(env),
             seed=placement, attempt=attempt, noise_std=noise_std)
    write_atomic(path, buffer.getvalue())


@dataclass(frozen=True)
class DemoSpec:
    """One task's demos: ``num_demos`` of them, DART noise ``noise_std``, at most ``max_steps`` actions each."""

    task: str
    num_demos: int
    seed: int = 0
    noise_std: float = 0.1
    max_steps: int = 400
    kind: str = "demo"  # "rollout": noisy-expert rollouts, executed actions, kept whatever their outcome


def write_demo_file(spec: DemoSpec, out_path: Path, work_dir: Path, *, show_progress: bool = False) -> dict[str, Any]:
    """Record (or resume) the demos of ``spec`` and write the LIBERO file ``out_path``; returns a summary."""
    from tqdm import tqdm

    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env
    from scvc_lightning.sim.liberoplus.installation import ensure_liberoplus
    from scvc_lightning.sim.liberoplus.tasks import resolve_task

    task = resolve_task(spec.task)
    if not task.is_nominal:
        raise DemoWriteError(f"{spec.task}: demos are recorded in base tasks (the camera tasks share them); use "
                             f"{task.base_task}")
    parts = Path(work_dir) / spec.task
    parts.mkdir(parents=True, exist_ok=True)
    env = None
    made = 0
    bar = tqdm(total=spec.num_demos, desc=f"scvc demos {spec.task[:40]}", unit="demo", disable=not show_progress)
    try:
        for index in range(spec.num_demos):
            part = parts / f"{spec.kind}_{index:04d}.npz"
            if not part.is_file():
                if env is None:
                    env = make_liberoplus_env(spec.task, image_size=64)
                episode, placement, attempt = record_demo(env, index, seed=spec.seed, noise_std=spec.noise_std,
                                                          max_steps=spec.max_steps, kind=spec.kind)
                _save_part(part, env, episode, placement, attempt, spec.noise_std)
                made += 1
            bar.update(1)
    finally:
        bar.close()
        if env is not None:
            env.close()
    paths = ensure_liberoplus()
    bddl = paths.bddl_files / task.suite / f"{task.base_task}.bddl"
    summary = _assemble(spec, task, bddl, [parts / f"{spec.kind}_{i:04d}.npz" for i in range(spec.num_demos)],
                        Path(out_path))
    return {**summary, "recorded_now": made}


def _assemble(spec: DemoSpec, task: Any, bddl: Path, parts: Sequence[Path], out_path: Path) -> dict[str, Any]:
    import h5py

    from scvc_lightning.sim.liberoplus.tasks import instruction

    problem = {"problem_name": _problem_name(bddl), "domain_name": "robosuite",
               "language_instruction": instruction(task.base_task)}
    relative = f"libero/libero/bddl_files/{task.suite}/{task.base_task}.bddl"
    tmp = out_path.with_name(f".{out_path.name}.tmp")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    total, attempts, lengths = 0, [], []
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = problem["problem_name"]
        data.attrs["problem_info"] = json.dumps(problem)
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = relative
        data.attrs["bddl_file_content"] = bddl.read_text()
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": problem["problem_name"],
                                             "problem_name": problem["problem_name"], "bddl_file": relative,
                                             "env_kwargs": {"robots": ["Panda"], "controller": "OSC_POSE",
                                                            "control_freq": 20, "camera_heights": 128,
                                                            "camera_widths": 128}})
        data.attrs["scvc_kind"] = spec.kind
        for i, part in enumerate(parts):
            with np.load(part, allow_pickle=False) as z:
                states, actions, proprio = z["states"], z["actions"], z["proprio"]
                num = int(actions.shape[0])  # LIBERO: one action per recorded state; the last state has none
                demo = data.create_group(f"demo_{i}")
                demo.attrs.update({"num_samples": num, "model_file": str(z["model_file"]),
                                   "init_state": states[0], "seed": int(z["seed"]), "attempt": int(z["attempt"]),
                                   "noise_std": float(z["noise_std"]), "success": bool(z["success"])})
                demo.create_dataset("states", data=states[:num])
                demo.create_dataset("actions", data=actions.astype(np.float64))  # executed: a replay follows them
                if spec.noise_std > 0 and spec.kind == "demo":  # the DART labels: the expert's own actions
                    demo.create_dataset("intended_actions", data=z["intended_actions"].astype(np.float64))
                rewards = np.zeros(num)
                rewards[-1] = float(bool(z["success"]))
                demo.create_dataset("rewards", data=rewards)
                demo.create_dataset("dones", data=np.eye(num, dtype=np.uint8)[-1])
                obs = demo.create_group("obs")
                obs.create_dataset("ee_pos", data=proprio[:num, :3])
                obs.create_dataset("ee_ori", data=proprio[:num, 3:6])
                obs.create_dataset("ee_states", data=proprio[:num, :6])
                obs.create_dataset("gripper_states", data=proprio[:num, 6:8])
                obs.create_dataset("joint_states", data=z["joint_states"][:num])
                demo.create_dataset("robot_states", data=np.concatenate(
                    [proprio[:num, 6:8], proprio[:num, :3], np.zeros((num, 4))], axis=1))
                total += num
                attempts.append(int(z["attempt"]))
                lengths.append(num)
        data.attrs["num_demos"] = len(parts)
        data.attrs["total"] = total
    tmp.replace(out_path)
    return {"file": str(out_path), "num_demos": len(parts), "total_steps": total, "mean_length": float(np.mean(lengths)),
            "placements_retried": int(sum(a > 0 for a in attempts))}


def _problem_name(bddl: Path) -> str:
    from liberoplus.liberoplus.envs.bddl_utils import get_problem_info  # the benchmark's own BDDL reader

    return str(get_problem_info(str(bddl))["problem_name"])


# ----------------------------------------------------------------------------------------------------------------
# How good is the expert: the official initial states


def measure_expert(task: str, num_states: int = 50, *, max_steps: int = 400) -> list[bool]:
    """The expert (no noise) from each of the task's first ``num_states`` official initial states, judged by the
    benchmark's predicate after release, as the evaluation starts an episode (LIBERO's 10 no-op steps first)."""
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env
    from scvc_lightning.sim.liberoplus.experts import LiberoPickPlaceExpert

    env = make_liberoplus_env(task, image_size=64)
    env.planned_trials = num_states
    out = []
    try:
        for k in range(num_states):
            env.set_init_state(k)
            expert = LiberoPickPlaceExpert()
            expert.reset(env)
            held, success = 0, False
            for _ in range(max_steps):
                _, done = env.lean_step(expert.act(env))
                held = held + 1 if done and expert.released else 0
                if held >= 3:
                    success = True
                    break
            out.append(success)
    finally:
        env.close()
    return out
