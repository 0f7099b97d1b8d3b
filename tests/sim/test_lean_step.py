"""The lean step against robosuite's own ``env.step``: the same MuJoCo state bit for bit after every step.

The state compared is MuJoCo's ``mjSTATE_INTEGRATION`` (time, qpos, qvel, actuator activations, the constraint
solver's warm start, ctrl, applied forces, mocap poses): everything the next step depends on, so equality after
every step of a long sequence (actions out of range, zero rotation commands that keep the old orientation goal,
gripper closing, opening and held, a reset in between, robosuite's step and the lean one interleaved) means the
two trajectories are one. A Lift expert episode checks that success is reported at the same step.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def integration_state(env) -> np.ndarray:
    import mujoco

    model, data = env.sim.model._model, env.sim.data._data
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    out = np.empty(mujoco.mj_stateSize(model, kind))
    mujoco.mj_getState(model, data, out, kind)
    return out


def action_sequence(num: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.3, 1.3, (num, 7))  # some beyond [-1, 1]: robosuite clips them in scale_action
    actions[5:12, 3:6] = 0.0  # no rotation command: the orientation goal is kept from the last one
    actions[12:20, 6] = -1.0  # open
    actions[20:24, 6] = 0.0  # np.sign(0): the gripper command holds
    return actions


@pytest.mark.parametrize("task", ["Lift", "Stack", "PickPlaceCan"])
def test_lean_step_reproduces_robosuite_step_bitwise(task):
    from scvc_lightning.sim.env import make_env

    reference, lean = make_env(task, 64, render=False), make_env(task, 64, render=False)
    actions = action_sequence(36, seed=len(task))
    for seed in (3, 4):  # the second episode starts from a reset after lean steps
        reference.reset(seed)
        lean.reset(seed)
        assert np.array_equal(integration_state(reference), integration_state(lean))
        for k, action in enumerate(actions):
            expected = reference.step(action)
            got = lean.step(action) if k % 9 == 8 else lean.lean_step(action)  # robosuite's step in between
            assert got == expected, f"{task} seed {seed} step {k}: (reward, success) {got} != {expected}"
            assert np.array_equal(integration_state(lean), integration_state(reference)), \
                f"{task} seed {seed}: the MuJoCo state differs after step {k}"
        gripper = (reference.raw.robots[0].gripper.current_action, lean.raw.robots[0].gripper.current_action)
        assert np.array_equal(*gripper)
        assert reference.raw.timestep == lean.raw.timestep == len(actions)
    # and it is faster for a reason: MuJoCo's forward pass runs once per substep, not three times
    assert lean._lean._num_substeps == 25


def test_lean_step_reports_success_when_robosuite_does(lift_env):
    from scvc_lightning.sim.env import make_env
    from scvc_lightning.sim.experts import make_expert

    lean = make_env("Lift", 64, render=False)
    recorded, successes = [], []
    expert = make_expert("Lift")
    lift_env.reset(11)
    expert.reset(lift_env)
    for _ in range(120):
        recorded.append(expert.act(lift_env))
        successes.append(lift_env.step(recorded[-1])[1])
        if successes[-1]:
            break
    assert successes[-1], "the scripted Lift expert did not succeed within 120 steps"
    lean.reset(11)
    replayed = [lean.lean_step(a)[1] for a in recorded]
    assert replayed == successes and integration_state(lean).tolist() == integration_state(lift_env).tolist()


def test_unsupported_configurations_are_refused():
    import mujoco

    from scvc_lightning.sim.env import make_env
    from scvc_lightning.sim.lean_step import LeanStepper, LeanStepUnsupported

    env = make_env("Lift", 64, render=False)
    controller = env.raw.robots[0].controller
    controller.interpolator_pos = object()
    with pytest.raises(LeanStepUnsupported, match="interpolator_pos=.*env.step"):
        LeanStepper(env.raw)
    controller.interpolator_pos = None
    controller.impedance_mode = "variable"
    with pytest.raises(LeanStepUnsupported, match="impedance_mode='variable'"):
        LeanStepper(env.raw)
    controller.impedance_mode = "fixed"
    env.sim.model.opt.integrator = int(mujoco.mjtIntegrator.mjINT_RK4)
    with pytest.raises(LeanStepUnsupported, match="RK4"):
        LeanStepper(env.raw)
    env.sim.model.opt.integrator = int(mujoco.mjtIntegrator.mjINT_EULER)
    LeanStepper(env.raw)  # the default configuration is accepted again
    robosuite_class = type(env.raw)

    def step_with_extra_work(self, action):
        return robosuite_class.step(self, action)

    env.raw.__class__ = type("CustomLift", (robosuite_class,), {"step": step_with_extra_work})
    with pytest.raises(LeanStepUnsupported, match="step is .*step_with_extra_work, whose work the lean step"):
        LeanStepper(env.raw)
    env.raw.__class__ = robosuite_class
    with pytest.raises(ValueError, match="7-d OSC_POSE"):
        env.lean_step(np.zeros(6))
