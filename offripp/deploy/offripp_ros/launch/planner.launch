<!-- The offripp planner alone, for a real robot (docs/deploy.md#deploy-with-ros).
     roslaunch offripp_ros planner.launch budget:=12 planner:=onnx:/path/model.onnx -->
<launch>
  <arg name="planner" default="" doc="planner spec; empty: the shipped OffRIPP model (offripp:models/offripp/light-expert)"/>
  <arg name="arena" default="[0.0, 0.0, 1.5, 1.5]" doc="[xmin, ymin, xmax, ymax] metres, square"/>
  <arg name="budget" default="12.0" doc="path length the robot may drive, metres"/>
  <arg name="start" default="[]" doc="[x, y] metres; []: the robot's odometry when the mission starts"/>
  <arg name="destination" default="[]" doc="[x, y] metres; []: the arena's (xmax, ymax) corner"/>
  <arg name="seed" default="0" doc="roadmap seed"/>
  <arg name="num_nodes" default="400" doc="roadmap points"/>
  <arg name="value_range" default="[0.0, 1000.0]" doc="[lo, hi] of the raw readings"/>
  <arg name="reach_tolerance" default="0.03" doc="metres: closer than this to the waypoint = arrived, replan"/>
  <arg name="alpha" default="1e-4" doc="GP reading noise variance, normalised units (1e-4: a std of 1% of the range)"/>
  <arg name="autostart" default="true" doc="start the mission at the first odometry"/>
  <arg name="state_dir" default="" doc="mission log folder; empty: $ROS_HOME/offripp"/>
  <arg name="picture" default="" doc="PNG of the mission written when it ends; empty: none"/>
  <arg name="frame_id" default="map"/>
  <arg name="odometry_topic" default="/state_estimation"/>
  <arg name="reading_topic" default="/illuminance"/>
  <arg name="reading_type" default="illuminance" doc="illuminance (sensor_msgs/Illuminance) or float32 (std_msgs/Float32)"/>
  <arg name="waypoint_topic" default="/way_point"/>
  <node pkg="offripp_ros" type="planner_node" name="offripp_planner" output="screen" required="true">
    <param name="planner" value="$(arg planner)"/>
    <rosparam param="arena" subst_value="true">$(arg arena)</rosparam>
    <param name="budget" value="$(arg budget)" type="double"/>
    <rosparam param="start" subst_value="true">$(arg start)</rosparam>
    <rosparam param="destination" subst_value="true">$(arg destination)</rosparam>
    <param name="seed" value="$(arg seed)" type="int"/>
    <param name="num_nodes" value="$(arg num_nodes)" type="int"/>
    <rosparam param="value_range" subst_value="true">$(arg value_range)</rosparam>
    <param name="reach_tolerance" value="$(arg reach_tolerance)" type="double"/>
    <param name="alpha" value="$(arg alpha)" type="double"/>
    <param name="autostart" value="$(arg autostart)" type="bool"/>
    <param name="state_dir" value="$(arg state_dir)" type="str"/>
    <param name="picture" value="$(arg picture)" type="str"/>
    <param name="frame_id" value="$(arg frame_id)"/>
    <param name="odometry_topic" value="$(arg odometry_topic)"/>
    <param name="reading_topic" value="$(arg reading_topic)"/>
    <param name="reading_type" value="$(arg reading_type)"/>
    <param name="waypoint_topic" value="$(arg waypoint_topic)"/>
  </node>
</launch>
