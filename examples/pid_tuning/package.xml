<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pid_tuning</name>
  <version>0.1.0</version>
  <description>A DC-motor simulator and a PID speed controller, as two lockstep ROS 2 nodes whose PID gains
    an optimizer can tune: an example of a user's own package for the mcsps_ros optimizer's external evaluator.</description>
  <maintainer email="maintainers@mcsps-ros.invalid">mcsps_ros maintainers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- launch/pid_tuning.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- tune:=true in the launch file also needs the mcsps_ros package (its optimizer); it is not a dependency,
       so that the example builds and runs without it -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
