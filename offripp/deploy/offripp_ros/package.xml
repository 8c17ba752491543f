<?xml version="1.0"?>
<!-- The ROS 1 side of offripp: launch files and node wrappers for `offripp ros-node` and
     `offripp ros-sim-robot`. Put this folder's parent on ROS_PACKAGE_PATH (docs/deploy.md). -->
<package format="2">
  <name>offripp_ros</name>
  <version>0.1.0</version>
  <description>Online informative path planning (offripp) as ROS 1 nodes: the planner and a simulated robot.</description>
  <maintainer email="offripp@example.org">offripp</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
</package>
