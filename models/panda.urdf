<?xml version="1.0"?>
<!-- Franka Emika Panda, written for nscbf from ../shared/reference/panda.md (kinematics of
     franka_description, limits from the Franka datasheet, inertials of Gaz et al. 2019).
     Collision geometry: one capsule per moving link and the hand, chosen in docs/model.md.
     No meshes: this file is the model of the controller and of the MuJoCo plant alike. -->
<robot name="panda">
  <link name="panda_link0">
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
  </link>
  <link name="panda_link1">
    <inertial>
      <origin xyz="0.003875 0.002081 -0.04762" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
    <collision name="panda_link1_capsule">
      <!-- segment (0, -0.053, 0.001) -> (0, 0, -0.14) in the link frame, radius 0.079: see docs/model.md -->
      <origin xyz="0 -0.0265 -0.0695" rpy="-0.359547670891207 3.141592653589793 0"/>
      <geometry><capsule radius="0.079" length="0.150632001911944"/></geometry>
    </collision>
  </link>
  <link name="panda_link2">
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
    <collision name="panda_link2_capsule">
      <!-- segment (0, 0.001, 0.053) -> (0, -0.142, 0) in the link frame, radius 0.079: see docs/model.md -->
      <origin xyz="0 -0.0705 0.0265" rpy="1.215862936231756 3.141592653589793 0"/>
      <geometry><capsule radius="0.079" length="0.152505737596984"/></geometry>
    </collision>
  </link>
  <link name="panda_link3">
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
    <collision name="panda_link3_capsule">
      <!-- segment (0.001, 0, -0.08) -> (0.083, 0.043, 0) in the link frame, radius 0.072: see docs/model.md -->
      <origin xyz="0.042 0.0215 -0.04" rpy="-0.359076669546276 0.797743215241673 0"/>
      <geometry><capsule radius="0.072" length="0.122364210453874"/></geometry>
    </collision>
  </link>
  <link name="panda_link4">
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
    <collision name="panda_link4_capsule">
      <!-- segment (-0.081, 0.084, 0.001) -> (0, 0, 0.042) in the link frame, radius 0.072: see docs/model.md -->
      <origin xyz="-0.0405 0.042 0.0215" rpy="0.74659599084285 1.102222649265667 0"/>
      <geometry><capsule radius="0.072" length="0.123685083983478"/></geometry>
    </collision>
  </link>
  <link name="panda_link5">
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
    <collision name="panda_link5_capsule">
      <!-- segment (0, 0.064, 0.003) -> (0, 0.01, -0.243) in the link frame, radius 0.07: see docs/model.md -->
      <origin xyz="0 0.037 -0.12" rpy="0.216084972296786 3.141592653589793 0"/>
      <geometry><capsule radius="0.07" length="0.251857102341784"/></geometry>
    </collision>
  </link>
  <link name="panda_link6">
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
    <collision name="panda_link6_capsule">
      <!-- segment (0.022, 0.009, 0.006) -> (0.088, 0.009, 0) in the link frame, radius 0.077: see docs/model.md -->
      <origin xyz="0.055 0.009 0.003" rpy="0 1.661456213995642 0"/>
      <geometry><capsule radius="0.077" length="0.066272166103124"/></geometry>
    </collision>
  </link>
  <link name="panda_link7">
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
    <collision name="panda_link7_capsule">
      <!-- segment (-0.005, -0.005, 0.073) -> (0.033, 0.033, 0.081) in the link frame, radius 0.052: see docs/model.md -->
      <origin xyz="0.014 0.014 0.077" rpy="-0.774557205617418 1.363300100359694 0"/>
      <geometry><capsule radius="0.052" length="0.054332310828825"/></geometry>
    </collision>
  </link>
  <link name="panda_link8">
  </link>
  <link name="panda_hand">
    <inertial>
      <origin xyz="-0.01 0 0.03" rpy="0 0 0"/>
      <mass value="0.73"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0025" iyz="0" izz="0.0017"/>
    </inertial>
    <collision name="panda_hand_capsule">
      <!-- segment (0, -0.05, 0.042) -> (0, 0.05, 0.042) in the link frame, radius 0.08: see docs/model.md -->
      <origin xyz="0 0 0.042" rpy="-1.570796326794897 0 0"/>
      <geometry><capsule radius="0.08" length="0.1"/></geometry>
    </collision>
  </link>
  <link name="panda_hand_tcp">
  </link>
  <joint name="panda_joint1" type="revolute">
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint2" type="revolute">
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint3" type="revolute">
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint4" type="revolute">
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint5" type="revolute">
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <joint name="panda_joint6" type="revolute">
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
  </joint>
  <joint name="panda_joint7" type="revolute">
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <joint name="panda_joint8" type="fixed">
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
  </joint>
  <joint name="panda_hand_joint" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 -0.7853981633974483"/>
    <parent link="panda_link8"/>
    <child link="panda_hand"/>
  </joint>
  <joint name="panda_hand_tcp_joint" type="fixed">
    <origin xyz="0 0 0.1034" rpy="0 0 0"/>
    <parent link="panda_hand"/>
    <child link="panda_hand_tcp"/>
  </joint>
</robot>
