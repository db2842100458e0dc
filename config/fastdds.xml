<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS (2.x, ROS 2 Jazzy) profile of the project's processes (space_robot_control/paths.py, use_dds_profile):
     every node, the recorder, the experiment runner and the tests load it through FASTRTPS_DEFAULT_PROFILES_FILE,
     unless that variable already names a file of the user's.

     heartbeatPeriod 100 ms (Fast DDS default: 3 s). A reliable writer knows that its readers hold a sample only
     from their acknowledgements, sent in reply to its heartbeats: with 3 s a node stopped with Ctrl-C waited
     2.4-3 s for the recorder's acknowledgement of its last messages, and a sample lost on the way was resent up
     to 3 s later. With 100 ms: 0.06 s. The ROS QoS (reliability, history, depth, durability) are still the ones
     each node asks for in code (RMW_FASTRTPS_USE_QOS_FROM_XML is not set). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="space_robot_control_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
