"""The two-link planar manipulator of eq. (25), batched, with parameters read from ``models/two_link.urdf``.

    q'' = -M(q)^-1 Q(q, q') + M(q)^-1 tau - M(q)^-1 tau_d                                    (25)

    M11 = a1 + 2 a3 cos q2 + 2 a4 sin q2,   M12 = M21 = a2 + a3 cos q2 + a4 sin q2,   M22 = a2
    Q1 = -h q2' (2 q1' + q2'),   Q2 = h q1'^2,   h = a3 sin q2 - a4 cos q2
    a1 = I1 + m1 lc1^2 + Ie + me lce^2 + me l1^2,  a2 = Ie + me lce^2,
    a3 = me l1 lce cos(delta_e),  a4 = me l1 lce sin(delta_e)

A horizontal arm: no gravity term (as in the paper). In companion form (eq. 1, n = 2, m = 2):
F = -M^-1 Q, G = M^-1, D = -M^-1 tau_d. State (B, 4) = [q1, q2, qd1, qd2], batch first.

Parameters (paper's names, SI units, delta_e in radians) are buffers of shape () (shared by all arms) or
(B,) (one value per arm, for Monte Carlo): ``m1, lc1, I1`` (link 1), ``me, lce, delta_e, Ie`` (link 2 with
its payload), ``l1`` (joint-2 offset, geometry: read from the URDF only). ``coefficients`` (4,) or (4, B)
holds a1..a4 (a non-persistent buffer, recomputed from the others on every change and load). Buffers are
float64; each computation runs in the dtype and on the device of its inputs.

Geometry and inertia come from the URDF through pytorch-kinematics' parser
(``pytorch_kinematics.urdf_parser_py.urdf.URDF``, which ``pk.build_chain_from_urdf`` uses): the chain object
``build_chain_from_urdf`` returns drops the ``<inertial>`` data, so masses, centres of mass and inertias are
read from the parsed URDF object of the same parser. End-effector position and Jacobian come from the
pytorch-kinematics chain of the same file (built lazily; importing pytorch-kinematics costs about 1 s).

``step`` advances the arm with the integrator registry of ``base.py``. For ``"rk4"`` without autograd it
runs a fused kernel of ``two_link_kernels.py``: for one arm a scalar Python path (``rk4_scalar``, about
15-30 microseconds per step), for many arms in-place operations on preallocated contiguous buffers
(``rk4_fused``; the scratch space ``_workspace``, not state) in cache-sized chunks, with the closed-form
2x2 solve. Both compute the same RK4 as ``rk4_step`` (tested equal); with gradients enabled and a tensor
requiring grad, or a state-dependent disturbance model, ``step`` uses the generic, differentiable
``rk4_step``. ``float_functions()`` returns the same RK4 step and acceleration for one arm on Python
floats (no tensors in or out, ~4 us per step), which ``simulate``'s single-plant float path uses. This
module is the reference (eq. 25, its parameters, the tensor dynamics); the fast paths are the kernels
module's functions, handed the arm's coefficients.

Memory layout: for B > 1 the fused ``step`` returns the (B, 4) state as the transpose of a (4, B) block
(column-major, ``state.stride() == (1, B)``): the shape and indexing are batch first as everywhere, but
``.view`` needs ``.contiguous()`` first (``.reshape`` works). Feeding it back into ``step`` saves the column
copies; row-major states are accepted as well. To record states cheaply, store ``state.t()`` (a contiguous
(4, B) view) rather than copying into a row-major (B, 4) buffer. The scratch buffers make concurrent
``step`` calls on one instance from several threads unsafe (use one arm per thread).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor

from . import two_link_kernels as kernels
from .base import ArmSystem, TimeLike

__all__ = ["TwoLinkArm", "ArmParameters", "read_two_link_urdf", "arm_coefficients", "DEFAULT_URDF"]

# models/two_link.urdf is the one source; afnc_torch/_models/two_link.urdf is a symbolic link to it, so
# that a wheel (non-editable install) ships the same file inside the package.
_REPO_URDF = Path(__file__).resolve().parents[2] / "models" / "two_link.urdf"
_PACKAGE_URDF = Path(__file__).resolve().parents[1] / "_models" / "two_link.urdf"
DEFAULT_URDF = _REPO_URDF if _REPO_URDF.is_file() else _PACKAGE_URDF

#: the link names the URDF must contain (base -> joint1 -> link1 -> joint2 -> link2 -> tool -> end_effector)
LINK_NAMES = ("base_link", "link1", "link2", "end_effector")
#: parameters that may be overridden per arm (all but the joint-2 offset l1, which is geometry)
OVERRIDABLE = ("m1", "lc1", "I1", "me", "lce", "delta_e", "Ie")
_POSITIVE = ("m1", "lc1", "I1", "me", "lce", "Ie", "l1")
_PARAM_NAMES = ("m1", "l1", "lc1", "I1", "me", "lce", "delta_e", "Ie")


@dataclass(frozen=True)
class ArmParameters:
    """Physical parameters of eq. (25) as read from the URDF (floats, SI units, delta_e in radians).

    ``l2`` is the distance from joint 2 to the end-effector frame (kinematics only).
    """

    m1: float
    l1: float
    lc1: float
    I1: float  # noqa: N815 - the paper's name
    me: float
    lce: float
    delta_e: float
    Ie: float  # noqa: N815 - the paper's name
    l2: float

    def coefficients(self) -> tuple[float, float, float, float]:
        """a1..a4 of eq. (25), the paper's formulas."""
        return arm_coefficients(self.m1, self.l1, self.lc1, self.I1, self.me, self.lce, self.delta_e, self.Ie)


