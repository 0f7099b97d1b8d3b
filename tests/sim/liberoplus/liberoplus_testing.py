"""Constants of the LIBERO-Plus tests (a module of its own: test conftest names collide across folders)."""

# One official task per suite of the camera track: the four camera families and three scene types between them.
ONE_PER_SUITE = {
    "libero_spatial": "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
                      "_view_11_15_100_0_0_initstate_0",  # elevation + azimuth, tabletop
    "libero_object": "pick_up_the_alphabet_soup_and_place_it_in_the_basket_view_0_0_100_2_350_initstate_0",  # floor
    "libero_goal": "put_the_bowl_on_top_of_the_cabinet_view_0_0_100_10_6_initstate_0",  # endpoint, tabletop
    "libero_10": "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_view_0_0_125_0_0_initstate_0",  # dolly
}

DEMO_TASK = "put_the_bowl_on_top_of_the_cabinet"  # libero_goal


def scene_xml(env) -> str:
    """The scene as MJCF with the fixtures where this episode's reset put them (a demo's ``model_file``)."""
    import xml.etree.ElementTree as ET

    import mujoco

    root = ET.fromstring(env.raw.model.get_xml())
    model = env.sim.model
    for body in root.find("worldbody"):
        if body.tag == "body" and body.get("name") and body.find("joint") is None:
            i = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_BODY, body.get("name"))
            if i >= 0:
                body.set("pos", " ".join(repr(float(v)) for v in model.body_pos[i]))
                body.set("quat", " ".join(repr(float(v)) for v in model.body_quat[i]))
    return ET.tostring(root, encoding="unicode")


