"""``afnc robots``: the robots shipped with the package (``SerialArm.from_name``), one row each: name,
dof, joints, base and tip links, and the URDF's source. ``--json`` prints the rows as JSON."""

from __future__ import annotations

import argparse
import json

__all__ = ["add_parser", "run_command", "robot_rows"]

_SOURCES = {
    "panda": "example-robot-data 6.0.0 (franka_ros, Apache-2.0)",
    "ur5": "example-robot-data 6.0.0 (ros-industrial ur_description, BSD)",
    "so101": "example-robot-data 6.0.0 (TheRobotStudio SO-ARM100, Apache-2.0)",
    "two_link": "models/two_link.urdf (Gao & Er eq. 25)",
}


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "robots",
        help="list the robots shipped with the package (SerialArm.from_name)",
        description="List the shipped robot models (inertial-only URDFs): name, dof, joints, base and tip "
        "links, source. Load one with afnc_torch.SerialArm.from_name(NAME).",
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_command)
    return p


def robot_rows() -> list[dict]:
    """One dict per shipped robot: name, dof, joints, base_link, tip_link, locked_joints, urdf, source."""
    from ..plants.serial import ROBOTS, SerialArm

    rows = []
    for name in ROBOTS:
        arm = SerialArm.from_name(name)
        rows.append({
            "name": name, "dof": arm.dof, "joints": arm.joint_names, "base_link": arm.base_link,
            "tip_link": arm.tip_link, "locked_joints": arm.locked_joints, "urdf": arm.urdf,
            "source": _SOURCES.get(name, ""),
        })  # fmt: skip
    return rows


def run_command(args) -> int:
    rows = robot_rows()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = ["name", "dof", "base -> tip", "joints (locked at 0)", "source"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        joints = ", ".join(r["joints"]) + (
            f" ({', '.join(r['locked_joints'])})" if r["locked_joints"] else ""
        )
        lines.append(
            f"| {r['name']} | {r['dof']} | {r['base_link']} -> {r['tip_link']} | {joints} | {r['source']} |"
        )
    print("\n".join(lines))
    return 0
