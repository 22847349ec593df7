<?xml version="1.0"?>
<!-- eha_joint, everything on one host: the plant side (plant.launch.xml) and the control
     side (control.launch.xml).  `eha run` does the same without ros2 launch, and reports.

       ros2 launch eha_joint eha.launch.xml duration:=5.0 bag:=runs/bags/try1 -->
<launch>
  <arg name="params_file" default="$(find-pkg-share eha_joint)/config/eha.yaml"
       description="one params file for every node (a section per node)"/>
  <arg name="use_sim_time" default="false"
       description="true: lockstep (the sim owns /clock and waits for every command)"/>
  <arg name="plant" default="sim" description="sim | driver"/>
  <arg name="record" default="true" description="true: start the recorder (MCAP bag)"/>
  <arg name="bag" default="" description="bag folder to create (must not exist); '': bags/eha_UTC-time"/>
  <arg name="duration" default="0.0"
       description="run length [s]; the plant node exits after it; 0.0: until shut down"/>
  <arg name="autostart" default="true"
       description="the plant's lifecycle: true = it configures and activates itself; false = ros2 lifecycle set /eha_sim configure, activate"/>
  <arg name="device_host" default="127.0.0.1" description="plant:=driver: the actuator's address"/>
  <arg name="device_port" default="47800" description="plant:=driver: the actuator's UDP port"/>

  <include file="$(dirname)/plant.launch.xml">
    <arg name="params_file" value="$(var params_file)"/>
    <arg name="use_sim_time" value="$(var use_sim_time)"/>
    <arg name="plant" value="$(var plant)"/>
    <arg name="duration" value="$(var duration)"/>
    <!-- with the recorder, sample 0 waits for its sim/ground_truth subscription -->
    <arg name="wait_for_subscribers" value="$(eval '1 if \'$(var record)\' == \'true\' else 0')"/>
    <!-- the start-up handshake: with the recorder, sample 0 waits for its readers too -->
    <arg name="wait_for_readers" value="$(eval '1 if \'$(var record)\' == \'true\' else 0')"/>
    <arg name="device_host" value="$(var device_host)"/>
    <arg name="device_port" value="$(var device_port)"/>
    <arg name="autostart" value="$(var autostart)"/>
  </include>

  <include file="$(dirname)/control.launch.xml">
    <arg name="params_file" value="$(var params_file)"/>
    <arg name="use_sim_time" value="$(var use_sim_time)"/>
    <arg name="record" value="$(var record)"/>
    <arg name="bag" value="$(var bag)"/>
    <arg name="wait_for_subscribers" value="$(eval '1 if \'$(var record)\' == \'true\' else 0')"/>
  </include>
</launch>
