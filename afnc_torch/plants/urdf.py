"""Reading a serial chain and its rigid-body inertias from a URDF, for :class:`~afnc_torch.plants.SerialArm`.

The URDF is parsed with pytorch-kinematics' URDF reader (``pytorch_kinematics.urdf_parser_py.urdf.URDF``,
the parser ``pk.build_chain_from_urdf`` uses, which keeps the ``<inertial>`` data on its link objects);
``xml.etree`` is used only before it, to name a joint whose type URDF does not know (the parser's own
error names the element path only).

:func:`read_serial_chain` reduces the tree to the model of a serial arm (float64 NumPy arrays, SI units):

- the chain runs from ``base_link`` (default: the root) to ``tip_link`` (default: the only leaf below the
  base); its revolute, continuous and prismatic joints are the degrees of freedom, in chain order;
- body k is the child link of the chain's k-th moving joint, with every link rigidly attached to it merged
  in: links on fixed joints, and the links below joints off the chain (fingers, a gripper jaw), which are
  held at zero (their origin transform only); the links merged into the base do not move;
- each moving joint k has a fixed placement (R0, p0) of its joint frame in body k-1's frame (the product
  of the fixed origins from body k-1's link to the joint, and the joint's own origin) and a unit axis in
  the joint frame; body k's frame is the joint frame turned (revolute) or moved (prismatic) along the axis;
- body k's inertia is kept as (mass, first moment h = mass * centre, rotational inertia about the body
  origin) in the body frame: these add when links are merged.

Checks (``ValueError`` naming the joint or link; nothing is returned half-built): the text is XML and a
URDF; the base and tip exist and the tip lies below the base (the message lists the leaves); every joint
on the chain is revolute, continuous, prismatic or fixed (not floating or planar); each moving joint's axis
is non-zero and its child link has an ``<inertial>`` with positive mass and a positive definite inertia;
no link has a negative mass or an inertia that is not positive semi-definite (massless frames such as a
tool point may have zero inertia).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["SerialChainModel", "JointLimits", "read_serial_chain", "load_urdf_text", "rpy_matrix"]

MOVING = ("revolute", "continuous", "prismatic")
URDF_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")


@dataclass(frozen=True)
class JointLimits:
    """Limits of the chain's joints as read (one entry per joint, chain order; +-inf / inf where none)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


@dataclass
class SerialChainModel:
    """A serial arm read from a URDF (see the module notes). Arrays are float64; m = ``dof``.

    Attributes:
        joint_names: moving joints, base to tip. joint_types: "revolute" / "continuous" / "prismatic".
        axes (m, 3): unit joint axes in the joint frames. rotations (m, 3, 3), positions (m, 3): placement
            of joint k's frame in body k-1's frame (body -1: the base).
        mass (m,), first_moment (m, 3), inertia (m, 3, 3): body k's merged inertia in its frame, the
            rotational inertia about the body origin.
        link_frames: link name -> (body index, R (3, 3), p (3,)) with x_body = R x_link + p (body -1: base).
        locked_joints: moving joints off the chain, held at zero. merged_links: links merged into a body.
    """

    name: str
    source: str
    base_link: str
    tip_link: str
    joint_names: list[str]
    joint_types: list[str]
    axes: np.ndarray
    rotations: np.ndarray
    positions: np.ndarray
    mass: np.ndarray
    first_moment: np.ndarray
    inertia: np.ndarray
    limits: JointLimits
    link_frames: dict[str, tuple[int, np.ndarray, np.ndarray]] = field(default_factory=dict)
    locked_joints: list[str] = field(default_factory=list)
    merged_links: list[str] = field(default_factory=list)
    leaves: list[str] = field(default_factory=list)

    @property
    def dof(self) -> int:
        return len(self.joint_names)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix: R = Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _origin(obj) -> tuple[np.ndarray, np.ndarray]:
    origin = getattr(obj, "origin", None)
    xyz = np.zeros(3) if origin is None or origin.xyz is None else np.array([float(v) for v in origin.xyz])
    rpy = np.zeros(3) if origin is None or origin.rpy is None else np.array([float(v) for v in origin.rpy])
    return rpy_matrix(rpy), xyz


