<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>passcoord_ros</name>
  <version>0.1.0</version>
  <description>
    Passivity-based distributed optimal coordination of nonlinear agents with
    regulation constraints and sensor-disturbance rejection (Tang and Yi), one
    rclpy node per agent, a monitor node and a launch-free spawn script.
  </description>
  <maintainer email="maintainers@passcoord.invalid">passcoord_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- passcoord_ros.compat uses private rclpy API checked against Jazzy (7.1.x); it refuses others at import -->
  <exec_depend version_gte="7.1.0" version_lt="8.0.0">rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- RunResult.to_dataframe; bags are written with rosbags, which only pip has (requirements.txt) -->
  <exec_depend>python3-pandas</exec_depend>
  <!-- launch/network.launch.py, for full installs (the package never imports it) -->
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
