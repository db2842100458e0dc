"""Generate ``config/robot.urdf``: a 150 kg satellite carrying a KUKA LWR 4+ like 7-DOF arm.

Run ``python -m space_robot_control.lwr_urdf > config/robot.urdf`` to regenerate the packaged model.

Sources (see ``docs/FACTS.md``):

* Satellite: m = 150 kg, inertia diag(21.8, 15.0, 18.88) kg m^2 about its CoM (the paper, Sec. V-A).
* Arm kinematics, joint limits, torque and speed limits: CentroEPiaggio/kuka-lwr
  ``lwr_description/model/kuka_lwr.urdf.xacro`` (each joint on the z axis of the previous link frame).
* Link masses, CoMs and inertias: *rough* values of Peter Corke's Robotics Toolbox ``mdl_lwr.m`` (citing
  Gaz, Flacco, De Luca, ICRA 2014), given there in standard-DH link frames; they are re-expressed here in the
  URDF link frames (all link frames of this URDF are parallel to the arm base frame at the zero pose).
* Joint rotor inertia (armature): an *estimate*, not an identified value. The LWR's joints are driven through
  harmonic drives (ratio about 100 to 160) whose motor rotors, reflected through the gear, add an inertia of
  the order of 0.1 to 1 kg m^2 per joint. We use 0.3 kg m^2 on joints 1-2, 0.2 on joints 3-4 and 0.1 on joints
  5-7. Without it the arm is numerically stiff (docs/DESIGN.md, Coupling). Pinocchio carries it in
  ``model.armature``; URDF has no standard tag for it, so it is stored as
  ``<space_robot_armature value="..."/>`` inside each ``<joint>``, read by
  :meth:`space_robot_control.model.SpaceRobotModel.from_urdf`.

Mount: the arm base frame ``arm_base_link`` sits on the satellite's +z face at (0.25, 0, 0.5) m from the
satellite CoM, axes parallel to ``base_link`` (the paper does not give the mount; this is our choice).
End-effector: ``ee_link`` is the flange, the joint 7 frame, 0.078 m beyond joint 6 (no tool); the arm is
1.1785 m long from its base to the flange when straight.
"""

from __future__ import annotations

import numpy as np

SATELLITE_MASS = 150.0
SATELLITE_INERTIA = (21.8, 15.0, 18.88)
MOUNT_XYZ = (0.25, 0.0, 0.5)

# offset of joint i from the previous link frame along z (m), axis, limit (deg), torque (N m), speed (deg/s)
JOINTS = (
    (0.11, (0, 0, 1), 170.0, 176.0, 110.0),
    (0.2005, (0, -1, 0), 120.0, 176.0, 110.0),
    (0.20, (0, 0, 1), 170.0, 100.0, 128.0),
    (0.20, (0, 1, 0), 120.0, 100.0, 128.0),
    (0.20, (0, 0, 1), 170.0, 100.0, 204.0),
    (0.19, (0, -1, 0), 120.0, 38.0, 184.0),
    (0.078, (0, 0, 1), 170.0, 38.0, 184.0),
)
FLANGE_OFFSET = 0.0  # the xacro puts the flange at the joint 7 frame (0.078 m beyond joint 6)
ARMATURE = (0.3, 0.3, 0.2, 0.2, 0.1, 0.1, 0.1)  # kg m^2, estimate (see module docstring)

# Robotics Toolbox mdl_lwr.m, standard DH: d, a, alpha; base height 0.3105 m in front of joint 1.
DH_D = (0.0, 0.0, 0.4, 0.0, 0.39, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)
DH_BASE_HEIGHT = 0.3105
LINK_MASS = (4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3)
LINK_COM_DH = (
    (0.0, -0.03, 0.12),
    (0.0003, 0.059, 0.042),
    (0.0, 0.03, 0.13),
    (0.0, 0.007, 0.034),
    (0.0001, 0.021, 0.076),
    (0.0, 0.0006, 0.0004),
    (0.0, 0.0, 0.02),
)
LINK_INERTIA_DH = (
    (0.0038166, 0.0038166, 0.0036),
    (0.05, 0.018, 0.044),
    (0.08, 0.075, 0.01),
    (0.03, 0.01, 0.029),
    (0.02, 0.018, 0.005),
    (0.005, 0.0036, 0.0047),
    (0.001, 0.001, 0.001),
)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def dh_link_frames_at_zero() -> list[tuple[np.ndarray, np.ndarray]]:
    """Standard-DH link frames 1..7 of ``mdl_lwr.m`` at q = 0, as (R, p) in the arm base frame."""
    rot = np.eye(3)
    pos = np.array([0.0, 0.0, DH_BASE_HEIGHT])
    frames = []
    for d, alpha in zip(DH_D, DH_ALPHA, strict=False):
        # T_i = T_{i-1} Rz(theta=0) Tz(d) Tx(a=0) Rx(alpha)
        pos = pos + rot @ np.array([0.0, 0.0, d])
        rot = rot @ _rx(alpha)
        frames.append((rot.copy(), pos.copy()))
    return frames


