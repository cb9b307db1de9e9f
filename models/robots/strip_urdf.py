"""Make the inertial-only URDFs of this folder from example-robot-data (run once by hand; see NOTICE).

    pip download --no-deps -d /tmp/erd example-robot-data==6.0.0 && unzip -d /tmp/erd/w /tmp/erd/*.whl
    python models/robots/strip_urdf.py /tmp/erd/w/cmeel.prefix/share/example-robot-data/robots

Keeps the links with their <inertial> and the joints with origin, parent, child, axis, limit, mimic and
the URDF attributes of <dynamics> (damping, friction); drops visual, collision, transmission, gazebo and
safety_controller elements, and non-URDF attributes. The numbers are copied as written.
"""

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

SOURCES = {  # name -> (file under the package's robots/ folder, upstream)
    "panda.urdf": ("panda_description/urdf/panda.urdf", "franka_ros (Apache-2.0)"),
    "ur5.urdf": ("ur_description/urdf/ur5_robot.urdf", "ros-industrial/universal_robot ur_description (BSD)"),
    "so101.urdf": ("so_arm_description/urdf/so101.urdf", "TheRobotStudio/SO-ARM100 (Apache-2.0)"),
}
JOINT_CHILDREN = ("origin", "parent", "child", "axis", "limit", "mimic", "dynamics")
DYNAMICS = ("damping", "friction")
LIMIT = ("lower", "upper", "effort", "velocity")


def strip(src: Path, upstream: str, rel: str) -> str:
    robot = ET.parse(src).getroot()
    out = ET.Element("robot", {"name": robot.get("name")})
    for el in robot:
        if el.tag == "link":
            link = ET.SubElement(out, "link", {"name": el.get("name")})
            inertial = el.find("inertial")
            if inertial is not None:
                link.append(inertial)
        elif el.tag == "joint":
            joint = ET.SubElement(out, "joint", {"name": el.get("name"), "type": el.get("type")})
            for child in el:
                if child.tag not in JOINT_CHILDREN:
                    continue
                keep = DYNAMICS if child.tag == "dynamics" else LIMIT if child.tag == "limit" else None
                if keep is not None:
                    child.attrib = {k: v for k, v in child.attrib.items() if k in keep}
                joint.append(child)
    ET.indent(out, space="  ")
    head = (
        f'<?xml version="1.0"?>\n<!-- Inertial-only copy of example-robot-data 6.0.0 robots/{rel}\n'
        f"     (upstream: {upstream}); visual, collision and transmission data removed by\n"
        f"     models/robots/strip_urdf.py. See NOTICE. -->\n"
    )
    return head + ET.tostring(out, encoding="unicode") + "\n"


if __name__ == "__main__":
    root = Path(sys.argv[1])
    here = Path(__file__).resolve().parent
    for name, (rel, upstream) in SOURCES.items():
        (here / name).write_text(strip(root / rel, upstream, rel))
        print("wrote", here / name)
