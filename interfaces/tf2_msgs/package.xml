<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- tf2_msgs/msg/TFMessage alone, as ros2/geometry2 (jazzy, 0.36.4) defines it: PyPI has no tf2_msgs wheel.
       Built into .venv by scripts/build_tf2_msgs.sh; a full ROS 2 install has the official package instead,
       and colcon never sees this one (../COLCON_IGNORE). -->
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>The TFMessage type of /tf and /tf_static, for environments without ROS 2's tf2_msgs.</description>
  <maintainer email="maintainers@occmae.dev">occmae maintainers</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
