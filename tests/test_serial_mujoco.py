"""SerialArm against MuJoCo (an independent engine): the same URDF compiled by MuJoCo (the shipped files
have no meshes or collision geometry), ``mj_fullM`` and ``mj_inverse`` at 100 random states per robot, to
1e-8 relative.

How the models were matched: MuJoCo's bodies are the URDF links (child frames of the joints, as ours);
fixed joints are fused (``fusestatic``), which merges inertias as we do; the joint armature, damping and
friction loss are set to 0 after compiling (MuJoCo reads the URDF's <dynamics damping friction> into
them); constraints (joint limits) are disabled so that ``qfrc_inverse`` holds M qdd + C qd + g only;
gravity is MuJoCo's default (0, 0, -9.81) in the world frame, our default in the base frame (the root
link, fixed to MuJoCo's world). The joints off the chain (Panda's fingers, the SO-101's jaw) are MuJoCo
dofs held at qpos = qvel = qacc = 0, and the chain's block of M and of qfrc_inverse is compared.
"""

import numpy as np
import pytest

from afnc_torch import SerialArm
from afnc_torch.plants import robot_path

from .serial_helpers import ROBOT_NAMES, random_states

mujoco = pytest.importorskip("mujoco")

RTOL = 1e-8


def full_mass(model, data) -> np.ndarray:
    out = np.zeros((model.nv, model.nv))
    try:  # MuJoCo >= 3.3: mj_fullM(m, d, dst)
        mujoco.mj_fullM(model, data, out)
    except TypeError:  # earlier: mj_fullM(m, dst, qM)
        mujoco.mj_fullM(model, out, data.qM)
    return out


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_mass_matrix_and_inverse_dynamics_match_mujoco(name):
    arm = SerialArm.from_name(name)
    model = mujoco.MjModel.from_xml_string(robot_path(name).read_text())
    model.dof_damping[:] = 0.0
    model.dof_armature[:] = 0.0
    model.dof_frictionloss[:] = 0.0
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    np.testing.assert_array_equal(model.opt.gravity, arm.gravity.numpy())
    data = mujoco.MjData(model)
    qadr = [int(model.joint(j).qposadr[0]) for j in arm.joint_names]
    vadr = [int(model.joint(j).dofadr[0]) for j in arm.joint_names]
    assert model.nv == arm.dof + len(arm.locked_joints)
    q, qd, qdd, _ = random_states(arm, 100, seed=20)
    mass = arm.mass_matrix(q).numpy()
    tau = arm.inverse_dynamics(q, qd, qdd).numpy()
    worst_m = worst_tau = 0.0
    for i in range(100):
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qacc[:] = 0.0
        data.qpos[qadr], data.qvel[vadr], data.qacc[vadr] = q[i].numpy(), qd[i].numpy(), qdd[i].numpy()
        mujoco.mj_inverse(model, data)
        ref_m = full_mass(model, data)[np.ix_(vadr, vadr)]
        ref_tau = data.qfrc_inverse[vadr]
        worst_m = max(worst_m, np.abs(mass[i] - ref_m).max() / np.abs(ref_m).max())
        worst_tau = max(worst_tau, np.abs(tau[i] - ref_tau).max() / np.abs(ref_tau).max())
    assert worst_m < RTOL and worst_tau < RTOL, (worst_m, worst_tau)