def write_libero_demo_file(path, env, num_demos: int = 3, num_steps: int = 24, seed: int = 0):
    """A small demonstration file in exactly LIBERO's (robomimic) layout, recorded from a real LIBERO-Plus env.

    Each demo starts from one of the benchmark's initial states and follows smooth random OSC_POSE actions; per
    step it stores the state (after a forward pass) and the observations LIBERO stores, images in the GL read-out
    orientation (``macros_image_convention: opengl``), as LIBERO's dataset script does.
    """
    import json

    import h5py
    import numpy as np
    import robosuite.utils.transform_utils as T

    from scvc_lightning.sim.env import AGENTVIEW, WRIST, render
    from scvc_lightning.sim.liberoplus.installation import ensure_liberoplus

    bddl = ensure_liberoplus().bddl_files / env.suite / f"{env.task}.bddl"
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        problem_info = {"problem_name": type(env.raw).__name__.lower(), "domain_name": "robosuite",
                        "language_instruction": env.language}
        data.attrs["env_name"] = type(env.raw).__name__
        data.attrs["problem_info"] = json.dumps(problem_info)
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = f"libero/libero/bddl_files/{env.suite}/{env.task}.bddl"
        data.attrs["bddl_file_content"] = bddl.read_text()
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": type(env.raw).__name__,
                                             "problem_name": problem_info["problem_name"],
                                             "bddl_file": data.attrs["bddl_file_name"],
                                             "env_kwargs": {"robots": ["Panda"], "controller": "OSC_POSE",
                                                            "control_freq": 20, "camera_heights": 128,
                                                            "camera_widths": 128}})
        total = 0
        for d in range(num_demos):
            env.set_init_state(d, num_wait_steps=0)
            obs = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "ee_states",
                                   "gripper_states", "joint_states")}
            states, actions = [], []
            direction = rng.uniform(-0.6, 0.6, 3)
            for t in range(num_steps):
                env.sim.forward()
                states.append(env.sim.get_state().flatten())
                o = env.raw._get_observations(force_update=True)
                obs["agentview_rgb"].append(render(env, AGENTVIEW)[::-1, ::-1])  # back to the GL read-out
                obs["eye_in_hand_rgb"].append(render(env, WRIST)[::-1, ::-1])
                obs["ee_pos"].append(o["robot0_eef_pos"])
                obs["ee_ori"].append(T.quat2axisangle(o["robot0_eef_quat"]))
                obs["ee_states"].append(np.concatenate([obs["ee_pos"][-1], obs["ee_ori"][-1]]))
                obs["gripper_states"].append(o["robot0_gripper_qpos"])
                obs["joint_states"].append(o["robot0_joint_pos"])
                action = np.concatenate([direction + rng.normal(0, 0.1, 3), rng.normal(0, 0.05, 3),
                                         [1.0 if t > num_steps // 2 else -1.0]])
                actions.append(np.clip(action, -1, 1))
                env.step(actions[-1])
            demo = data.create_group(f"demo_{d}")
            demo.attrs["num_samples"] = num_steps
            demo.attrs["model_file"] = scene_xml(env)
            demo.attrs["init_state"] = states[0]
            demo.create_dataset("states", data=np.stack(states))
            demo.create_dataset("actions", data=np.stack(actions))
            demo.create_dataset("rewards", data=np.zeros(num_steps))
            demo.create_dataset("dones", data=np.eye(num_steps, dtype=np.uint8)[-1])
            demo.create_dataset("robot_states", data=np.concatenate(
                [np.stack(obs["gripper_states"]), np.stack(obs["ee_pos"]), np.zeros((num_steps, 4))], axis=1))
            group = demo.create_group("obs")
            for key, values in obs.items():
                group.create_dataset(key, data=np.stack(values))
            total += num_steps
        data.attrs["num_demos"] = num_demos
        data.attrs["total"] = total
    return path


def jpeg_bytes(image, quality: int = 95):
    """uint8 (N,) JPEG bytes of an RGB image through PIL, as the release's ``jpeg_encode_image`` stores them."""
    import io

    import numpy as np
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="JPEG", quality=quality)
    return np.frombuffer(buffer.getvalue(), dtype=np.uint8)


def write_cosmos_policy_demo_file(path, env, num_demos: int = 2, num_steps: int = 20, seed: int = 0):
    """A small demonstration file in the LIBERO-Cosmos-Policy layout, recorded from a real LIBERO-Plus env.

    The layout of the release's ``regenerate_libero_dataset.py`` (NVlabs/cosmos-policy): no attributes, the task
    named by the file (``<task>_demo.hdf5``); per demo ``states``, ``actions``, ``robot_states`` (the benchmark's
    ``robot0_gripper_qpos``, ``robot0_eef_pos``, ``robot0_eef_quat`` observables), ``rewards`` and ``dones``, and
    under ``obs`` the images as JPEG bytes (quality 95, variable-length uint8) of the renders flipped vertically
    (``np.flipud`` of the GL read-out, which is the package's "upright" orientation) with the per-step states LIBERO
    records. Actions are smooth random OSC_POSE deltas.
    """
    import h5py
    import numpy as np
    import robosuite.utils.transform_utils as T

    from scvc_lightning.sim.env import AGENTVIEW, WRIST, render

    rng = np.random.default_rng(seed)
    rendered_in = env.orientation
    env.orientation = "upright"  # the release's flipud of the read-out
    try:
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            for d in range(num_demos):
                env.set_init_state(d, num_wait_steps=0)
                states, actions, robot_states, agentview, wrist = [], [], [], [], []
                ee_states, gripper_states, joint_states = [], [], []
                direction = rng.uniform(-0.6, 0.6, 3)
                for t in range(num_steps):
                    env.sim.forward()
                    states.append(env.sim.get_state().flatten())
                    o = env.raw._get_observations(force_update=True)
                    robot_states.append(np.concatenate([o["robot0_gripper_qpos"], o["robot0_eef_pos"],
                                                        o["robot0_eef_quat"]]))
                    agentview.append(jpeg_bytes(render(env, AGENTVIEW)))
                    wrist.append(jpeg_bytes(render(env, WRIST)))
                    ee_states.append(np.concatenate([o["robot0_eef_pos"], T.quat2axisangle(o["robot0_eef_quat"])]))
                    gripper_states.append(o["robot0_gripper_qpos"])
                    joint_states.append(o["robot0_joint_pos"])
                    action = np.concatenate([direction + rng.normal(0, 0.1, 3), rng.normal(0, 0.05, 3),
                                             [1.0 if t > num_steps // 2 else -1.0]])
                    actions.append(np.clip(action, -1, 1))
                    env.step(actions[-1])
                demo = data.create_group(f"demo_{d}")
                obs = demo.create_group("obs")
                obs.create_dataset("gripper_states", data=np.stack(gripper_states))
                obs.create_dataset("joint_states", data=np.stack(joint_states))
                obs.create_dataset("ee_states", data=np.stack(ee_states))
                obs.create_dataset("ee_pos", data=np.stack(ee_states)[:, :3])
                obs.create_dataset("ee_ori", data=np.stack(ee_states)[:, 3:])
                vlen = h5py.vlen_dtype(np.dtype("uint8"))
                obs.create_dataset("agentview_rgb_jpeg", data=agentview, dtype=vlen)
                obs.create_dataset("eye_in_hand_rgb_jpeg", data=wrist, dtype=vlen)
                demo.create_dataset("actions", data=np.stack(actions))
                demo.create_dataset("states", data=np.stack(states))
                demo.create_dataset("robot_states", data=np.stack(robot_states))
                ends = np.zeros(num_steps, dtype=np.uint8)
                ends[-1] = 1
                demo.create_dataset("rewards", data=ends)
                demo.create_dataset("dones", data=ends)
    finally:
        env.orientation = rendered_in
    return path
