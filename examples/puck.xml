<!-- A puck on a frictionless table, pushed by two force motors, and a target it should reach.
     The puck slides in x and y with viscous damping; the target is a marker on two slide joints
     that no force moves (its position is set at reset). No contacts: the table is only drawn. -->
<mujoco model="puck">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default>
    <joint damping="1" armature="0.01"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="top" pos="0 0 3" xyaxes="1 0 0 0 1 0"/>
    <geom name="table" type="plane" size="1.2 1.2 0.1" rgba="0.8 0.85 0.9 1"/>
    <geom name="edge" type="box" pos="0 0 -0.01" size="1 1 0.005" rgba="0.6 0.7 0.8 1"/>
    <body name="puck" pos="0 0 0.03">
      <joint name="puck_x" type="slide" axis="1 0 0"/>
      <joint name="puck_y" type="slide" axis="0 1 0"/>
      <geom name="puck" type="cylinder" size="0.05 0.02" mass="1" rgba="0.9 0.3 0.2 1"/>
    </body>
    <body name="target" pos="0 0 0.01">
      <joint name="target_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" damping="0"/>
      <geom name="target" type="cylinder" size="0.04 0.005" mass="0.1" rgba="0.2 0.7 0.3 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="push_x" joint="puck_x" gear="1" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="push_y" joint="puck_y" gear="1" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
