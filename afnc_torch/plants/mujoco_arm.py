"""MuJoCo as the plant (``--plant mujoco``, issue 22): the arm of a :class:`~afnc_torch.plants.SerialArm`
compiled by MuJoCo from the same URDF and stepped by MuJoCo. Needs ``mujoco`` (``afnc-torch[mujoco]``).

The URDF text is compiled as the SerialArm reads it: the joints off the chain (fingers, a gripper jaw) are
made fixed before compiling, so MuJoCo fuses their links into their parents (``fusestatic``) as SerialArm
merges them; the payload is a point-mass link on a fixed joint at the tip link's origin, fused likewise;
joint armature, damping and friction loss are set to 0 after compiling and constraints (joint limits)
are disabled, as in tests/test_serial_mujoco.py, where ``mj_fullM`` and ``mj_inverse`` agree with
SerialArm to 1e-8. The integrator is MuJoCo's own RK4 (``mjINT_RK4``) at the control rate: one
``mj_step`` of ``timestep = dt`` per control step, with ``qfrc_applied = tau - tau_d(t + dt / 2)`` held over
the step (SerialArm's RK4 evaluates tau_d at its stages, whose weighted mean is the midpoint value to
O(dt^2); held at t instead, the SO-101's light wrist moved 0.08 rad/s apart from SerialArm's RK4 in one
step). Without a disturbance one step equals SerialArm's RK4 (Pinocchio's ABA) to 1e-12.

Each call of :meth:`MujocoArm.float_functions` (one per ``simulate`` run) makes a fresh ``MjData``: no
process state leaks between runs or tasks.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = ["MujocoArm"]


class MujocoArm:
    """The plant interface :func:`~afnc_torch.simulate` drives, stepped by MuJoCo.

    Args:
        arm: the :class:`~afnc_torch.plants.SerialArm` (its URDF text, chain, payload mass at the tip and
            disturbance model are used; its torch dynamics stay the controller's business).
        payload: kg, a point mass at the tip link's origin (default: none).
        disturbance: tau_d(t) (a :class:`~afnc_torch.trajectories.Disturbance` or None).

    ``step(state, tau, t, dt)`` and ``acceleration(q, qd, tau, tau_d)`` take (B, 2m) / (B, m) float64
    tensors (one arm after the other); ``float_functions()`` the single-arm float path.
    ``inverse_dynamics`` is the torch SerialArm's with the same payload (the exact-model row's model).
    """

    order = 2

    def __init__(self, arm, *, payload: float = 0.0, disturbance=None) -> None:
        try:
            import mujoco
        except ImportError:  # pragma: no cover - the extra is missing
            raise ImportError("--plant mujoco needs mujoco (pip install 'afnc-torch[mujoco]')") from None
        self._mj = mujoco
        self.arm = arm
        self.m = arm.dof
        self.disturbance = disturbance
        self.payload = float(payload)
        self.model = self._compile(arm, self.payload)
        self._qadr = [int(self.model.joint(j).qposadr[0]) for j in arm.joint_names]
        self._vadr = [int(self.model.joint(j).dofadr[0]) for j in arm.joint_names]
        if self.model.nv != self.m:
            raise ValueError(f"MuJoCo compiled {self.model.nv} dofs, the chain has {self.m}")

    @property
    def state_dim(self) -> int:
        return 2 * self.m

    def _compile(self, arm, payload: float):
        from pathlib import Path

        if not Path(arm.urdf).is_file():
            raise ValueError("--plant mujoco needs the arm's URDF as a file (SerialArm read it from text)")
        root = ET.fromstring(Path(arm.urdf).read_text())
        locked = set(arm.locked_joints)
        for j in root.iter("joint"):
            if j.get("name") in locked:
                j.set("type", "fixed")
                for tag in ("axis", "limit", "dynamics", "mimic"):
                    for c in j.findall(tag):
                        j.remove(c)
        if payload:
            link = ET.SubElement(root, "link", name="afnc_payload")
            inertial = ET.SubElement(link, "inertial")
            ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=repr(payload))
            ET.SubElement(inertial, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")
            joint = ET.SubElement(root, "joint", name="afnc_payload_joint", type="fixed")
            ET.SubElement(joint, "parent", link=arm.tip_link)
            ET.SubElement(joint, "child", link="afnc_payload")
            ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
        mj = self._mj
        model = mj.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
        model.dof_damping[:] = 0.0
        model.dof_armature[:] = 0.0
        model.dof_frictionloss[:] = 0.0
        model.opt.disableflags |= mj.mjtDisableBit.mjDSBL_CONSTRAINT
        model.opt.integrator = mj.mjtIntegrator.mjINT_RK4
        model.opt.gravity[:] = arm.gravity.detach().double().cpu().numpy()
        return model

    def disturbance_input(self, t, state: Tensor) -> Tensor | None:
        return None if self.disturbance is None else self.disturbance(t, state)

    def supports_float_path(self) -> bool:
        return self.disturbance is None or hasattr(self.disturbance, "float_terms")

    def inverse_dynamics(self, q, qd, qdd, tau_d=None):
        """The torch SerialArm's RNEA with this plant's payload (what MuJoCo's mj_inverse gives, to 1e-8)."""
        arm = self.arm
        if self.payload and float(arm.payload_mass) != self.payload:
            arm.set_parameters(payload={"mass": self.payload})
        return arm.inverse_dynamics(q, qd, qdd, tau_d)

    def float_functions(self) -> tuple[Callable, Callable]:
        """``(step, acceleration)`` on Python floats, on a fresh ``MjData`` (see the module doc)."""
        mj = self._mj
        model = self.model
        data = mj.MjData(model)
        m, qadr, vadr = self.m, self._qadr, self._vadr
        terms = None if self.disturbance is None else list(self.disturbance.float_terms())
        sin, isfinite = math.sin, math.isfinite

        def load(state, u, t):
            data.qpos[qadr] = state[:m]
            data.qvel[vadr] = state[m:]
            f = np.asarray(u, dtype=float)
            if terms is not None:
                f = f - np.array([a * sin(w * t + p) for a, w, p in terms])
            data.qfrc_applied[vadr] = f

        def step(state, u, t, dt):
            if not all(map(isfinite, state)) or not all(map(isfinite, u)):
                raise ValueError("state or u contains NaN or infinite values")
            model.opt.timestep = dt
            data.time = t
            load(state, u, t + 0.5 * dt)  # tau_d at the step's midpoint (see the module doc)
            mj.mj_step(model, data)
            return data.qpos[qadr].tolist() + data.qvel[vadr].tolist()

        def acceleration(state, u, t):
            load(state, u, t)
            mj.mj_forward(model, data)
            return data.qacc[vadr].tolist()

        return step, acceleration

    def step(self, state: Tensor, tau: Tensor, t: float = 0.0, dt: float = 0.001, tau_d=None) -> Tensor:
        step, _ = self._tensor_functions()
        rows = [step(s, u, float(t), float(dt)) for s, u in zip(state.tolist(), tau.tolist())]
        return torch.tensor(rows, dtype=state.dtype)

    def acceleration(self, q: Tensor, qd: Tensor, tau: Tensor, tau_d: Tensor | None = None) -> Tensor:
        _, acc = self._tensor_functions(disturbance=False)
        r = tau if tau_d is None else tau - tau_d
        rows = [acc(a + b, u, 0.0) for a, b, u in zip(q.tolist(), qd.tolist(), r.tolist())]
        return torch.tensor(rows, dtype=q.dtype)

    def _tensor_functions(self, disturbance: bool = True):
        key = "_tf" if disturbance else "_tf0"
        fns = getattr(self, key, None)
        if fns is None:
            if disturbance:
                fns = self.float_functions()
            else:
                saved, self.disturbance = self.disturbance, None
                try:
                    fns = self.float_functions()
                finally:
                    self.disturbance = saved
            setattr(self, key, fns)
        return fns
