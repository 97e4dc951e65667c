<?xml version="1.0"?>
<!-- Makes launch/ a ROS package (dhlearn_ros) so that roslaunch finds the node wrappers in
     nodes/. dhlearn itself is a Python package, not a catkin package: put this directory on
     ROS_PACKAGE_PATH (see docs/ros.md). -->
<package format="2">
  <name>dhlearn_ros</name>
  <version>0.1.0</version>
  <description>ROS 1 launch files and node wrappers of dhlearn</description>
  <maintainer email="dhlearn@example.invalid">dhlearn</maintainer>
  <license>MIT</license>
  <exec_depend>robot_state_publisher</exec_depend>
</package>
