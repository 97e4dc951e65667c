<?xml version="1.0"?>
<!-- dhlearn on ROS 1: robot_state_publisher with the project's URDF, the bridge, and (by
     default) the simulated microcontroller.

     ROS_PACKAGE_PATH="$PWD/launch:$ROS_PACKAGE_PATH" roslaunch launch/dhlearn.launch
     ... sim:=false port:=/dev/ttyACM0          # a real microcontroller
     ... enable:=false                          # wait for rosservice call /dhlearn_bridge/enable
     ... goal_mode:=policy policy:=FILE         # goals by an exported policy instead of IK
     See docs/ros.md. -->
<launch>
  <arg name="robot" default="paper6r"/>
  <arg name="urdf" default="$(dirname)/../configs/robots/$(arg robot).urdf"/>
  <arg name="sim" default="true"/>
  <arg name="sim_tcp_port" default="5760"/>
  <arg name="port" default="socket://127.0.0.1:$(arg sim_tcp_port)" if="$(arg sim)"/>
  <arg name="port" default="/dev/ttyACM0" unless="$(arg sim)"/>
  <arg name="enable" default="$(arg sim)"/>
  <arg name="goal_mode" default="ik"/>
  <arg name="policy" default=""/>

  <param name="robot_description" textfile="$(arg urdf)"/>

  <node name="robot_state_publisher" pkg="robot_state_publisher" type="robot_state_publisher" required="true"/>

  <node if="$(arg sim)" name="mcu_sim" pkg="dhlearn_ros" type="mcu_sim" required="true"
        args="--robot $(arg robot) --tcp $(arg sim_tcp_port)" output="screen"/>

  <node name="dhlearn_bridge" pkg="dhlearn_ros" type="ros_bridge" required="true" output="screen"
        args="--port $(arg port) --robot $(arg robot) --goal-mode $(arg goal_mode) --policy '$(arg policy)'
              --enable $(arg enable) --connect-timeout 10"/>
</launch>