def load_urdf_text(urdf: str | os.PathLike) -> tuple[str, str]:
    """(text, source) of a URDF given as a path or as the XML text itself (a string starting with '<')."""
    if isinstance(urdf, os.PathLike) or (isinstance(urdf, str) and not urdf.lstrip().startswith("<")):
        path = Path(urdf)
        if not path.is_file():
            raise FileNotFoundError(f"URDF file not found: {path}")
        return path.read_text(), str(path.resolve())
    if not isinstance(urdf, str):
        raise TypeError(f"urdf must be a path or the URDF text, got {type(urdf).__name__}")
    return urdf, "<string>"


def _parse(text: str, source: str):
    try:
        root = ET.fromstring(text.encode())
    except ET.ParseError as exc:
        raise ValueError(f"{source}: not XML ({exc})") from None
    if root.tag != "robot":
        raise ValueError(f"{source}: not a URDF (the root element is <{root.tag}>, expected <robot>)")
    for j in root.iter("joint"):
        kind = j.get("type")
        if kind is not None and kind not in URDF_TYPES:  # (<joint> in <transmission> has no type)
            raise ValueError(
                f"{source}: joint {j.get('name')!r} has type {kind!r}, which URDF does not define; "
                f"SerialArm's chain takes revolute, continuous, prismatic and fixed joints"
            )
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    try:
        return URDF.from_xml_string(text.encode())
    except Exception as exc:  # the parser raises assorted types
        raise ValueError(f"{source}: not a readable URDF ({exc})") from None


def _inertial(link, source: str, required: bool):
    """(mass, centre (3,), centroidal inertia (3, 3) in link axes) of a link, or None (massless)."""
    inert = link.inertial
    if inert is None or inert.inertia is None:
        if required:
            raise ValueError(
                f"{source}: link {link.name!r} on the chain (moved by a joint) has no <inertial> with "
                f"mass and inertia"
            )
        return None
    mass = float(inert.mass) if inert.mass is not None else 0.0
    i = inert.inertia
    tensor = np.array([[i.ixx, i.ixy, i.ixz], [i.ixy, i.iyy, i.iyz], [i.ixz, i.iyz, i.izz]], dtype=float)
    if not (math.isfinite(mass) and np.isfinite(tensor).all()):
        raise ValueError(f"{source}: link {link.name!r} has a non-finite mass or inertia")
    if mass < 0:
        raise ValueError(f"{source}: link {link.name!r} has a negative mass ({mass})")
    eig = np.linalg.eigvalsh(tensor)
    scale = max(1.0, float(np.abs(eig).max()))
    if required and (mass <= 0 or not eig.min() > 0):
        raise ValueError(
            f"{source}: link {link.name!r} on the chain needs a positive mass and a positive definite "
            f"inertia, got mass {mass} and inertia eigenvalues {eig.tolist()}"
        )
    if eig.min() < -1e-12 * scale:
        raise ValueError(
            f"{source}: link {link.name!r} has an inertia that is not positive definite "
            f"(eigenvalues {eig.tolist()})"
        )
    rot, xyz = _origin(inert)
    return mass, xyz, rot @ tensor @ rot.T


