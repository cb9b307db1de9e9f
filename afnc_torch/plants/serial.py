"""Any serial arm from its URDF: batched rigid-body dynamics (RNEA, CRBA, forward dynamics) in torch.

    M(q) q'' + C(q, q') q' + g(q) + tau_f(q') = tau - tau_d                     (the arm's equation of motion)

which is eq. (1) of Gao & Er with n = 2, m = dof: F = -M^-1 (C q' + g + tau_f), G = M^-1, D = -M^-1 tau_d
(as eq. (25) is for the two-link arm). State (B, 2m) = [q, q'], batch first.

The model (:func:`~afnc_torch.plants.urdf.read_serial_chain`): the chain from ``base_link`` to ``tip_link``
with its revolute, continuous and prismatic joints as the degrees of freedom (axis and origin as written);
links on fixed joints are merged into their parent body, and the joints off the chain (fingers, a gripper
jaw) are held at zero with their links merged likewise. The base does not move; ``gravity`` is given in the
base link's frame.

Algorithms (Featherstone, *Rigid Body Dynamics Algorithms*, 2008), vectorised over the batch in
``rbd.py``: written elementwise on (B,) tensors (one value per arm), the model's constants (joint
placements, axes, shared inertias) folded in as Python floats, so that products with 0 and +-1 vanish and
each remaining operation is one contiguous kernel over the batch (about 1,300 for a Panda's forward
dynamics). Body coordinates; body inertias as (mass, first moment h = mass * centre, rotational inertia
about the body origin), which add when links are merged.

- ``inverse_dynamics``: the recursive Newton-Euler algorithm (RNEA), gravity as a base acceleration;
  ``bias(q, q')`` = C q' + g is the RNEA at q'' = 0, ``gravity_torque(q)`` = g(q) at q' = q'' = 0.
- ``mass_matrix``: the composite-rigid-body algorithm (CRBA), symmetric positive definite.
- ``acceleration``: forward dynamics q'' = M^-1 (tau - tau_d - C q' - g - tau_f) by an elementwise
  Cholesky factorisation of M.

Parameters: the URDF's inertias (buffers in ``dtype`` on ``device``), a payload (mass, centre, inertia at a
named link, shared or one per arm, changed between steps with :meth:`SerialArm.set_parameters`) and joint
friction tau_f = viscous * q' + coulomb * sign(q') (off by default). Each computation runs in the dtype and
on the device of its inputs (float32 or float64).

``step`` runs RK4 (default) or any integrator of ``INTEGRATORS``, always on tensors: with one set of
parameters the forward dynamics runs as straight-line ``out=`` tensor code generated from the kernels'
trace into a reused workspace (``SerialArm.tensor_codegen``,
``rbd_codegen.generate_batched_forward_dynamics``;
about 1,030 operations per stage on a Panda, 17x a Pinocchio RK4 loop at B = 16,384 float32), else the
kernels eagerly (about 1,300 small kernels per stage). At B = 1 a step costs milliseconds, and with 2
threads on a loaded machine each op can wait for the second thread; 1 thread is faster, as
``simulate``'s default. For one arm in a 1 kHz loop,
:meth:`SerialArm.float_functions` returns an RK4 step on Python floats, which ``simulate`` uses for one
arm (``float_backend``): by default, when Pinocchio is installed (``afnc-torch[pinocchio]``), each stage
delegated to Pinocchio's ABA (``pin.aba``) on a model built from this arm's own placements and inertias
(payload included), the faster; without Pinocchio the forward dynamics generated from the ``rbd``
kernels as straight-line Python on floats (``rbd_codegen``, :meth:`SerialArm.generated_dynamics`; 3.3-4.5x
a Pinocchio RK4 step on a Panda, 160x faster than the tensor step at B = 1; benchmarks/README.md). Both
float backends are in ``serial_float.py`` (this module gathers the arm's numbers and hands them over).
The input checks, the state split, q'' as the highest derivative and the kinetic energy are
``base.ArmSystem``'s (shared with ``TwoLinkArm``); the RK4 tableau is ``base.rk4``.

``TwoLinkArm`` stays the reference of eq. (25) (closed form, fused kernels); ``SerialArm`` on
``models/two_link.urdf`` equals it to 1e-12 (tests/test_serial_arm.py) and is the general path.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import Tensor

from . import rbd, rbd_codegen, serial_float
from .base import ArmSystem, TimeLike, rk4
from .urdf import JointLimits, SerialChainModel, read_serial_chain

__all__ = ["SerialArm", "ROBOTS", "robot_path"]

#: the buffers that may be shared or per arm (state dict entries)
_PER_ARM = ("payload_mass", "payload_com", "payload_inertia", "friction_viscous", "friction_coulomb")

_REPO_ROBOTS = Path(__file__).resolve().parents[2] / "models" / "robots"
_PACKAGE_ROBOTS = Path(__file__).resolve().parents[1] / "_models" / "robots"

#: the robots shipped in ``models/robots/`` (inertial-only URDFs): name -> (file, base link, tip link)
ROBOTS: dict[str, tuple[str, str, str]] = {
    "panda": ("panda.urdf", "panda_link0", "panda_hand_tcp"),
    "ur5": ("ur5.urdf", "world", "tool0"),
    "so101": ("so101.urdf", "base_link", "gripper_link"),
    "two_link": ("../two_link.urdf", "base_link", "end_effector"),
}


def robot_path(name: str) -> Path:
    """The URDF of a shipped robot (a key of ``ROBOTS``), from the source tree or the installed package."""
    if name not in ROBOTS:
        raise ValueError(f"unknown robot {name!r}; shipped robots: {sorted(ROBOTS)}")
    for folder in (_REPO_ROBOTS, _PACKAGE_ROBOTS):
        path = (folder / ROBOTS[name][0]).resolve()
        if path.is_file():
            return path
    raise FileNotFoundError(f"the URDF of {name!r} ({ROBOTS[name][0]}) is missing from {_REPO_ROBOTS}")


# ---- (..., 3) vectors, (..., 3, 3) matrices (parameters only; the kernels are in rbd) ------------------
def _rot(r: Tensor, x: Tensor) -> Tensor:
    """R x: (..., 3, 3), (..., 3) -> (..., 3)."""
    return (r * x.unsqueeze(-2)).sum(-1)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


class _Params:
    """The arm's constants for one dtype/device (a cache entry; rebuilt when a parameter changes): the
    elementwise model of ``rbd`` (floats; per-arm payload terms as (B,) tensors) and the friction."""

    def __init__(self, arm: SerialArm, dtype: torch.dtype, device: torch.device) -> None:
        mass, first, inertia = arm._body_inertias()
        m = arm.m
        if mass.dim() == 2:  # per arm (a payload): bodies equal across the batch stay constants
            same = [
                bool((mass[:, k] == mass[0, k]).all() and (first[:, k] == first[0, k]).all()
                     and (inertia[:, k] == inertia[0, k]).all())
                for k in range(m)
            ]  # fmt: skip
        else:
            same = [True] * m
        bm, bh, bi = [], [], []
        for k in range(m):
            if same[k]:  # shared: Python floats (constants folded into the kernels)
                mk, hk, ik = mass[..., k], first[..., k, :], inertia[..., k, :, :]
                if mass.dim() == 2:
                    mk, hk, ik = mk[0], hk[0], ik[0]
                bm.append(float(mk))
                bh.append(tuple(hk.tolist()))
                bi.append(tuple(tuple(row) for row in ik.tolist()))
            else:  # per arm: (B,) tensor terms, one contiguous row each
                mk = mass[:, k].to(dtype=dtype, device=device).contiguous()
                hk = first[:, k].to(dtype=dtype, device=device).t().contiguous()
                ik = inertia[:, k].to(dtype=dtype, device=device).permute(1, 2, 0).contiguous()
                bm.append(mk)
                bh.append(tuple(hk.unbind(0)))
                bi.append(tuple(tuple(ik[i].unbind(0)) for i in range(3)))
        self.model = rbd.Model(
            arm._prismatic,
            arm.joint_axes.tolist(),
            arm.joint_rotations.tolist(),
            arm.joint_positions.tolist(),
            bm,
            bh,
            bi,
            arm.gravity.tolist(),
        )
        self.viscous = arm.friction_viscous.to(dtype=dtype, device=device)
        self.coulomb = arm.friction_coulomb.to(dtype=dtype, device=device)
        self.friction = bool((arm.friction_viscous != 0).any() or (arm.friction_coulomb != 0).any())
        self.batched: rbd_codegen.BatchedDynamics | None | bool = False  # built on first use
        self.workspace: tuple[int, list[Tensor]] | None = None  # (B, registers), the latest batch size

    def batched_dynamics(self) -> rbd_codegen.BatchedDynamics | None:
        """The generated straight-line tensor forward dynamics (None: per-arm parameters, not traceable)."""
        if self.batched is False:
            self.batched = None
            if self.viscous.dim() == 1 and self.coulomb.dim() == 1:
                try:
                    self.batched = rbd_codegen.generate_batched_forward_dynamics(
                        self.model, self.viscous.double().tolist(), self.coulomb.double().tolist()
                    )
                except ValueError:
                    pass
        return self.batched

    def work(self, like: Tensor, registers: int) -> list[Tensor]:
        batch = like.shape[0]
        if self.workspace is None or self.workspace[0] != batch:
            self.workspace = (batch, [like.new_empty(batch) for _ in range(registers)])
        return self.workspace[1]


def _columns(x: Tensor) -> list[Tensor]:
    """(B, m) -> m contiguous (B,) rows."""
    return list(x.t().contiguous().unbind(0))


def _stack(terms: list, like: Tensor, dim: int = -1) -> Tensor:
    """Stack terms (floats or (B,) tensors) into a tensor along ``dim``."""
    batch = like.shape[0]
    terms = [rbd.force(t) for t in terms]
    return torch.stack(
        [t.expand(batch) if isinstance(t, Tensor) else like.new_full((batch,), t) for t in terms], dim
    )


class SerialArm(ArmSystem):
    """A serial arm built from a URDF: batched rigid-body dynamics (order n = 2, m = dof joints).

    Args:
        urdf: path of a URDF file, or the URDF text itself (a string starting with ``<``).
        base_link: the link the arm is mounted on (default: the URDF's root).
        tip_link: the last link of the chain (default: the only leaf below the base; a tree with several
            leaves needs it named).
        dtype, device: of the parameter buffers (computations follow their inputs).
        gravity: (3,) acceleration of gravity in the base link's frame (default (0, 0, -9.81)).
        payload: None, or a mapping with ``mass`` (float or (B,)), optional ``com`` ((3,) or (B, 3), in the
            link's frame, default 0), ``inertia`` (about the centre in the link's axes: (3, 3), (B, 3, 3),
            or (6,) / (B, 6) as (ixx, iyy, izz, ixy, ixz, iyz); default 0) and ``link`` (a link of the
            model, default the tip).
        friction: None, or a mapping with ``viscous`` and/or ``coulomb`` ((m,) or (B, m) each, >= 0):
            tau_f = viscous * q' + coulomb * sign(q').
        disturbance: optional model ``tau_d = disturbance(t, state)`` (B, m) used when ``step`` gets no
            ``tau_d``; D = -M^-1 tau_d.
        integrator: default integrator, a key of ``INTEGRATORS``.

    Attributes: ``joint_names`` (chain order), ``dof`` (= m), ``joint_types``, ``limits``
    (:class:`~afnc_torch.plants.urdf.JointLimits`: position lower/upper, velocity, effort, as read),
    ``base_link``, ``tip_link``, ``locked_joints`` (off the chain, held at zero), ``merged_links``.

    Shapes: q, qd, qdd, tau, tau_d (B, m); state (B, 2m) = [q, qd]; with per-arm payload or friction B
    must equal ``batch_size``.

    Raises:
        ValueError: a URDF that does not give a serial arm (see :mod:`~afnc_torch.plants.urdf`), or bad
            payload, friction or gravity; nothing is built.
    """

    order = 2

    def __init__(
        self,
        urdf: str | os.PathLike,
        base_link: str | None = None,
        tip_link: str | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        gravity=(0.0, 0.0, -9.81),
        payload: Mapping | None = None,
        friction: Mapping | None = None,
        disturbance: Callable | None = None,
        integrator: str = "rk4",
    ) -> None:
        super().__init__(integrator=integrator, disturbance=disturbance)
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        model = read_serial_chain(urdf, base_link, tip_link)
        self.model: SerialChainModel = model
        self.m = model.dof
        self.urdf = model.source
        self.joint_names = list(model.joint_names)
        self.joint_types = list(model.joint_types)
        self.limits: JointLimits = model.limits
        self.base_link, self.tip_link = model.base_link, model.tip_link
        self.locked_joints, self.merged_links = list(model.locked_joints), list(model.merged_links)
        self._prismatic = [t == "prismatic" for t in model.joint_types]
        dev = torch.device("cpu") if device is None else torch.device(device)
        g = torch.as_tensor(gravity, dtype=torch.float64)
        if g.shape != (3,) or not bool(torch.isfinite(g).all()):
            raise ValueError(f"gravity must be 3 finite numbers, got {gravity!r}")

        def buf(x) -> Tensor:
            return torch.as_tensor(x, dtype=torch.float64).to(dtype=dtype, device=dev)

        tensors = {
            "joint_axes": buf(model.axes), "joint_rotations": buf(model.rotations),
            "joint_positions": buf(model.positions), "link_mass": buf(model.mass),
            "link_first_moment": buf(model.first_moment), "link_inertia": buf(model.inertia),
            "gravity": buf(g),
        }  # fmt: skip
        zeros = torch.zeros(self.m, dtype=dtype, device=dev)
        values = {
            "payload_mass": torch.zeros((), dtype=dtype, device=dev),
            "payload_com": torch.zeros(3, dtype=dtype, device=dev),
            "payload_inertia": torch.zeros(3, 3, dtype=dtype, device=dev),
            "friction_viscous": zeros,
            "friction_coulomb": zeros.clone(),
        }
        link = self.tip_link
        if payload is not None:
            new, link = self._validated_payload(payload, values)
            values.update(new)
        if friction is not None:
            values.update(self._validated_friction(friction, values))
        self._check_batch(values)
        for name, value in tensors.items():  # the URDF's model (rebuilt from it, not saved)
            self.register_buffer(name, value, persistent=False)
        for name, value in values.items():
            self.register_buffer(name, value)
        self.payload_link = link
        self._cache: dict = {}

    # ---- construction helpers --------------------------------------------------------------------------
    @classmethod
    def from_name(cls, name: str, **kwargs) -> SerialArm:
        """A shipped robot by name (a key of ``ROBOTS``: panda, ur5, so101, two_link) with its base and
        tip; ``kwargs`` go to the constructor. Reads the URDF shipped with the package (nothing is
        downloaded)."""
        _, base, tip = ROBOTS[name] if name in ROBOTS else (None, None, None)
        path = robot_path(name)
        return cls(path, kwargs.pop("base_link", base), kwargs.pop("tip_link", tip), **kwargs)

    @property
    def dof(self) -> int:
        """m, the number of joints of the chain."""
        return self.m

    # ---- parameters ------------------------------------------------------------------------------------
    def _as_param(self, value, name: str, shapes: tuple[tuple[int, ...], ...], like: Tensor) -> Tensor:
        if isinstance(value, bool) or not isinstance(value, (int, float, list, tuple, Tensor)):
            raise TypeError(f"{name} must be a number, a sequence or a tensor, got {type(value).__name__}")
        try:
            t = torch.as_tensor(value, dtype=like.dtype).detach().to(device=like.device).clone()
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(f"{name}: {exc}") from None
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite")
        ok = any(t.shape == s or (t.dim() == len(s) + 1 and t.shape[1:] == s) for s in shapes)
        if not ok:
            want = " or ".join(f"{s} / (B, {', '.join(map(str, s))})".replace(", )", ")") for s in shapes)
            raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
        return t

    def _validated_payload(self, payload, current: dict) -> tuple[dict, str]:
        if not isinstance(payload, Mapping):
            raise TypeError(
                f"payload must be a mapping (mass, com, inertia, link), got {type(payload).__name__}"
            )
        unknown = set(payload) - {"mass", "com", "inertia", "link"}
        if unknown:
            raise ValueError(f"unknown payload field(s) {sorted(unknown)}; use mass, com, inertia, link")
        if "mass" not in payload:
            raise ValueError("payload needs a mass")
        link = payload.get("link", self.tip_link)
        if link not in self.model.link_frames or self.model.link_frames[link][0] < 0:
            movable = [k for k, v in self.model.link_frames.items() if v[0] >= 0]
            raise ValueError(f"payload link {link!r} is not a moving link of the arm; links: {movable}")
        like = current["payload_mass"]
        mass = self._as_param(payload["mass"], "payload mass", ((),), like)
        if not bool((mass >= 0).all()):
            raise ValueError(f"payload mass must be >= 0, got min {float(mass.min())}")
        com = self._as_param(payload.get("com", (0.0, 0.0, 0.0)), "payload com", ((3,),), like)
        inertia = self._as_param(payload.get("inertia", 0.0), "payload inertia", ((), (3, 3), (6,)), like)
        if inertia.shape[-1:] == (6,):
            ixx, iyy, izz, ixy, ixz, iyz = inertia.unbind(-1)
            inertia = torch.stack([torch.stack([ixx, ixy, ixz], -1), torch.stack([ixy, iyy, iyz], -1),
                                   torch.stack([ixz, iyz, izz], -1)], -2)  # fmt: skip
        elif inertia.dim() <= 1:
            inertia = inertia.reshape(-1, 1, 1) * torch.eye(3, dtype=like.dtype, device=like.device)
            inertia = inertia.squeeze(0) if inertia.shape[0] == 1 else inertia
        if not bool((inertia == inertia.transpose(-1, -2)).all()):
            raise ValueError("payload inertia must be symmetric")
        eig = torch.linalg.eigvalsh(inertia.to(torch.float64))
        if not bool((eig >= -1e-12 * eig.abs().amax(-1, keepdim=True).clamp_min(1.0)).all()):
            raise ValueError(
                f"payload inertia must be positive semi-definite, min eigenvalue {float(eig.min())}"
            )
        return {"payload_mass": mass, "payload_com": com, "payload_inertia": inertia}, link

    def _validated_friction(self, friction, current: dict) -> dict:
        if not isinstance(friction, Mapping):
            raise TypeError(f"friction must be a mapping (viscous, coulomb), got {type(friction).__name__}")
        unknown = set(friction) - {"viscous", "coulomb"}
        if unknown:
            raise ValueError(f"unknown friction field(s) {sorted(unknown)}; use viscous, coulomb")
        out = {}
        for key in ("viscous", "coulomb"):
            if key in friction:
                t = self._as_param(
                    friction[key], f"friction {key}", ((self.m,),), current["friction_viscous"]
                )
                if not bool((t >= 0).all()):
                    raise ValueError(f"friction {key} must be >= 0, got min {float(t.min())}")
                out[f"friction_{key}"] = t
        return out

    def _check_batch(self, values: dict) -> None:
        base_dims = {"payload_mass": 0, "payload_com": 1, "payload_inertia": 2, "friction_viscous": 1,
                     "friction_coulomb": 1}  # fmt: skip
        sizes = {k: v.shape[0] for k, v in values.items() if k in base_dims and v.dim() > base_dims[k]}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"per-arm payload and friction must share one batch size, got {sizes}")

    def set_parameters(self, *, payload=..., friction=..., gravity=...) -> SerialArm:
        """Replace the payload (a mapping as in the constructor, or None for none), the friction (a
        mapping; None: off) and/or gravity ((3,)); checked first, so a failed call changes nothing.
        Changes take effect at the next call (between steps). Returns self."""
        current = {name: getattr(self, name) for name in _PER_ARM}
        new: dict = {}
        link = self.payload_link
        like = self.link_mass
        if payload is None:
            new.update(
                payload_mass=like.new_zeros(()),
                payload_com=like.new_zeros(3),
                payload_inertia=like.new_zeros(3, 3),
            )
            link = self.tip_link
        elif payload is not ...:
            p, link = self._validated_payload(payload, current)
            new.update(p)
        if friction is None:
            new.update(friction_viscous=like.new_zeros(self.m), friction_coulomb=like.new_zeros(self.m))
        elif friction is not ...:
            new.update(self._validated_friction(friction, current))
        g = None
        if gravity is not ...:
            g = torch.as_tensor(gravity, dtype=torch.float64)
            if g.shape != (3,) or not bool(torch.isfinite(g).all()):
                raise ValueError(f"gravity must be 3 finite numbers, got {gravity!r}")
        self._check_batch({**current, **new})
        for name, value in new.items():
            setattr(self, name, value)
        if g is not None:
            self.gravity = g.to(dtype=self.gravity.dtype, device=self.gravity.device)
        self.payload_link = link
        self._cache.clear()
        return self

    @property
    def batch_size(self) -> int | None:
        """B of the per-arm payload or friction, or None when all parameters are shared."""
        for name, base in (("payload_mass", 0), ("payload_com", 1), ("payload_inertia", 2),
                           ("friction_viscous", 1), ("friction_coulomb", 1)):  # fmt: skip
            t = getattr(self, name)
            if t.dim() > base:
                return t.shape[0]
        return None

    def _body_inertias(self) -> tuple[Tensor, Tensor, Tensor]:
        """The bodies' (mass (.., m), first moment (.., m, 3), inertia about the origin (.., m, 3, 3)) with
        the payload merged in, .. = () or (B,)."""
        mass, first, inertia = self.link_mass, self.link_first_moment, self.link_inertia
        pm = self.payload_mass
        if not bool((pm != 0).any()) and not bool((self.payload_inertia != 0).any()):
            return mass, first, inertia
        k, r, p = self.model.link_frames[self.payload_link]
        r = torch.as_tensor(r, dtype=mass.dtype, device=mass.device)
        p = torch.as_tensor(p, dtype=mass.dtype, device=mass.device)
        c = _rot(r, self.payload_com) + p  # (.., 3) in the body frame
        ic = r @ self.payload_inertia @ r.T
        pm_ = pm.unsqueeze(-1)
        eye = torch.eye(3, dtype=mass.dtype, device=mass.device)
        io = ic + pm_.unsqueeze(-1) * (_dot(c, c)[..., None, None] * eye - c.unsqueeze(-1) * c.unsqueeze(-2))
        lead = torch.broadcast_shapes(pm.shape, c.shape[:-1], io.shape[:-2])
        mass = mass.expand(*lead, self.m).clone()
        first = first.expand(*lead, self.m, 3).clone()
        inertia = inertia.expand(*lead, self.m, 3, 3).clone()
        mass[..., k] += pm
        first[..., k, :] += pm_ * c
        inertia[..., k, :, :] += io
        return mass, first, inertia

    def _params(self, like: Tensor, batch: int) -> _Params:
        key = (like.dtype, like.device)
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = _Params(self, like.dtype, like.device)
        b = self.batch_size
        if b is not None and b != batch:
            raise ValueError(f"the arm has per-arm parameters for B = {b} arms, got a batch of {batch}")
        return hit

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # the payload and friction may change between shared and per-arm shapes: check the values (as
        # set_parameters does), resize the buffers before the copy; invalid values change nothing
        incoming = {
            n: state_dict[prefix + n] for n in _PER_ARM if isinstance(state_dict.get(prefix + n), Tensor)
        }
        current = {n: getattr(self, n) for n in _PER_ARM}
        extra = state_dict.get(prefix + "_extra_state")
        link = extra.get("payload_link", self.tip_link) if isinstance(extra, dict) else self.payload_link
        try:
            merged = {**current, **incoming}
            self._validated_payload(
                {"mass": merged["payload_mass"], "com": merged["payload_com"],
                 "inertia": merged["payload_inertia"], "link": link}, current)  # fmt: skip
            self._validated_friction(
                {"viscous": merged["friction_viscous"], "coulomb": merged["friction_coulomb"]}, current
            )
            self._check_batch(merged)
        except (ValueError, TypeError) as exc:
            error_msgs.append(f"SerialArm: {exc}")
            return
        for name, value in incoming.items():
            if value.shape != current[name].shape:
                c = current[name]
                setattr(self, name, torch.empty(value.shape, dtype=c.dtype, device=c.device))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self._cache.clear()

    def get_extra_state(self) -> dict:
        """The payload's link (saved in the state dict beside the payload buffers)."""
        return {"payload_link": self.payload_link}

    def set_extra_state(self, state) -> None:
        self.payload_link = state["payload_link"]  # (checked in _load_from_state_dict)

    def _apply(self, fn, recurse=True):
        self._cache.clear()
        return super()._apply(fn, recurse)

    # ---- kernels (no checks) ---------------------------------------------------------------------------
    def _kin(self, p: _Params, q: Tensor):
        # cos and sin of all joints in one call each (each call may open a parallel region)
        rows = q.t().contiguous()
        return rbd.kinematics(
            p.model, list(rows.unbind(0)), torch.cos(rows).unbind(0), torch.sin(rows).unbind(0)
        )

    def _rnea(self, p: _Params, q: Tensor, qd: Tensor | None, qdd: Tensor | None) -> Tensor:
        kin = self._kin(p, q)
        tau = rbd.rnea(
            p.model, kin, None if qd is None else _columns(qd), None if qdd is None else _columns(qdd)
        )
        return _stack(tau, q)

    def _crba(self, p: _Params, q: Tensor) -> Tensor:
        rows = rbd.crba(p.model, self._kin(p, q))
        return torch.stack([_stack(row, q) for row in rows], -2)

    def _friction(self, p: _Params, qd: Tensor) -> Tensor | None:
        if not p.friction:
            return None
        return p.viscous * qd + p.coulomb * torch.sign(qd)

    def _forward(self, p: _Params, q: Tensor, qd: Tensor, r: Tensor) -> Tensor:
        """q'' = M^-1 (r - C qd - g - tau_f) for r = tau - tau_d (no checks): RNEA at qdd = 0, CRBA and an
        elementwise Cholesky solve on (B,) terms."""
        gen = p.batched_dynamics() if self.tensor_codegen else None
        if gen is not None and not (q.requires_grad or qd.requires_grad or r.requires_grad):
            rows = q.t().contiguous()
            cos, sin = torch.cos(rows).unbind(0), torch.sin(rows).unbind(0)
            out = torch.empty((self.m, q.shape[0]), dtype=q.dtype, device=q.device)
            gen.fn(rows.unbind(0), _columns(qd), _columns(r), cos, sin, p.work(q, gen.registers),
                   out.unbind(0))  # fmt: skip
            return out.t().contiguous()
        fr = self._friction(p, qd)
        if fr is not None:
            r = r - fr
        md = p.model
        kin = self._kin(p, q)
        bias = rbd.rnea(md, kin, _columns(qd), None)
        rhs = [rbd.sub(rk, bk) for rk, bk in zip(_columns(r), bias)]
        return _stack(rbd.cholesky_solve(rbd.crba(md, kin), rhs), q)

    # ---- public dynamics -------------------------------------------------------------------------------
    def mass_matrix(self, q: Tensor) -> Tensor:
        """M(q) by the CRBA: (B, m) -> (B, m, m), symmetric positive definite."""
        self._check_joint("q", q)
        return self._crba(self._params(q, q.shape[0]), q)

    def bias(self, q: Tensor, qd: Tensor) -> Tensor:
        """C(q, qd) qd + g(q), Coriolis, centrifugal and gravity torques (RNEA at qdd = 0; no friction):
        (B, m), (B, m) -> (B, m)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        return self._rnea(self._params(q, q.shape[0]), q, qd, None)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """g(q), the joint torques that hold the arm still against gravity: (B, m) -> (B, m)."""
        self._check_joint("q", q)
        return self._rnea(self._params(q, q.shape[0]), q, None, None)

    def friction_torque(self, qd: Tensor) -> Tensor:
        """tau_f = viscous * qd + coulomb * sign(qd): (B, m) -> (B, m) (zeros when friction is off)."""
        self._check_joint("qd", qd)
        p = self._params(qd, qd.shape[0])
        fr = self._friction(p, qd)
        return torch.zeros_like(qd) if fr is None else fr

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor, tau_d: Tensor | None = None) -> Tensor:
        """tau = M(q) qdd + C(q, qd) qd + g(q) + tau_f(qd) + tau_d by the RNEA: (B, m) each -> (B, m)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        self._check_joint("qdd", qdd, q)
        p = self._params(q, q.shape[0])
        tau = self._rnea(p, q, qd, qdd)
        fr = self._friction(p, qd)
        if fr is not None:
            tau = tau + fr
        if tau_d is not None:
            tau = tau + self._check_joint("tau_d", tau_d, q)
        return tau

    def acceleration(self, q: Tensor, qd: Tensor, tau: Tensor, tau_d: Tensor | None = None) -> Tensor:
        """Forward dynamics q'' = M^-1 (tau - tau_d - C qd - g - tau_f): (B, m) each -> (B, m)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        self._check_joint("tau", tau, q)
        r = tau
        if tau_d is not None:
            r = tau - self._check_joint("tau_d", tau_d, q)
        return self._forward(self._params(q, q.shape[0]), q, qd, r)

    def potential_energy(self, q: Tensor) -> Tensor:
        """V = -sum_k m_k gravity . c_k(q), the centres c_k in the base frame (zero at the base origin):
        (B, m) -> (B,)."""
        self._check_joint("q", q)
        p = self._params(q, q.shape[0])
        return _stack([rbd.potential(p.model, self._kin(p, q))], q)[:, 0]

    def energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """T + V: (B, m), (B, m) -> (B,), conserved with tau = 0, no friction and no disturbance."""
        return self.kinetic_energy(q, qd) + self.potential_energy(q)

    # ---- companion form (eq. 1) ------------------------------------------------------------------------
    def F(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """F(z) = -M^-1 (C qd + g + tau_f): (B, 2m) -> (B, m)."""
        q, qd = self._split_state(state)
        return self.acceleration(q, qd, torch.zeros_like(q))

    def G(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """G(z) = M(q)^-1: (B, 2m) -> (B, m, m)."""
        q, _ = self._split_state(state)
        return torch.cholesky_inverse(torch.linalg.cholesky(self.mass_matrix(q)))

    def D(self, state: Tensor, tau_d: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """D = -M(q)^-1 tau_d: (B, 2m), (B, m) -> (B, m)."""
        q, _ = self._split_state(state)
        chol = torch.linalg.cholesky(self.mass_matrix(q))
        return -torch.cholesky_solve(tau_d.unsqueeze(-1), chol).squeeze(-1)

    # ---- stepping --------------------------------------------------------------------------------------
    def step(
        self,
        state: Tensor,
        u: Tensor,
        t: TimeLike,
        dt: TimeLike,
        tau_d: Tensor | None = None,
        *,
        method: str | None = None,
    ) -> Tensor:
        """Advance B arms by one step: (B, 2m) -> (B, 2m).

        Args:
            state: (B, 2m) = [q, qd].
            u: joint torques tau (B, m) (or (m,)), held over the step.
            t: time at the start of the step, float or (B,).
            dt: positive step, float or (B,).
            tau_d: disturbance torque (B, m) held over the step; None uses the ``disturbance`` model at the
                stage times (no model: none).
            method: integrator name (default ``self.integrator``).

        RK4 (``base.rk4``) runs here with the inputs checked once and the parameters looked up once (the
        arithmetic of ``rk4_step``, tested equal).
        """
        name = self.integrator if method is None else method
        fn = self._integrator(name)
        batch, u, tau_d, t, dt = self._step_inputs(state, u, tau_d, t, dt, "tau_d")
        p = self._params(state, batch)
        if name != "rk4":
            return fn(self, state, u, t, dt, tau_d)
        m = self.m

        def deriv(x: Tensor, tt) -> Tensor:
            w = tau_d if tau_d is not None else self.disturbance_input(tt, x)
            r = u if w is None else u - w
            return torch.cat([x[:, m:], self._forward(p, x[:, :m], x[:, m:], r)], dim=-1)

        return rk4(deriv, state, t, dt)

    #: whether the batched forward dynamics (``acceleration``, ``F``, ``step``) runs as straight-line tensor
    #: code generated from the ``rbd`` kernels' trace (``rbd_codegen.generate_batched_forward_dynamics``:
    #: one ``out=`` operation per recorded term into a reused workspace, ~2.3x faster per call on a Panda at
    #: B = 16,384) when the arm has one set of parameters and no input needs a gradient; False always runs
    #: the kernels eagerly (the reference; per-arm payload or friction always does). The workspace
    #: belongs to the arm: one arm stepped from two Python threads at once would share it, so give each
    #: thread its own arm (``copy.deepcopy``) or set this False there.
    tensor_codegen: bool = True

    # ---- single-arm float path (generated code, or Pinocchio) -------------------------------------------
    #: which single-arm float path :meth:`float_functions` returns: ``"auto"`` (Pinocchio's ABA when
    #: Pinocchio is installed, being the faster: 3-4x the generated code's speed on a Panda; else the
    #: generated code), ``"generated"`` (always the code generated from the ``rbd`` kernels) or
    #: ``"pinocchio"`` (always Pinocchio; without it ``supports_float_path()`` is False). Set it on an
    #: instance (``arm.float_backend = "generated"``) or pass ``float_backend=`` to :meth:`float_functions`.
    float_backend: str = "auto"

    def _float_backend(self, backend: str | None = None) -> str:
        """The float path chosen: "generated" or "pinocchio" (ValueError for an unknown name)."""
        return serial_float.backend_name(self.float_backend if backend is None else backend)

    def supports_float_path(self) -> bool:
        """Whether :meth:`float_functions` applies: RK4, one set of parameters (unbatched or B = 1), no
        disturbance model or a state-independent one with ``float_terms``, and with ``float_backend =
        "pinocchio"`` Pinocchio installed (the generated path needs nothing beyond the core install)."""
        model = self.disturbance
        if self.float_backend == "pinocchio" and not serial_float.has_pinocchio():
            return False
        return (
            self.integrator == "rk4"
            and self.batch_size in (None, 1)
            and (
                model is None
                or (getattr(model, "depends_on_state", True) is False and hasattr(model, "float_terms"))
            )
        )

    def generated_dynamics(self) -> rbd_codegen.GeneratedDynamics:
        """This arm's forward dynamics as generated Python on floats (see ``rbd_codegen``): ``.acc(q, qd,
        r)`` -> q'' (m floats each; r = tau - tau_d), ``.source``, ``.operations``, ``.seconds`` (the time
        it took to generate). Built on the first call and cached (payload and friction included) until
        :meth:`set_parameters`, a state-dict load or a move. Needs one set of parameters (B in (None, 1))."""
        hit = self._cache.get("float_generated")
        if hit is None:
            if self.batch_size not in (None, 1):
                raise ValueError("the generated float path needs one set of parameters (B in (None, 1))")
            p = _Params(self, torch.float64, torch.device("cpu"))
            hit = rbd_codegen.generate_forward_dynamics(
                p.model, p.viscous.double().reshape(-1, self.m)[0].tolist(),
                p.coulomb.double().reshape(-1, self.m)[0].tolist(),
            )  # fmt: skip
            self._cache["float_generated"] = hit
        return hit

    def pinocchio_model(self):
        """A Pinocchio model (``pin.Model``) of this arm built from its own joint placements and body
        inertias (payload included; one set of parameters), with ``gravity``
        (:func:`~afnc_torch.plants.serial_float.pinocchio_model`). Needs Pinocchio."""
        import pinocchio  # noqa: F401 - (ImportError first, then the batch check)

        if self.batch_size not in (None, 1):
            raise ValueError("a Pinocchio model needs one set of parameters (B in (None, 1))")
        mass, first, inertia = (
            x.detach().to(dtype=torch.float64, device="cpu") for x in self._body_inertias()
        )
        mass, first, inertia = (
            mass.reshape(-1, self.m)[0].numpy(),
            first.reshape(-1, self.m, 3)[0].numpy(),
            inertia.reshape(-1, self.m, 3, 3)[0].numpy(),
        )
        return serial_float.pinocchio_model(
            *(x.detach().double().cpu().numpy() for x in (self.joint_axes, self.joint_rotations,
                                                          self.joint_positions)),
            self._prismatic, self.joint_names, mass, first, inertia,
            self.gravity.detach().double().cpu().numpy(),
        )  # fmt: skip

    def float_functions(self, *, float_backend: str | None = None) -> tuple[Callable, Callable]:
        """``(step, acceleration)`` for one arm on Python floats (lists), float64 RK4:

            step(state, u, t, dt) -> state'      state [q, qd] (2m), u [tau] (m) held over the step
            acceleration(state, u, t) -> qdd (m)

        ``float_backend`` (default the attribute ``float_backend``, "auto"): "pinocchio" runs Pinocchio's ABA
        per stage on :meth:`pinocchio_model` (the default when Pinocchio is installed: the faster),
        "generated" the code :meth:`generated_dynamics` generates from the ``rbd`` kernels (no dependency;
        within 3e-14 relative of the tensor path; the default without Pinocchio). The parameters and the
        disturbance model are read now; ``step`` raises ValueError on NaN or inf.

        Raises:
            ValueError: a plant without the float path (see :meth:`supports_float_path`), or an unknown
                ``float_backend``.
        """
        backend = self._float_backend(float_backend)
        if not self.supports_float_path() or (
            backend == "pinocchio" and self._float_backend("auto") != "pinocchio"
        ):
            raise ValueError(
                "the float path needs RK4, unbatched parameters and no disturbance or a state-independent "
                "Disturbance (float_backend 'pinocchio': Pinocchio installed, afnc-torch[pinocchio])"
            )
        terms = None if self.disturbance is None else list(self.disturbance.float_terms())
        if backend == "generated":
            return serial_float.generated_functions(self.generated_dynamics().acc, self.m, terms)
        model = self.pinocchio_model()
        viscous, coulomb = (x.detach().double().cpu().reshape(-1, self.m)[0].numpy()
                            for x in (self.friction_viscous, self.friction_coulomb))
        return serial_float.pinocchio_functions(model, self.m, viscous, coulomb, terms)

    def extra_repr(self) -> str:
        return (
            f"urdf={os.path.basename(self.urdf)!r}, base={self.base_link!r}, tip={self.tip_link!r}, "
            f"dof={self.m}, batch_size={self.batch_size}, integrator={self.integrator!r}"
        )
