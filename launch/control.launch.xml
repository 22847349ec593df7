<?xml version="1.0"?>
<!-- eha_joint, the control side: the controller, the reference and (record:=true) the
     recorder.  On the second host, with the plant side (plant.launch.xml) on the actuator's:

       ros2 launch eha_joint control.launch.xml bag:=runs/bags/try1

     The plant takes commands from one controller session at a time (docs/two_hosts.md). -->
<launch>
  <arg name="params_file" default="$(find-pkg-share eha_joint)/config/eha.yaml"
       description="one params file for every node (a section per node)"/>
  <arg name="use_sim_time" default="false"
       description="true: lockstep (the plant side must run with use_sim_time:=true too)"/>
  <arg name="record" default="true" description="true: start the recorder (MCAP bag)"/>
  <arg name="bag" default="" description="bag folder to create (must not exist); '': bags/eha_UTC-time"/>
  <arg name="wait_for_subscribers" default="0"
       description="the controller answers no sample before this many controller_state subscriptions"/>
  <arg name="realtime_priority" default="0" description="SCHED_FIFO priority (1-98); 0: off"/>
  <!-- the start-up handshake (as eha run starts them): each writer waits for its loop
       readers and, with the recorder, the recorder's; -1: off -->
  <arg name="wait_for_readers" default="$(eval '1 if \'$(var record)\' == \'true\' else 0')"
       description="recorders each writer waits for (start-up handshake; default: 1 with record:=true); -1: off"/>

  <node pkg="eha_joint" exec="eha_controller_node" name="eha_controller" output="screen">
    <param from="$(var params_file)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <param name="wait_for_subscribers" value="$(var wait_for_subscribers)"/>
    <param name="wait_for_readers" value="$(var wait_for_readers)"/>
    <param name="realtime_priority" value="$(var realtime_priority)"/>
  </node>

  <node pkg="eha_joint" exec="eha_reference_node" name="eha_reference" output="screen">
    <param from="$(var params_file)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <param name="wait_for_readers" value="$(var wait_for_readers)"/>
  </node>

  <!-- log times are receipt times on this host's system clock, also in lockstep -->
  <node pkg="eha_joint" exec="eha_recorder_node" name="eha_recorder" output="screen"
        if="$(var record)">
    <param name="output_dir" value="$(var bag)"/>
    <param name="params_file" value="$(var params_file)"/>
    <param name="use_sim_time" value="false"/>
  </node>
</launch>
