<?xml version="1.0"?>
<!-- A two-link planar arm: shoulder and elbow turn about z; 0.4 m and 0.3 m links. -->
<robot name="planar">
  <link name="base">
    <collision><origin xyz="0 0 -0.05"/><geometry><box size="0.2 0.2 0.1"/></geometry></collision>
  </link>
  <link name="upper">
    <collision><origin xyz="0.2 0 0.05"/><geometry><box size="0.4 0.06 0.06"/></geometry></collision>
  </link>
  <link name="fore">
    <collision><origin xyz="0.15 0 0.11"/><geometry><box size="0.3 0.05 0.05"/></geometry></collision>
  </link>
  <link name="tip"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" velocity="2.0" effort="20"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/><origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="2.5" effort="10"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="fore"/><child link="tip"/><origin xyz="0.3 0 0.11"/>
  </joint>
</robot>
