"""The topics of DESIGN.md and their types: one table for the recorder, the runners and the figures."""

from __future__ import annotations

TOPIC_TYPES: dict[str, str] = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/satellite/odom": "nav_msgs/msg/Odometry",
    "/arm/joint_states": "sensor_msgs/msg/JointState",
    "/satellite/wrench_cmd": "geometry_msgs/msg/WrenchStamped",
    "/satellite/wrench_applied": "geometry_msgs/msg/WrenchStamped",
    "/arm/effort_cmd": "sensor_msgs/msg/JointState",
    "/controller/target_pose": "geometry_msgs/msg/PoseStamped",
    "/controller/target": "geometry_msgs/msg/PoseStamped",
    "/contact/wrench": "geometry_msgs/msg/WrenchStamped",
    "/controller/com": "geometry_msgs/msg/PointStamped",
    "/controller/com_velocity": "geometry_msgs/msg/Vector3Stamped",
    "/controller/linear_momentum": "geometry_msgs/msg/Vector3Stamped",
    "/controller/angular_momentum": "geometry_msgs/msg/Vector3Stamped",
    "/controller/ee_pose": "geometry_msgs/msg/PoseStamped",
    "/controller/manipulability": "std_msgs/msg/Float64",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
"""Topic -> type of every topic of DESIGN.md (plus ``/controller/target``, the controller's active target,
latched, and ``/satellite/wrench_applied``, the base wrench the satellite applies: the command after its delay
and saturation). The ``/sim/`` coupling topics are internal to the simulator and not listed."""
