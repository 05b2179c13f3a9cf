<?xml version="1.0"?>
<!-- q2opt grasp_gym: a low-poly 4-DOF Cartesian (gantry) arm with a parallel two-finger gripper.
     Joint values are the tool-centre point (TCP, between the fingertips) in the world frame of the
     bin: y_slide, x_slide, z_slide (m), yaw (rad); the fingers are prismatic (m, half-opening).
     Only the palm and the fingers collide; the column, boom and rod are visual only. -->
<robot name="gantry_gripper">
  <material name="frame"><color rgba="0.55 0.57 0.60 1"/></material>
  <material name="dark"><color rgba="0.15 0.15 0.17 1"/></material>
  <material name="orange"><color rgba="0.95 0.45 0.10 1"/></material>

  <link name="base">
    <inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual>
      <origin xyz="0.46 0 0.01"/>
      <geometry><box size="0.08 0.80 0.02"/></geometry><material name="dark"/>
    </visual>
  </link>

  <joint name="y_slide" type="prismatic">
    <parent link="base"/><child link="column"/><origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.3" upper="0.3" effort="1000" velocity="2"/>
  </joint>
  <link name="column">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual>
      <origin xyz="0.46 0 0.40"/>
      <geometry><box size="0.06 0.06 0.80"/></geometry><material name="frame"/>
    </visual>
  </link>

  <joint name="x_slide" type="prismatic">
    <parent link="column"/><child link="boom"/><origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.3" upper="0.3" effort="1000" velocity="2"/>
  </joint>
  <link name="boom">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual>
      <origin xyz="0.33 0 0.78"/>
      <geometry><box size="0.70 0.05 0.04"/></geometry><material name="frame"/>
    </visual>
  </link>

  <joint name="z_slide" type="prismatic">
    <parent link="boom"/><child link="rod"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.6" effort="1000" velocity="2"/>
  </joint>
  <link name="rod">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual>
      <origin xyz="0 0 0.49"/>
      <geometry><box size="0.025 0.025 0.82"/></geometry><material name="frame"/>
    </visual>
  </link>

  <joint name="yaw" type="revolute">
    <parent link="rod"/><child link="palm"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.2" upper="3.2" effort="100" velocity="6"/>
  </joint>
  <link name="palm">
    <inertial><origin xyz="0 0 0.075"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
    <visual>
      <origin xyz="0 0 0.075"/>
      <geometry><box size="0.13 0.035 0.03"/></geometry><material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.075"/>
      <geometry><box size="0.13 0.035 0.03"/></geometry>
    </collision>
  </link>

  <joint name="left_finger" type="prismatic">
    <parent link="palm"/><child link="left_finger"/><origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0.0" upper="0.05" effort="100" velocity="1"/>
  </joint>
  <link name="left_finger">
    <inertial><origin xyz="0.006 0 0.03"/><mass value="0.05"/><inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
    <visual>
      <origin xyz="0.006 0 0.03"/>
      <geometry><box size="0.012 0.025 0.06"/></geometry><material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0.006 0 0.03"/>
      <geometry><box size="0.012 0.025 0.06"/></geometry>
    </collision>
  </link>

  <joint name="right_finger" type="prismatic">
    <parent link="palm"/><child link="right_finger"/><origin xyz="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="0.05" effort="100" velocity="1"/>
  </joint>
  <link name="right_finger">
    <inertial><origin xyz="-0.006 0 0.03"/><mass value="0.05"/><inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
    <visual>
      <origin xyz="-0.006 0 0.03"/>
      <geometry><box size="0.012 0.025 0.06"/></geometry><material name="orange"/>
    </visual>
    <collision>
      <origin xyz="-0.006 0 0.03"/>
      <geometry><box size="0.012 0.025 0.06"/></geometry>
    </collision>
  </link>
</robot>
