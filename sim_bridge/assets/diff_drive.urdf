<?xml version="1.0"?>
<!--
  pew-nav differential-drive base, matching pew_runtime.spec.RobotSpec defaults:
  body radius 0.18 m, wheel radius 0.035 m, wheel separation 0.23 m.

  Frame: base_link sits at wheel-axle height (z = 0.035 m above the floor), x forward, y left.
  The body top is at 0.20 m, below the lidar plane (0.25 m), so lidar rays cast at the mount
  height never hit the robot itself. Lidar and camera links carry no collision geometry and no
  visuals for the same reason (and so the camera does not film its own housing).
  Casters are fixed, frictionless spheres 3 mm above the floor: the base rides on the two driven
  wheels, so equal wheel speeds drive straight and opposite speeds turn in place about the axle
  centre (tests/test_sim.py checks that the wheels carry the weight).
-->
<robot name="pew_diff_drive">
  <material name="body_grey"><color rgba="0.25 0.25 0.28 1"/></material>
  <material name="wheel_black"><color rgba="0.05 0.05 0.05 1"/></material>
  <material name="caster_grey"><color rgba="0.6 0.6 0.6 1"/></material>

  <link name="base_link">
    <!-- Centre of mass on the axle line so neither caster carries much load. -->
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="5.0"/>
      <!-- Solid cylinder r = 0.18, h = 0.14: Ixx = Iyy = m(3r^2 + h^2)/12, Izz = m r^2 / 2. -->
      <inertia ixx="0.0487" ixy="0" ixz="0" iyy="0.0487" iyz="0" izz="0.081"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.18" length="0.14"/></geometry>
      <material name="body_grey"/>
    </visual>
    <collision>
      <!-- World z from 0.06 to 0.20 m: clear of the floor, below the lidar plane. -->
      <origin xyz="0 0 0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.18" length="0.14"/></geometry>
    </collision>
  </link>

  <link name="left_wheel">
    <contact>
      <lateral_friction value="1.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.0000340" ixy="0" ixz="0" iyy="0.0000613" iyz="0" izz="0.0000340"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.035" length="0.02"/></geometry>
      <material name="wheel_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.035" length="0.02"/></geometry>
    </collision>
  </link>

  <link name="right_wheel">
    <contact>
      <lateral_friction value="1.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.0000340" ixy="0" ixz="0" iyy="0.0000613" iyz="0" izz="0.0000340"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.035" length="0.02"/></geometry>
      <material name="wheel_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.035" length="0.02"/></geometry>
    </collision>
  </link>

  <!-- Positive joint velocity about +y rolls the wheel forward (+x). -->
  <joint name="left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="left_wheel"/>
    <origin xyz="0 0.115 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="2.0" velocity="14.3"/>
  </joint>

  <joint name="right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="right_wheel"/>
    <origin xyz="0 -0.115 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="2.0" velocity="14.3"/>
  </joint>

  <link name="front_caster">
    <contact>
      <lateral_friction value="0.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="0.0000016" ixy="0" ixz="0" iyy="0.0000016" iyz="0" izz="0.0000016"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.02"/></geometry>
      <material name="caster_grey"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.02"/></geometry>
    </collision>
  </link>

  <link name="rear_caster">
    <contact>
      <lateral_friction value="0.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="0.0000016" ixy="0" ixz="0" iyy="0.0000016" iyz="0" izz="0.0000016"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.02"/></geometry>
      <material name="caster_grey"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.02"/></geometry>
    </collision>
  </link>

  <!-- Caster spheres clear the floor by 3 mm (centre 0.023 m above it, -0.012 m below the
       axle): the wheels carry the weight and the casters only catch the body when it pitches.
       Touching the floor, they carried 84 % of it (the solver shares a 4-point contact as it
       likes), so the frictionless casters left the wheels 8 N of traction: they slipped, the
       body ramped up at 1.6 m/s^2 and drifted sideways (benchmarks/sim_gap.py; docs/training.md,
       "The robot's dynamics"). -->
  <joint name="front_caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="front_caster"/>
    <origin xyz="0.13 0 -0.012" rpy="0 0 0"/>
  </joint>

  <joint name="rear_caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="rear_caster"/>
    <origin xyz="-0.13 0 -0.012" rpy="0 0 0"/>
  </joint>

  <!-- Sensor frames (no geometry): lidar 0.25 m and camera 0.40 m above the floor. -->
  <link name="lidar_link">
    <inertial>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
  </link>
  <joint name="lidar_joint" type="fixed">
    <parent link="base_link"/>
    <child link="lidar_link"/>
    <origin xyz="0 0 0.215" rpy="0 0 0"/>
  </joint>

  <link name="camera_link">
    <inertial>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="base_link"/>
    <child link="camera_link"/>
    <origin xyz="0 0 0.365" rpy="0 0 0"/>
  </joint>
</robot>
