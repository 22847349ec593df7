<?xml version="1.0"?>
<!-- eha_joint, the plant side: the simulated EHA (plant:=sim) or a real actuator on UDP
     (plant:=driver, eha_sim/device/udp_driver.py).  On the actuator's computer:

       ros2 launch eha_joint plant.launch.xml plant:=driver device_host:=192.168.10.2

     and control.launch.xml on the other host (docs/two_hosts.md).  The node is named eha_sim
     either way, so the params file's eha_sim section reaches it.  Floats need their decimal
     point on the command line too (duration:=5.0).

     The node is a lifecycle node.  autostart:=true (the default) configures and activates it
     by itself, so this file needs no lifecycle manager; autostart:=false leaves it
     unconfigured, to be driven by a manager or by hand (docs/two_hosts.md, "Lifecycle"):

       ros2 lifecycle set /eha_sim configure
       ros2 lifecycle set /eha_sim activate -->
<launch>
  <arg name="params_file" default="$(find-pkg-share eha_joint)/config/eha.yaml"
       description="one params file for every node (a section per node)"/>
  <arg name="use_sim_time" default="false"
       description="true: lockstep (the sim owns /clock and waits for every command; sim only)"/>
  <arg name="plant" default="sim" description="sim | driver"/>
  <arg name="duration" default="0.0"
       description="run length [s]: the node exits after round(duration * rate) + 1 samples; 0.0: until shut down"/>
  <arg name="summary_file" default="" description="write the run summary (JSON) here at the end"/>
  <arg name="wait_for_subscribers" default="0"
       description="sim/ground_truth subscriptions to wait for before sample 0 (1: the control side's recorder)"/>
  <arg name="wait_for_readers" default="0"
       description="start-up handshake: sample 0 waits for the controller's and the reference's readers and this many recorders' (1: the control side's recorder); -1: off (one reader, then 0.3 s)"/>
  <arg name="realtime_priority" default="0" description="SCHED_FIFO priority (1-98); 0: off"/>
  <arg name="autostart" default="true"
       description="lifecycle: true = configure and activate by itself; false = wait for ros2 lifecycle set /eha_sim configure, activate"/>
  <arg name="device_host" default="127.0.0.1" description="plant:=driver: the actuator's address"/>
  <arg name="device_port" default="47800" description="plant:=driver: the actuator's UDP port"/>

  <node pkg="eha_joint" exec="eha_sim_node" name="eha_sim" output="screen"
        if="$(equals $(var plant) sim)">
    <param from="$(var params_file)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <param name="duration" value="$(var duration)"/>
    <param name="summary_file" value="$(var summary_file)"/>
    <param name="wait_for_subscribers" value="$(var wait_for_subscribers)"/>
    <param name="wait_for_readers" value="$(var wait_for_readers)"/>
    <param name="realtime_priority" value="$(var realtime_priority)"/>
    <param name="autostart" value="$(var autostart)"/>
  </node>

  <!-- a real actuator: realtime only (no use_sim_time) -->
  <node pkg="eha_joint" exec="eha_driver_node" name="eha_sim" output="screen"
        if="$(equals $(var plant) driver)">
    <param from="$(var params_file)"/>
    <param name="duration" value="$(var duration)"/>
    <param name="summary_file" value="$(var summary_file)"/>
    <param name="wait_for_subscribers" value="$(var wait_for_subscribers)"/>
    <param name="wait_for_readers" value="$(var wait_for_readers)"/>
    <param name="realtime_priority" value="$(var realtime_priority)"/>
    <param name="device_host" value="$(var device_host)"/>
    <param name="device_port" value="$(var device_port)"/>
    <param name="autostart" value="$(var autostart)"/>
  </node>
</launch>