def urdf_joint_heights() -> list[float]:
    """Height of each URDF joint origin above the arm base at q = 0 (m)."""
    return list(np.cumsum([j[0] for j in JOINTS]))


def link_inertials_urdf() -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(mass, CoM, 3x3 inertia about the CoM) of each arm link in its URDF link frame."""
    out = []
    heights = urdf_joint_heights()
    for i, (rot, pos) in enumerate(dh_link_frames_at_zero()):
        com_base = pos + rot @ np.array(LINK_COM_DH[i])
        inertia_base = rot @ np.diag(LINK_INERTIA_DH[i]) @ rot.T
        com_link = com_base - np.array([0.0, 0.0, heights[i]])  # URDF link frames are parallel to base at 0
        out.append((LINK_MASS[i], com_link, inertia_base))
    return out


def _fmt(v: object) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.ravel(v))


def _inertial(mass: float, com: np.ndarray, inertia: np.ndarray) -> str:
    i = inertia
    return (
        f'    <inertial>\n      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>\n      <mass value="{mass:.10g}"/>\n'
        f'      <inertia ixx="{i[0, 0]:.10g}" ixy="{i[0, 1]:.10g}" ixz="{i[0, 2]:.10g}" '
        f'iyy="{i[1, 1]:.10g}" iyz="{i[1, 2]:.10g}" izz="{i[2, 2]:.10g}"/>\n    </inertial>\n'
    )


def make_urdf() -> str:
    """Return the URDF text of the satellite + LWR 4+ model."""
    parts = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by `python -m space_robot_control.lwr_urdf`; do not edit by hand.\n",
        "     Satellite: the paper (m = 150 kg, I = diag(21.8, 15.0, 18.88) kg m^2).\n",
        "     Arm: KUKA LWR 4+ kinematics and limits (CentroEPiaggio kuka_lwr.urdf.xacro); link inertias are\n",
        "     ROUGH values (Robotics Toolbox mdl_lwr.m, after Gaz et al. ICRA 2014) re-expressed in these frames;\n",
        "     armature (rotor inertia) is an ESTIMATE. See space_robot_control/lwr_urdf.py. -->\n",
        '<robot name="space_robot">\n',
        '  <link name="base_link">\n',
        _inertial(SATELLITE_MASS, np.zeros(3), np.diag(SATELLITE_INERTIA)),
        "  </link>\n",
        '  <joint name="arm_mount" type="fixed">\n    <parent link="base_link"/>\n',
        f'    <child link="arm_base_link"/>\n    <origin xyz="{_fmt(MOUNT_XYZ)}" rpy="0 0 0"/>\n  </joint>\n',
        '  <link name="arm_base_link"/>\n',
    ]
    parent = "arm_base_link"
    inertials = link_inertials_urdf()
    for i, (offset, axis, lim, eff, vel) in enumerate(JOINTS):
        n = i + 1
        parts.append(
            f'  <joint name="lwr_joint_{n}" type="revolute">\n'
            f'    <parent link="{parent}"/>\n    <child link="lwr_link_{n}"/>\n'
            f'    <origin xyz="0 0 {offset:.10g}" rpy="0 0 0"/>\n'
            f'    <axis xyz="{_fmt(axis)}"/>\n'
            f'    <limit lower="{-np.deg2rad(lim):.10g}" upper="{np.deg2rad(lim):.10g}" '
            f'effort="{eff:.10g}" velocity="{np.deg2rad(vel):.10g}"/>\n'
            f'    <space_robot_armature value="{ARMATURE[i]:.10g}"/>\n'
            "  </joint>\n"
        )
        m, c, inertia = inertials[i]
        parts.append(f'  <link name="lwr_link_{n}">\n{_inertial(m, c, inertia)}  </link>\n')
        parent = f"lwr_link_{n}"
    parts.append(
        '  <joint name="ee_joint" type="fixed">\n    <parent link="lwr_link_7"/>\n    <child link="ee_link"/>\n'
        f'    <origin xyz="0 0 {FLANGE_OFFSET:.10g}" rpy="0 0 0"/>\n  </joint>\n'
        '  <link name="ee_link"/>\n</robot>\n'
    )
    return "".join(parts)


if __name__ == "__main__":
    print(make_urdf(), end="")