def arm_coefficients(m1, l1, lc1, I1, me, lce, delta_e, Ie):  # noqa: N803 - the paper's names
    """a1..a4 of eq. (25) from the physical parameters (floats or broadcastable tensors)."""
    cos = torch.cos if isinstance(delta_e, Tensor) else math.cos
    sin = torch.sin if isinstance(delta_e, Tensor) else math.sin
    a1 = I1 + m1 * lc1**2 + Ie + me * lce**2 + me * l1**2
    a2 = Ie + me * lce**2
    a3 = me * l1 * lce * cos(delta_e)
    a4 = me * l1 * lce * sin(delta_e)
    return a1, a2, a3, a4


def _rpy_matrix(rpy) -> list[list[float]]:
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def read_two_link_urdf(path: str | os.PathLike | None = None) -> ArmParameters:
    """Read the arm's parameters from a URDF file with pytorch-kinematics' URDF parser.

    Expects links ``base_link, link1, link2, end_effector``; revolute (or continuous) joints base_link->link1
    and link1->link2 about +z with joint 2 offset along link 1's x axis; a fixed joint link2->end_effector;
    ``<inertial>`` on link1 and link2 with positive mass and positive definite inertia. The centroidal
    inertia about z is read in the link frame (the ``<inertial>`` rpy rotation applied). Link 2's centre of
    mass at (x, y) gives lce = hypot(x, y) and delta_e = -atan2(y, x) (clockwise from link 2's axis).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file does not describe the expected two-link arm (names the problem).
    """
    path = Path(DEFAULT_URDF if path is None else path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    return _read_urdf_cached(str(path), path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=16)
def _read_urdf_cached(path: str, _mtime: int) -> ArmParameters:
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    text = Path(path).read_text()
    try:
        robot = URDF.from_xml_string(text)
    except Exception as exc:  # the parser raises assorted types on malformed XML
        raise ValueError(f"{path}: not a readable URDF ({exc})") from exc
    links = robot.link_map
    missing = [name for name in LINK_NAMES if name not in links]
    if missing:
        raise ValueError(f"{path}: the two-link arm URDF needs links {list(LINK_NAMES)}; missing {missing}")
    joints = {(j.parent, j.child): j for j in robot.joints}

    def joint(parent, child, kinds):
        j = joints.get((parent, child))
        if j is None:
            raise ValueError(f"{path}: no joint from {parent!r} to {child!r}")
        if j.type not in kinds:
            raise ValueError(f"{path}: joint {j.name!r} is {j.type!r}, expected one of {sorted(kinds)}")
        return j

    revolute = {"revolute", "continuous"}
    j1 = joint("base_link", "link1", revolute)
    j2 = joint("link1", "link2", revolute)
    tool = joint("link2", "end_effector", {"fixed"})
    for j in (j1, j2):
        axis = [0.0, 0.0, 1.0] if j.axis is None else [float(v) for v in j.axis]
        if max(abs(a - b) for a, b in zip(axis, (0.0, 0.0, 1.0))) > 1e-12:
            raise ValueError(f"{path}: joint {j.name!r} must turn about +z (planar arm), axis is {axis}")
        rpy = [0.0, 0.0, 0.0] if j.origin is None or j.origin.rpy is None else list(j.origin.rpy)
        if max(abs(v) for v in rpy) > 1e-12:
            raise ValueError(f"{path}: joint {j.name!r} origin must not rotate (rpy = {rpy})")

    def offset_along_x(j) -> float:
        xyz = (
            [0.0, 0.0, 0.0] if j.origin is None or j.origin.xyz is None else [float(v) for v in j.origin.xyz]
        )
        if abs(xyz[1]) > 1e-12 or abs(xyz[2]) > 1e-12 or xyz[0] <= 0:
            raise ValueError(f"{path}: joint {j.name!r} origin must lie on the parent's +x axis, got {xyz}")
        return xyz[0]

    l1, l2 = offset_along_x(j2), offset_along_x(tool)

    def inertial(name):
        inert = links[name].inertial
        if inert is None or inert.inertia is None:
            raise ValueError(f"{path}: link {name!r} has no <inertial> with mass and inertia")
        mass = float(inert.mass)
        if not mass > 0:
            raise ValueError(f"{path}: link {name!r} mass must be positive, got {mass}")
        i = inert.inertia
        tensor = [[i.ixx, i.ixy, i.ixz], [i.ixy, i.iyy, i.iyz], [i.ixz, i.iyz, i.izz]]
        origin = inert.origin
        xyz = [0.0, 0.0, 0.0] if origin is None or origin.xyz is None else [float(v) for v in origin.xyz]
        rot = _rpy_matrix([0.0, 0.0, 0.0] if origin is None or origin.rpy is None else origin.rpy)
        # inertia in the link frame: R I R^T; the planar dynamics need only its zz entry
        izz = sum(rot[2][a] * tensor[a][b] * rot[2][b] for a in range(3) for b in range(3))
        eig = torch.linalg.eigvalsh(torch.tensor(tensor, dtype=torch.float64))
        if not bool((eig > 0).all()) or not izz > 0:
            raise ValueError(
                f"{path}: link {name!r} inertia must be positive definite, eigenvalues {eig.tolist()}"
            )
        return mass, xyz, izz

    m1, c1, I1 = inertial("link1")  # noqa: N806
    me, c2, Ie = inertial("link2")  # noqa: N806
    lc1 = math.hypot(c1[0], c1[1])
    lce = math.hypot(c2[0], c2[1])
    if not lc1 > 0 or not lce > 0:
        raise ValueError(
            f"{path}: the centres of mass must lie off the joint axes (lc1 = {lc1}, lce = {lce})"
        )
    delta_e = -math.atan2(c2[1], c2[0])
    return ArmParameters(m1=m1, l1=l1, lc1=lc1, I1=I1, me=me, lce=lce, delta_e=delta_e, Ie=Ie, l2=l2)



class TwoLinkArm(ArmSystem):
    """Batched two-link planar manipulator of eq. (25) (order n = 2, m = 2 joints).

    Args:
        urdf: path of the URDF (default ``models/two_link.urdf``); the source of all default parameters.
        m1, lc1, I1, me, lce, delta_e, Ie: optional overrides, each a float or a tensor of shape () or (B,)
            (per-arm values for Monte Carlo; all per-arm overrides share one B). ``me`` is the mass of link 2
            with its payload, ``delta_e`` in radians. Masses, lengths and inertias must be positive.
        disturbance: optional model ``tau_d = disturbance(t, state)`` (B, 2) used when ``step`` gets no
            ``tau_d``, e.g. ``afnc_torch.Disturbance()`` (the paper's tau_d); None: no disturbance.
            A model with ``depends_on_state = False`` keeps ``step`` on the fused kernel.
        integrator: default integrator, a key of ``INTEGRATORS``.

    Shapes: q, qd, qdd, tau, tau_d (B, 2); state (B, 4) = [q, qd]; with per-arm parameters B must equal
    ``batch_size``.
    """

    order = 2
    m = 2
    state_layout = "[q1, q2, qd1, qd2]"

    def __init__(
        self,
        urdf: str | os.PathLike | None = None,
        *,
        m1=None,
        lc1=None,
        I1=None,  # noqa: N803 - the paper's name
        me=None,
        lce=None,
        delta_e=None,
        Ie=None,  # noqa: N803 - the paper's name
        disturbance: Callable | None = None,
        integrator: str = "rk4",
    ) -> None:
        super().__init__(integrator=integrator, disturbance=disturbance)
        self.urdf = str(Path(DEFAULT_URDF if urdf is None else urdf).resolve())
        self.urdf_parameters = read_two_link_urdf(self.urdf)
        base = asdict(self.urdf_parameters)
        values = {name: torch.tensor(float(base[name]), dtype=torch.float64) for name in _PARAM_NAMES}
        overrides = dict(m1=m1, lc1=lc1, I1=I1, me=me, lce=lce, delta_e=delta_e, Ie=Ie)
        values.update(self._validated({k: v for k, v in overrides.items() if v is not None}, values))
        for name in _PARAM_NAMES:
            self.register_buffer(name, values[name])
        self.register_buffer("coefficients", self._compute_coefficients(values), persistent=False)
        self._cache: dict = {}
        self._workspace: kernels.Workspace | None = None
        self._chains: dict = {}

    # ---- parameters -------------------------------------------------------------------------------------
    @staticmethod
    def _validated(new: dict, current: dict) -> dict:
        out = {}
        for name, value in new.items():
            if name not in OVERRIDABLE:
                raise ValueError(
                    f"unknown or fixed arm parameter {name!r}; per-arm parameters: {OVERRIDABLE}"
                )
            if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
                raise TypeError(f"{name} must be a float or a tensor of shape () or (B,), got {type(value)}")
            t = torch.as_tensor(value).detach().to(dtype=torch.float64, device=current[name].device)
            if t.dim() > 1:
                raise ValueError(f"{name} must have shape () or (B,), got {tuple(t.shape)}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite")
            if name in _POSITIVE and not bool((t > 0).all()):
                raise ValueError(f"{name} must be positive, got min {float(t.min())}")
            out[name] = t.clone()
        merged = {**current, **out}
        sizes = {k: v.shape[0] for k, v in merged.items() if v.dim() == 1}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"per-arm parameters must share one batch size, got {sizes}")
        return out

    @staticmethod
    def _compute_coefficients(v: dict) -> Tensor:
        a = arm_coefficients(*(v[name] for name in _PARAM_NAMES))
        return torch.stack(torch.broadcast_tensors(*a))

    def set_parameters(self, **values) -> TwoLinkArm:
        """Replace parameters (names in ``OVERRIDABLE``; floats or () / (B,) tensors); checked first, so a
        failed call changes nothing. Returns self."""
        current = {name: getattr(self, name) for name in _PARAM_NAMES}
        new = self._validated(values, current)
        merged = {**current, **new}
        coeffs = self._compute_coefficients(merged)
        for name, value in new.items():
            setattr(self, name, value.to(current[name].device))
        self.coefficients = coeffs.to(self.coefficients.device)
        self._cache.clear()
        return self

    @property
    def batch_size(self) -> int | None:
        """B of the per-arm parameters, or None when all are shared."""
        return None if self.coefficients.dim() == 1 else self.coefficients.shape[1]

    def physical_parameters(self) -> dict[str, Tensor]:
        """The paper's parameters, name -> tensor () or (B,)."""
        return {name: getattr(self, name) for name in _PARAM_NAMES}

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # parameters may change between shared () and per-arm (B,): check the values, resize the buffers
        # before the copy, then re-derive the coefficients; invalid values change nothing
        incoming = {}
        for name in _PARAM_NAMES:
            value = state_dict.get(prefix + name)
            if isinstance(value, Tensor):
                incoming[name] = value
        check = {k: v for k, v in incoming.items() if k in OVERRIDABLE}
        try:
            self._validated(check, {name: getattr(self, name) for name in _PARAM_NAMES})
            if "l1" in incoming and not bool((incoming["l1"] > 0).all()):
                raise ValueError("l1 must be positive")
        except (ValueError, TypeError) as exc:
            error_msgs.append(f"TwoLinkArm: {exc}")
            return
        for name, value in incoming.items():
            if value.shape != getattr(self, name).shape:
                device = getattr(self, name).device
                setattr(self, name, torch.empty(value.shape, dtype=getattr(self, name).dtype, device=device))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self.coefficients = self._compute_coefficients(self.physical_parameters()).to(
            self.coefficients.device
        )
        self._cache.clear()

    def coefficients_of(self, like: Tensor, batch: int):
        """a1..a4 and derived constants in ``like``'s dtype/device: floats (shared) or (B,) tensors."""
        co = self.coefficients
        key = (like.dtype, like.device, co.data_ptr(), co._version, tuple(co.shape))
        hit = self._cache.get("coeffs")
        if hit is not None and hit[0] == key:
            values = hit[1]
        else:
            # fused-kernel constants: a3 cos q2 + a4 sin q2 = R cos(q2 - delta), a3 sin q2 - a4 cos q2 =
            # R sin(q2 - delta), det M = a2 (a1 - a2) - (R cos(q2 - delta))^2
            if co.dim() == 1:
                a1, a2, a3, a4 = (float(v) for v in co.tolist())
                radius, delta = math.hypot(a3, a4), math.atan2(a4, a3)
                values = (a1, a2, a3, a4, radius, delta, a2 * (a1 - a2), -a2, 1.0 / a2)
            else:
                c = co.to(dtype=like.dtype, device=like.device)
                a1, a2, a3, a4 = c.unbind(0)
                extra = (torch.hypot(a3, a4), torch.atan2(a4, a3), a2 * (a1 - a2), -a2, 1.0 / a2)
                values = (a1, a2, a3, a4) + tuple(x.contiguous() for x in extra)
            self._cache["coeffs"] = (key, values)
        if co.dim() == 2 and co.shape[1] != batch:
            raise ValueError(
                f"the arm has per-arm parameters for B = {co.shape[1]} arms, got a batch of {batch}"
            )
        return values

    # ---- dynamics of eq. (25) -----------------------------------------------------------------------------
    def mass_matrix(self, q: Tensor) -> Tensor:
        """M(q) of eq. (25): (B, 2) -> (B, 2, 2), symmetric positive definite."""
        self._check_joint("q", q)
        a1, a2, a3, a4 = self.coefficients_of(q, q.shape[0])[:4]
        c, s = torch.cos(q[:, 1]), torch.sin(q[:, 1])
        g = a3 * c + a4 * s
        m12 = a2 + g
        m11 = a1 + 2.0 * g
        m22 = torch.zeros_like(c) + a2
        return torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)

    def coriolis_matrix(self, q: Tensor, qd: Tensor) -> Tensor:
        """C(q, qd) (B, 2, 2) with Q = C qd (Slotine & Li's form); M' - 2C is skew-symmetric."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        a3, a4 = self.coefficients_of(q, q.shape[0])[2:4]
        h = a3 * torch.sin(q[:, 1]) - a4 * torch.cos(q[:, 1])
        w1, w2 = qd[:, 0], qd[:, 1]
        zero = torch.zeros_like(h)
        return torch.stack([torch.stack([-h * w2, -h * (w1 + w2)], -1), torch.stack([h * w1, zero], -1)], -2)

    def bias(self, q: Tensor, qd: Tensor) -> Tensor:
        """Q(q, qd) of eq. (25), centrifugal and Coriolis torques: (B, 2), (B, 2) -> (B, 2)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        a3, a4 = self.coefficients_of(q, q.shape[0])[2:4]
        h = a3 * torch.sin(q[:, 1]) - a4 * torch.cos(q[:, 1])
        w1, w2 = qd[:, 0], qd[:, 1]
        return torch.stack([-h * w2 * (2.0 * w1 + w2), h * w1 * w1], -1)

    def _accel(self, q2: Tensor, w1: Tensor, w2: Tensor, r1: Tensor, r2: Tensor, co) -> tuple[Tensor, Tensor]:
        """Closed-form q'' = M^-1 (r - Q) with r = tau - tau_d, columns (B,) (differentiable)."""
        a1, a2, a3, a4 = co[:4]
        return kernels.accel_trig(a1, a2, a3, a4, torch.cos(q2), torch.sin(q2), w1, w2, r1, r2)

    def acceleration(self, q: Tensor, qd: Tensor, tau: Tensor, tau_d: Tensor | None = None) -> Tensor:
        """q'' of eq. (25) = M^-1 (tau - Q - tau_d), closed-form 2x2 solve: (B, 2) each -> (B, 2)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        self._check_joint("tau", tau, q)
        r1, r2 = tau[:, 0], tau[:, 1]
        if tau_d is not None:
            self._check_joint("tau_d", tau_d, q)
            r1, r2 = r1 - tau_d[:, 0], r2 - tau_d[:, 1]
        co = self.coefficients_of(q, q.shape[0])
        return torch.stack(self._accel(q[:, 1], qd[:, 0], qd[:, 1], r1, r2, co), -1)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor, tau_d: Tensor | None = None) -> Tensor:
        """tau = M(q) qdd + Q(q, qd) + tau_d, the inverse of ``acceleration``: (B, 2) each -> (B, 2)."""
        self._check_joint("q", q)
        self._check_joint("qdd", qdd, q)
        tau = (self.mass_matrix(q) @ qdd.unsqueeze(-1)).squeeze(-1) + self.bias(q, qd)
        if tau_d is not None:
            self._check_joint("tau_d", tau_d, q)
            tau = tau + tau_d
        return tau

    # ---- companion form (eq. 1; highest_derivative, kinetic_energy and the checks: ArmSystem) ---------
    def _inverse_mass(self, q: Tensor) -> Tensor:
        m = self.mass_matrix(q)
        det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
        adj = torch.stack(
            [torch.stack([m[:, 1, 1], -m[:, 0, 1]], -1), torch.stack([-m[:, 1, 0], m[:, 0, 0]], -1)], -2
        )
        return adj / det[:, None, None]

    def F(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """F(z) = -M(q)^-1 Q(q, qd): (B, 4) -> (B, 2)."""
        q, qd = self._split_state(state)
        return -(self._inverse_mass(q) @ self.bias(q, qd).unsqueeze(-1)).squeeze(-1)

    def G(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """G(z) = M(q)^-1: (B, 4) -> (B, 2, 2)."""
        q, _ = self._split_state(state)
        return self._inverse_mass(q)

    def D(self, state: Tensor, tau_d: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """D = -M(q)^-1 tau_d: (B, 4), (B, 2) -> (B, 2)."""
        q, _ = self._split_state(state)
        return -(self._inverse_mass(q) @ tau_d.unsqueeze(-1)).squeeze(-1)

    # ---- stepping -----------------------------------------------------------------------------------------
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
        """Advance B arms by one step: (B, 4) -> (B, 4) (a new tensor; column-major memory for B > 1 on the
        fused path, see the module notes).

        Args:
            state: (B, 4) = [q1, q2, qd1, qd2].
            u: joint torques tau (B, 2) (or (2,)), held over the step.
            t: time at the start of the step, float or (B,) (per-arm time).
            dt: positive step, float or (B,).
            tau_d: disturbance torque (B, 2) held over the step; None uses the ``disturbance`` model
                evaluated at the stage times (no model: none).
            method: integrator name (default ``self.integrator``).
        """
        name = self.integrator if method is None else method
        fn = self._integrator(name)
        model = self.disturbance if tau_d is None else None
        fused = (
            name == "rk4"
            and not (
                torch.is_grad_enabled()
                and any(isinstance(x, Tensor) and x.requires_grad for x in (state, u, tau_d, t, dt))
            )
            and (model is None or getattr(model, "depends_on_state", True) is False)
        )
        scalar = fused and isinstance(state, Tensor) and state.dim() == 2 and state.shape[0] == 1
        # the scalar path checks NaN/inf on its Python floats (tensor reductions cost more than its step)
        batch, u, tau_d, t, dt = self._step_inputs(state, u, tau_d, t, dt, "tau_d", finite=not scalar)
        self.coefficients_of(state, batch)  # batch-size check before any work
        if not fused:
            return fn(self, state, u, t, dt, tau_d)
        if scalar:
            return kernels.rk4_scalar(self._float_coefficients(), state, u, t, dt, tau_d, model)
        return self._rk4_fused(state, u, t, dt, tau_d, model)

    # ---- single-arm float path (used by ``simulate`` for one arm on the CPU) ------------------------------
    def supports_float_path(self) -> bool:
        """Whether :meth:`float_functions` applies: RK4, one set of parameters (unbatched or B = 1), and
        no disturbance model or a state-independent one with ``float_terms`` (a :class:`Disturbance`)."""
        model = self.disturbance
        return (
            self.integrator == "rk4"
            and self.batch_size in (None, 1)
            and (model is None or (getattr(model, "depends_on_state", True) is False
                                   and hasattr(model, "float_terms")))
        )

    def _float_coefficients(self) -> tuple[float, float, float, float]:
        co = self.coefficients  # cached while the buffer is the same object at the same version
        cached = self.__dict__.get("_float_co")
        if cached is None or cached[0] is not co or cached[1] != co._version:
            cached = (co, co._version, tuple((co if co.dim() == 1 else co[:, 0]).tolist()))
            self.__dict__["_float_co"] = cached
        return cached[2]

    def float_functions(self) -> tuple[Callable, Callable]:
        """``(step, acceleration)`` for one arm in Python floats, the arithmetic of :meth:`step` (RK4)
        and :meth:`acceleration` (with the ``disturbance`` model) in float64 without tensors
        (:func:`~afnc_torch.plants.two_link_kernels.float_functions`):

            step(state, u, t, dt) -> state'      state [q1, q2, qd1, qd2], u [tau1, tau2] held over the step
            acceleration(state, u, t) -> [qdd1, qdd2]

        The arm's parameters and the disturbance model are read now (a simulation's plant is fixed);
        ``step`` raises ValueError on NaN or inf in ``state`` or ``u``.

        Raises:
            ValueError: a plant without the float path (see :meth:`supports_float_path`).
        """
        if not self.supports_float_path():
            raise ValueError("the float path needs RK4, unbatched parameters and no disturbance or a "
                             "state-independent Disturbance")
        co = self._float_coefficients()
        terms = None if self.disturbance is None else list(self.disturbance.float_terms())
        return kernels.float_functions(co, terms)

    def float_inverse_dynamics(self) -> Callable:
        """:meth:`inverse_dynamics` (without ``tau_d``) for one arm in Python floats, bit for bit
        (:func:`~afnc_torch.plants.two_link_kernels.float_inverse_dynamics`):

            inverse(z) -> [tau1, tau2]      z = [q1, q2, qd1, qd2, qdd1, qdd2], six float64 values

        The arm's coefficients are read now. A NaN or inf in z raises the ValueError of
        :meth:`inverse_dynamics` (through it).

        Raises:
            ValueError: per-arm (batched) parameters, or coefficients that are not float64.
        """
        co = self.coefficients
        if co.dim() != 1 or co.dtype != torch.float64:
            raise ValueError("the float inverse dynamics needs one arm's float64 coefficients (unbatched)")
        return kernels.float_inverse_dynamics(self.coefficients_of(co, 1)[:4], self.inverse_dynamics)

    def _rk4_fused(self, state, u, t, dt, tau_d, model) -> Tensor:
        """RK4 for many arms (:func:`~afnc_torch.plants.two_link_kernels.rk4_fused`), the arm's scratch
        space kept for the next step."""
        out, self._workspace = kernels.rk4_fused(self.coefficients_of(state, state.shape[0]), state, u, t, dt,
                                                 tau_d, model, self._workspace)
        return out


    # ---- kinematics (pytorch-kinematics chain of the same URDF) -------------------------------------------
    def chain(self, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"):
        """The pytorch-kinematics SerialChain base_link -> end_effector of ``self.urdf`` (cached)."""
        key = (dtype, torch.device(device))
        if key not in self._chains:
            import pytorch_kinematics as pk

            chain = pk.build_serial_chain_from_urdf(Path(self.urdf).read_text(), "end_effector")
            self._chains[key] = chain.to(dtype=dtype, device=device)
        return self._chains[key]

    def end_effector(self, q: Tensor) -> Tensor:
        """End-effector position in the plane, from the URDF chain: (B, 2) -> (B, 2) [x, y]."""
        self._check_joint("q", q)
        fk = self.chain(q.dtype, q.device).forward_kinematics(q, end_only=True)
        return fk.get_matrix()[:, :2, 3]

    def jacobian(self, q: Tensor) -> Tensor:
        """Planar linear Jacobian d[x, y]/dq of the end effector, from the URDF chain: (B, 2) -> (B, 2, 2)."""
        self._check_joint("q", q)
        return self.chain(q.dtype, q.device).jacobian(q)[:, :2, :]

    def extra_repr(self) -> str:
        b = self.batch_size
        return f"urdf={os.path.basename(self.urdf)!r}, batch_size={b}, integrator={self.integrator!r}"
