<?xml version="1.0"?>
<!--
  lwa_sdh.urdf: a Schunk-LWA3-like 7-DoF arm carrying a Schunk-SDH-like 3-finger hand
  (the robot of Dragiev, Toussaint, Gienger, "Gaussian Process Implicit Surfaces for Shape
  Estimation and Grasping"). Built from primitives only, no meshes.

  Source of the dimensions (metres, radians): the publicly quoted figures of the Schunk LWA 3
  (7-DoF Light Weight Arm) and SDH (Dextrous Hand) as summarised in this project's robot issue
  (link offsets about 0.25 / 0.41 / 0.32 / 0.19 m, finger triangle about 66 mm, phalanges about
  86.5 / 68 mm). They were not re-checked against the data sheets, and this is not a CAD model;
  masses and joint limits are round values chosen for this model:
    arm   base -> shoulder (joint 2)   0.25
          shoulder -> elbow (joint 4)  0.41   (joint 3 sits 0.10 above the shoulder)
          elbow -> wrist (joint 6)     0.32   (joint 5 sits 0.10 above the elbow)
          wrist -> tool flange         0.19   (joint 7 sits 0.09 above the wrist)
          limits: rotary joints 1,3,5,7 +-2.90 (about +-166 deg); bending joints 2,4,6 +-2.00
          (about +-115 deg)
    hand  palm: flange -> finger-base plane 0.075; finger bases on an equilateral triangle of
          66 mm sides (circumradius 38.1 mm); knuckle -> proximal joint 0.020; proximal
          phalanx 0.0865; distal phalanx 0.068; phalanges 30 mm wide, 20 mm thick;
          limits: knuckle 0..pi/2, proximal and distal -pi/2..pi/2.
          masses: palm 1.0 kg, knuckle 0.05 kg, proximal 0.15 kg, distal 0.10 kg (SDH about 1.95 kg).

  World frame: the arm base is at the origin, x points towards the table, z up. The table is not
  part of this file (its height is a parameter of the controller and the simulator).

  Hand layout (palm frame `palm_center`: origin at the centre of the finger triangle on the
  finger-base plane, z pointing out of the palm, along stretched fingers):
    finger f3 is the fixed thumb at (-38.1 mm, 0); fingers f1 (+y) and f2 (-y) sit at (+19.1 mm,
    +-33 mm) and rotate about the palm normal by the knuckle angle k in opposite directions
    (`f2_knuckle_joint` mimics `knuckle_joint` with multiplier -1). k = 0: f1, f2 face the thumb
    (cylindrical grasp); k = pi/3: all three fingers face the triangle centre (spherical grasp);
    k = pi/2: f1 and f2 face each other.
  Every finger frame has x along the flexing direction and its proximal and distal joints turn
  about +y, so positive angles close the finger. Frames `f*_tip`, `f*_proximal_pad`,
  `f*_distal_pad` have their z axis along the contact normal, out of the pad; the pad links
  (30 mm wide boxes) are what the simulator reads as tactile sensors.
  Small frame links carry 1 g and a tiny inertia so that physics engines accept them.
-->
<robot name="lwa_sdh">
  <material name="grey"><color rgba="0.7 0.7 0.7 1"/></material>
  <material name="blue"><color rgba="0.2 0.35 0.8 1"/></material>
  <material name="dark"><color rgba="0.25 0.25 0.25 1"/></material>
  <material name="pad"><color rgba="0.9 0.4 0.1 1"/></material>
  <link name="world">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="world_joint" type="fixed">
    <parent link="world"/>
    <child link="arm_base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="arm_base_link">
    <inertial>
      <origin xyz="0 0 -0.025" rpy="0 0 0"/>
      <mass value="2"/>
      <inertia ixx="0.003616666667" ixy="0" ixz="0" iyy="0.003616666667" iyz="0" izz="0.0064"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.05"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="arm_1_joint" type="revolute">
    <parent link="arm_base_link"/>
    <child link="arm_1_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_1_link">
    <inertial>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <mass value="3"/>
      <inertia ixx="0.01879375" ixy="0" ixz="0" iyy="0.01879375" iyz="0" izz="0.0063375"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.25"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.25"/></geometry>
    </collision>
  </link>
  <joint name="arm_2_joint" type="revolute">
    <parent link="arm_1_link"/>
    <child link="arm_2_link"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_2_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.004333333333" ixy="0" ixz="0" iyy="0.004333333333" iyz="0" izz="0.0045"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
    </collision>
  </link>
  <joint name="arm_3_joint" type="revolute">
    <parent link="arm_2_link"/>
    <child link="arm_3_link"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_3_link">
    <inertial>
      <origin xyz="0 0 0.155" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.02191145833" ixy="0" ixz="0" iyy="0.02191145833" iyz="0" izz="0.00378125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.155" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.31"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.155" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.31"/></geometry>
    </collision>
  </link>
  <joint name="arm_4_joint" type="revolute">
    <parent link="arm_3_link"/>
    <child link="arm_4_link"/>
    <origin xyz="0 0 0.31" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_4_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.002625" ixy="0" ixz="0" iyy="0.002625" iyz="0" izz="0.00225"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </collision>
  </link>
  <joint name="arm_5_joint" type="revolute">
    <parent link="arm_4_link"/>
    <child link="arm_5_link"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_5_link">
    <inertial>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <mass value="1.6"/>
      <inertia ixx="0.007263333333" ixy="0" ixz="0" iyy="0.007263333333" iyz="0" izz="0.00162"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.22"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.22"/></geometry>
    </collision>
  </link>
  <joint name="arm_6_joint" type="revolute">
    <parent link="arm_5_link"/>
    <child link="arm_6_link"/>
    <origin xyz="0 0 0.22" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_6_link">
    <inertial>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0014175" ixy="0" ixz="0" iyy="0.0014175" iyz="0" izz="0.001215"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
    </collision>
  </link>
  <joint name="arm_7_joint" type="revolute">
    <parent link="arm_6_link"/>
    <child link="arm_7_link"/>
    <origin xyz="0 0 0.09" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="100" velocity="1.5"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="arm_7_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.0009866666667" ixy="0" ixz="0" iyy="0.0009866666667" iyz="0" izz="0.00064"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.1"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.1"/></geometry>
    </collision>
  </link>
  <joint name="palm_joint" type="fixed">
    <parent link="arm_7_link"/>
    <child link="palm_link"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
  </joint>
  <link name="palm_link">
    <inertial>
      <origin xyz="0 0 0.0375" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.001302083333" ixy="0" ixz="0" iyy="0.001302083333" iyz="0" izz="0.001666666667"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0375" rpy="0 0 0"/>
      <geometry><box size="0.1 0.1 0.075"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0375" rpy="0 0 0"/>
      <geometry><box size="0.1 0.1 0.075"/></geometry>
    </collision>
  </link>
  <joint name="palm_center_joint" type="fixed">
    <parent link="palm_link"/>
    <child link="palm_center"/>
    <origin xyz="0 0 0.075" rpy="0 0 0"/>
  </joint>
  <link name="palm_center">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="knuckle_joint" type="revolute">
    <parent link="palm_link"/>
    <child link="f1_knuckle_link"/>
    <origin xyz="0.01905255888 0.033 0.075" rpy="0 0 3.141592654"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f1_knuckle_link">
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="4.866666667e-06" ixy="0" ixz="0" iyy="4.866666667e-06" iyz="0" izz="6.4e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
    </collision>
  </link>
  <joint name="f1_proximal_joint" type="revolute">
    <parent link="f1_knuckle_link"/>
    <child link="f1_proximal_link"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f1_proximal_link">
    <inertial>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <mass value="0.15"/>
      <inertia ixx="0.000104778125" ixy="0" ixz="0" iyy="9.8528125e-05" iyz="0" izz="1.625e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
    </collision>
  </link>
  <joint name="f1_distal_joint" type="revolute">
    <parent link="f1_proximal_link"/>
    <child link="f1_distal_link"/>
    <origin xyz="0 0 0.0865" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f1_distal_link">
    <inertial>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="4.603333333e-05" ixy="0" ixz="0" iyy="4.186666667e-05" iyz="0" izz="1.083333333e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
    </collision>
  </link>
  <joint name="f1_proximal_pad_joint" type="fixed">
    <parent link="f1_proximal_link"/>
    <child link="f1_proximal_pad"/>
    <origin xyz="0.012 0 0.04325" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f1_proximal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.501666667e-06" iyz="0" izz="1.875e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f1_distal_pad_joint" type="fixed">
    <parent link="f1_distal_link"/>
    <child link="f1_distal_pad"/>
    <origin xyz="0.012 0 0.03" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f1_distal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.043333333e-06" iyz="0" izz="1.416666667e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f1_tip_joint" type="fixed">
    <parent link="f1_distal_link"/>
    <child link="f1_tip"/>
    <origin xyz="0.012 0 0.058" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f1_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="f2_knuckle_joint" type="revolute">
    <parent link="palm_link"/>
    <child link="f2_knuckle_link"/>
    <origin xyz="0.01905255888 -0.033 0.075" rpy="0 0 3.141592654"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.570796327" upper="0" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
    <mimic joint="knuckle_joint" multiplier="-1" offset="0"/>
  </joint>
  <link name="f2_knuckle_link">
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="4.866666667e-06" ixy="0" ixz="0" iyy="4.866666667e-06" iyz="0" izz="6.4e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
    </collision>
  </link>
  <joint name="f2_proximal_joint" type="revolute">
    <parent link="f2_knuckle_link"/>
    <child link="f2_proximal_link"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f2_proximal_link">
    <inertial>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <mass value="0.15"/>
      <inertia ixx="0.000104778125" ixy="0" ixz="0" iyy="9.8528125e-05" iyz="0" izz="1.625e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
    </collision>
  </link>
  <joint name="f2_distal_joint" type="revolute">
    <parent link="f2_proximal_link"/>
    <child link="f2_distal_link"/>
    <origin xyz="0 0 0.0865" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f2_distal_link">
    <inertial>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="4.603333333e-05" ixy="0" ixz="0" iyy="4.186666667e-05" iyz="0" izz="1.083333333e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
    </collision>
  </link>
  <joint name="f2_proximal_pad_joint" type="fixed">
    <parent link="f2_proximal_link"/>
    <child link="f2_proximal_pad"/>
    <origin xyz="0.012 0 0.04325" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f2_proximal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.501666667e-06" iyz="0" izz="1.875e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f2_distal_pad_joint" type="fixed">
    <parent link="f2_distal_link"/>
    <child link="f2_distal_pad"/>
    <origin xyz="0.012 0 0.03" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f2_distal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.043333333e-06" iyz="0" izz="1.416666667e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f2_tip_joint" type="fixed">
    <parent link="f2_distal_link"/>
    <child link="f2_tip"/>
    <origin xyz="0.012 0 0.058" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f2_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="f3_knuckle_joint" type="fixed">
    <parent link="palm_link"/>
    <child link="f3_knuckle_link"/>
    <origin xyz="-0.03810511777 0 0.075" rpy="0 0 0"/>
  </joint>
  <link name="f3_knuckle_link">
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="4.866666667e-06" ixy="0" ixz="0" iyy="4.866666667e-06" iyz="0" izz="6.4e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.016" length="0.02"/></geometry>
    </collision>
  </link>
  <joint name="f3_proximal_joint" type="revolute">
    <parent link="f3_knuckle_link"/>
    <child link="f3_proximal_link"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f3_proximal_link">
    <inertial>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <mass value="0.15"/>
      <inertia ixx="0.000104778125" ixy="0" ixz="0" iyy="9.8528125e-05" iyz="0" izz="1.625e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04325" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.0825"/></geometry>
    </collision>
  </link>
  <joint name="f3_distal_joint" type="revolute">
    <parent link="f3_proximal_link"/>
    <child link="f3_distal_link"/>
    <origin xyz="0 0 0.0865" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="5" velocity="1.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="f3_distal_link">
    <inertial>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="4.603333333e-05" ixy="0" ixz="0" iyy="4.186666667e-05" iyz="0" izz="1.083333333e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.034" rpy="0 0 0"/>
      <geometry><box size="0.02 0.03 0.064"/></geometry>
    </collision>
  </link>
  <joint name="f3_proximal_pad_joint" type="fixed">
    <parent link="f3_proximal_link"/>
    <child link="f3_proximal_pad"/>
    <origin xyz="0.012 0 0.04325" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f3_proximal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.501666667e-06" iyz="0" izz="1.875e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.06 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f3_distal_pad_joint" type="fixed">
    <parent link="f3_distal_link"/>
    <child link="f3_distal_pad"/>
    <origin xyz="0.012 0 0.03" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f3_distal_pad">
    <inertial>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="3.766666667e-07" ixy="0" ixz="0" iyy="1.043333333e-06" iyz="0" izz="1.416666667e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.001" rpy="0 0 0"/>
      <geometry><box size="0.05 0.03 0.002"/></geometry>
    </collision>
  </link>
  <joint name="f3_tip_joint" type="fixed">
    <parent link="f3_distal_link"/>
    <child link="f3_tip"/>
    <origin xyz="0.012 0 0.058" rpy="0 1.570796327 0"/>
  </joint>
  <link name="f3_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
</robot>
