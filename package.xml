<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>space_robot_control</name>
  <version>0.1.0</version>
  <description>
    Emulator of a micro-macro space-robotics test facility (satellite dynamics at 250 Hz, a 7-DOF
    torque-controlled arm at 1 kHz, contacts, MCAP recording) and the workspace-fixation controller
    (CoM control, momentum dumping, free floating) that it was built to test.
  </description>
  <maintainer email="team@space-robot-control.invalid">space_robot_control team</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>pinocchio</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
