"""Shared by the SerialArm tests: random states and a random URDF chain (revolute, continuous,
prismatic and fixed joints with rotated origins, rotated inertials and an off-chain branch)."""

import math

import numpy as np
import torch

ROBOT_NAMES = ["panda", "ur5", "so101", "two_link"]

#: the parameter settings the fast paths are checked under (the friction per joint: see arm_setting)
ARM_SETTINGS = {
    "plain": {},
    "payload": {"payload": {"mass": 1.3, "com": [0.02, -0.01, 0.05],
                            "inertia": [0.01, 0.02, 0.015, 0.001, 0.0, -0.002]}},
    "friction": {"friction": {"viscous": 0.4, "coulomb": 0.7}},
}  # fmt: skip


def serial_arm(name: str, **kwargs):
    """A shipped robot by name, or "chain": the random 3-joint chain of :func:`random_chain_urdf`."""
    from afnc_torch.plants import SerialArm

    if name == "chain":
        return SerialArm(random_chain_urdf(3), tip_link="tool", **kwargs)
    return SerialArm.from_name(name, **kwargs)


def arm_setting(name: str, setting: str) -> dict:
    """The keyword arguments of ARM_SETTINGS[setting] for arm ``name``, friction different per joint."""
    kwargs = dict(ARM_SETTINGS[setting])
    if "friction" in kwargs:
        m = serial_arm(name).dof
        kwargs["friction"] = {k: [v * (1 + 0.1 * j) for j in range(m)] for k, v in kwargs["friction"].items()}
    return kwargs


def float_and_tensor_runs(arm, duration: float) -> list:
    """simulate's records of PD + the arm's exact inverse dynamics on a 0.3 rad, 0.5 Hz path: the float
    path first, then the tensor path (duration one trial, dt = 1 ms)."""
    from afnc_torch import SumOfSines, simulate
    from afnc_torch.control import InverseDynamicsController

    m = arm.dof
    gains = torch.cat([torch.eye(m) * 100.0, torch.eye(m) * 20.0], 1).double()
    trajectory = SumOfSines(amplitude=0.3 * torch.ones(1, m, dtype=torch.float64), frequency=0.5, phase=0.0)
    records = []
    for float_path in (True, False):
        controller = InverseDynamicsController(lambda q, qd, qdd, t: arm.inverse_dynamics(q, qd, qdd),
                                               gains, pd="torque")  # fmt: skip
        records.append(simulate(arm, controller, trajectory, duration, 1e-3, trial_length=duration,
                                float_path=float_path))  # fmt: skip
    return records


def random_states(arm, batch: int, seed: int = 0, dtype=torch.float64, speed: float = 2.0):
    """(q, qd, qdd, tau) (B, m) each: q inside the joint limits (within +-pi where unlimited)."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([max(v, -math.pi) for v in arm.limits.lower], dtype=torch.float64)
    hi = torch.tensor([min(v, math.pi) for v in arm.limits.upper], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(batch, arm.dof, generator=g, dtype=torch.float64)
    qd = speed * (2 * torch.rand(batch, arm.dof, generator=g, dtype=torch.float64) - 1)
    qdd = 5.0 * torch.randn(batch, arm.dof, generator=g, dtype=torch.float64)
    tau = 5.0 * torch.randn(batch, arm.dof, generator=g, dtype=torch.float64)
    return tuple(x.to(dtype) for x in (q, qd, qdd, tau))


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in x)


def random_chain_urdf(seed: int = 0) -> str:
    """A 5-dof chain base -> l1 .. tip: revolute, prismatic, continuous, (fixed), revolute, prismatic;
    an off-chain revolute branch 'finger' on l3 and a massless fixed 'tool' frame at the tip."""
    rng = np.random.default_rng(seed)

    def inertial():
        a = rng.normal(size=(3, 3))
        inertia = a @ a.T * 0.05 + 0.01 * np.eye(3)
        i = [repr(float(inertia[a, b])) for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
        return (
            f'<inertial><origin xyz="{_f(rng.uniform(-0.2, 0.2, 3))}" rpy="{_f(rng.uniform(-3, 3, 3))}"/>'
            f'<mass value="{float(rng.uniform(0.5, 3.0))!r}"/><inertia ixx="{i[0]}" ixy="{i[1]}" '
            f'ixz="{i[2]}" iyy="{i[3]}" iyz="{i[4]}" izz="{i[5]}"/></inertial>'
        )

    def axis():
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    def joint(name, kind, parent, child, limits=True):
        lim = '<limit lower="-2.0" upper="2.0" effort="50" velocity="3"/>' if limits else ""
        ax = f'<axis xyz="{_f(axis())}"/>' if kind != "fixed" else ""
        return (
            f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{_f(rng.uniform(-0.4, 0.4, 3))}" rpy="{_f(rng.uniform(-3, 3, 3))}"/>'
            f"{ax}{lim}</joint>"
        )

    links = ["base", "l1", "l2", "l3", "l3b", "l4", "l5", "finger", "tool"]
    body = "".join(f'<link name="{n}">{inertial() if n not in ("tool",) else ""}</link>' for n in links)
    joints = [
        joint("j1", "revolute", "base", "l1"),
        joint("j2", "prismatic", "l1", "l2"),
        joint("j3", "continuous", "l2", "l3", limits=False),
        joint("j3_fixed", "fixed", "l3", "l3b", limits=False),
        joint("j4", "revolute", "l3b", "l4"),
        joint("j5", "prismatic", "l4", "l5"),
        joint("finger_joint", "revolute", "l3", "finger"),
        joint("tool_joint", "fixed", "l5", "tool", limits=False),
    ]
    return f'<?xml version="1.0"?><robot name="random_chain">{body}{"".join(joints)}</robot>'
