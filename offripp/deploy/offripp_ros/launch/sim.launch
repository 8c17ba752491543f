<!-- The planner and the simulated robot on the paper's 1.5 m arena, the field of the
     seeded instance `seed` (docs/deploy.md#deploy-with-ros):
     roslaunch offripp_ros sim.launch seed:=101 picture:=/tmp/mission.png
     With mode:=exact the robot drives straight and reads the field exactly where the
     simulator measures: the route is that of `offripp evaluate` on the instance. -->
<launch>
  <arg name="planner" default=""/>
  <arg name="budget" default="12.0"/>
  <arg name="seed" default="101" doc="roadmap and field seed: 101 is offripp evaluate's instance 0"/>
  <arg name="num_nodes" default="400"/>
  <arg name="mode" default="unicycle" doc="unicycle (the sim-robot model) or exact"/>
  <arg name="noise" default="0.0" doc="reading noise std, fraction of the range (unicycle)"/>
  <arg name="drift" default="0.0" doc="odometry drift, rad/sqrt(m) (unicycle)"/>
  <arg name="real_time" default="1.0" doc="simulated seconds per second; 0: as fast as possible"/>
  <arg name="reach_tolerance" default="0.03"/>
  <arg name="alpha" default="1e-4"/>
  <arg name="state_dir" default=""/>
  <arg name="picture" default=""/>
  <include file="$(find offripp_ros)/launch/planner.launch">
    <arg name="planner" value="$(arg planner)"/>
    <arg name="budget" value="$(arg budget)"/>
    <arg name="seed" value="$(arg seed)"/>
    <arg name="num_nodes" value="$(arg num_nodes)"/>
    <arg name="start" value="[0.0, 0.0]"/>
    <arg name="reach_tolerance" value="$(arg reach_tolerance)"/>
    <arg name="alpha" value="$(arg alpha)"/>
    <arg name="state_dir" value="$(arg state_dir)"/>
    <arg name="picture" value="$(arg picture)"/>
  </include>
  <node pkg="offripp_ros" type="sim_robot_node" name="offripp_sim_robot" output="screen">
    <param name="side" value="1.5" type="double"/>
    <param name="seed" value="$(arg seed)" type="int"/>
    <param name="mode" value="$(arg mode)"/>
    <param name="noise" value="$(arg noise)" type="double"/>
    <param name="drift" value="$(arg drift)" type="double"/>
    <param name="real_time" value="$(arg real_time)" type="double"/>
  </node>
</launch>