def read_serial_chain(
    urdf: str | os.PathLike, base_link: str | None = None, tip_link: str | None = None
) -> SerialChainModel:
    """Read the serial arm ``base_link -> tip_link`` of a URDF (path or XML text); see the module notes.

    Raises:
        FileNotFoundError: a path that is not a file.
        ValueError: the URDF is unreadable or does not give a serial arm (the message names the joint or
            link, or lists the leaves when there is no chain to the tip).
    """
    text, source = load_urdf_text(urdf)
    robot = _parse(text, source)
    links = robot.link_map
    parent_of = {j.child: j for j in robot.joints}
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    try:
        root = robot.get_root()
    except Exception as exc:
        raise ValueError(f"{source}: the URDF's links do not form one tree ({exc})") from None
    base = root if base_link is None else base_link
    if base not in links:
        raise ValueError(f"{source}: no link {base!r} (base_link); links: {sorted(links)}")
    below, stack = [], [base]
    while stack:  # the links below the base, depth first
        name = stack.pop()
        below.append(name)
        stack.extend(j.child for j in reversed(children.get(name, [])))
    leaves = [name for name in below if not children.get(name)]
    if tip_link is None:
        if len(leaves) != 1:
            raise ValueError(
                f"{source}: the tree below {base!r} has {len(leaves)} leaves {leaves}; name the tip_link"
            )
        tip = leaves[0]
    else:
        tip = tip_link
    if tip not in below:
        where = "no link" if tip not in links else "no chain from the base to"
        raise ValueError(
            f"{source}: {where} {tip!r} (tip_link) below base {base!r}; "
            f"the leaves below {base!r} are {leaves}"
        )
    chain = []  # joints base -> tip
    name = tip
    while name != base:
        j = parent_of[name]
        chain.append(j)
        name = j.parent
    chain.reverse()
    for j in chain:
        if j.type not in MOVING + ("fixed",):
            raise ValueError(
                f"{source}: joint {j.name!r} on the chain is {j.type!r}; SerialArm's chain takes revolute, "
                f"continuous, prismatic and fixed joints"
            )
    moving = [j for j in chain if j.type in MOVING]
    if not moving:
        raise ValueError(f"{source}: the chain {base!r} -> {tip!r} has no revolute or prismatic joint")

    # bodies and placements along the chain
    frames: dict[str, tuple[int, np.ndarray, np.ndarray]] = {base: (-1, np.eye(3), np.zeros(3))}
    rotations, positions, axes, types, names = [], [], [], [], []
    moved_links = set()
    body, rot, pos = -1, np.eye(3), np.zeros(3)
    for j in chain:
        r0, p0 = _origin(j)
        jr, jp = rot @ r0, rot @ p0 + pos  # joint frame in the current body's frame
        if j.type in MOVING:
            axis = np.array([1.0, 0.0, 0.0] if j.axis is None else [float(v) for v in j.axis])
            norm = float(np.linalg.norm(axis))
            if not norm > 0 or not math.isfinite(norm):
                raise ValueError(f"{source}: joint {j.name!r} has a zero or non-finite axis {axis.tolist()}")
            rotations.append(jr)
            positions.append(jp)
            axes.append(axis / norm)
            types.append(j.type)
            names.append(j.name)
            body += 1
            rot, pos = np.eye(3), np.zeros(3)
            moved_links.add(j.child)
        else:
            rot, pos = jr, jp
        frames[j.child] = (body, rot, pos)
    chain_links = set(frames)
    # links off the chain: attached to the chain link they hang from, their joints at zero
    locked, merged = [], []
    stack = [name for name in chain_links]
    while stack:
        name = stack.pop()
        b, r, p = frames[name]
        for j in children.get(name, []):
            if j.child in chain_links:
                continue
            r0, p0 = _origin(j)
            frames[j.child] = (b, r @ r0, r @ p0 + p)
            if j.type != "fixed":
                locked.append(j.name)
            stack.append(j.child)
    # inertias, merged per body in the body frame
    m = len(names)
    mass, first, inertia = np.zeros(m), np.zeros((m, 3)), np.zeros((m, 3, 3))
    for name in below:  # (in tree order: the messages name the first bad link from the base)
        b, r, p = frames[name]
        data = _inertial(links[name], source, required=name in moved_links)
        if data is None or b < 0:
            continue
        if name not in moved_links:
            merged.append(name)
        mk, ck, ik = data
        c = r @ ck + p
        mass[b] += mk
        first[b] += mk * c
        inertia[b] += r @ ik @ r.T + mk * (float(c @ c) * np.eye(3) - np.outer(c, c))

    def limit(j, attr, default):
        lim = j.limit
        value = None if lim is None else getattr(lim, attr, None)
        return default if value is None else float(value)

    limits = JointLimits(
        lower=tuple(-math.inf if j.type == "continuous" else limit(j, "lower", -math.inf) for j in moving),
        upper=tuple(math.inf if j.type == "continuous" else limit(j, "upper", math.inf) for j in moving),
        velocity=tuple(limit(j, "velocity", math.inf) for j in moving),
        effort=tuple(limit(j, "effort", math.inf) for j in moving),
    )
    return SerialChainModel(
        name=robot.name or "",
        source=source,
        base_link=base,
        tip_link=tip,
        joint_names=names,
        joint_types=types,
        axes=np.array(axes),
        rotations=np.array(rotations),
        positions=np.array(positions),
        mass=mass,
        first_moment=first,
        inertia=inertia,
        limits=limits,
        link_frames=frames,
        locked_joints=locked,
        merged_links=merged,
        leaves=leaves,
    )
