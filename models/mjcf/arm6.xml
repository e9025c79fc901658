<!--
  Robotic radiosurgery gantry of Schweikard et al. (2000): a 6-DOF industrial arm (GM Fanuc 430 in
  the paper; a KUKA KR 240 class arm in today's CyberKnife) carrying a compact linear accelerator.

  Kinematics: a KR 240 R2700-like serial 6R chain ("anthropomorphic" arm, spherical wrist).
  Dimensions (m): A1 axis vertical; A2 0.675 above the floor and 0.35 forward of A1; upper arm
  A2->A3 1.15; forearm A3->A5 1.20 with a 0.041 vertical offset; wrist A5->flange 0.215.
  At q = 0 the upper arm is vertical, the forearm and the flange normal (+x of link6) horizontal.
  Joint ranges and torque limits are those of the arm class (datasheet-like, rounded); they are an
  assumption of this model, not numbers from the paper.

  Payload: the LINAC, 160 kg (paper class; CyberKnife LINAC ~ 160 kg), a box 0.9 x 0.4 x 0.4 m
  whose centre of mass is 0.45 m beyond the flange (inertia from the box: ~ 13 kg m^2 about the
  transverse axes).  The beam's central axis is the +x axis of site "beam" (the collimator exit);
  site "focus" lies on it 0.8 m from the source (site "source", the source-axis distance), the
  point that the motion compensation keeps on the target.

  Target: mocap body "target" (needle pointer tip or predicted tumour position).

  Collision geometry (used only by the plain-MuJoCo kinematic check): link geoms have
  contype/conaffinity 1; the floor is 2/1 so links hit the floor; parent-child pairs are filtered by
  MuJoCo, wrist neighbours two bodies apart are excluded (they share the spherical wrist's volume).
  models/arm.py builds the constraint-free MJX variant (limits and contacts off) from this file.
  SI units (m, kg, s, N, N m, rad).
-->
<mujoco model="arm6">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="Euler" gravity="0 0 -9.81"/>
  <default>
    <joint damping="50" armature="5" limited="true"/>
    <geom contype="1" conaffinity="1" rgba="0.95 0.55 0.1 1"/>
    <site size="0.01"/>
  </default>
  <worldbody>
    <light pos="1 -2 4" dir="-0.2 0.5 -1"/>
    <geom name="floor" type="plane" size="4 4 0.1" contype="2" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <geom name="pedestal" type="cylinder" size="0.35 0.15" pos="0 0 0.15" contype="0" conaffinity="0"
          rgba="0.3 0.3 0.3 1" mass="0"/>
    <body name="link1" pos="0 0 0.30">
      <joint name="a1" type="hinge" axis="0 0 1" range="-3.22 3.22"/>
      <geom name="turret" type="box" size="0.30 0.28 0.18" pos="0.15 0 0.18" mass="600"
            contype="0" conaffinity="0"/>
      <body name="link2" pos="0.35 0 0.375">
        <joint name="a2" type="hinge" axis="0 1 0" range="-1.57 0.87"/>
        <geom name="upper_arm" type="capsule" fromto="0 0 0.12 0 0 1.03" size="0.16" mass="400"/>
        <body name="link3" pos="0 0 1.15">
          <joint name="a3" type="hinge" axis="0 1 0" range="-2.09 2.70"/>
          <geom name="elbow" type="box" size="0.22 0.20 0.18" pos="0.0 0 0.04" mass="250"/>
          <body name="link4" pos="0.50 0 0.041">
            <joint name="a4" type="hinge" axis="1 0 0" range="-6.1 6.1"/>
            <geom name="forearm" type="capsule" fromto="0 0 0 0.55 0 0" size="0.11" mass="120"/>
            <body name="link5" pos="0.70 0 0">
              <joint name="a5" type="hinge" axis="0 1 0" range="-2.18 2.18"/>
              <geom name="wrist" type="capsule" fromto="0 -0.09 0 0 0.09 0" size="0.09" mass="40"/>
              <body name="link6" pos="0.215 0 0">
                <joint name="a6" type="hinge" axis="1 0 0" range="-6.1 6.1"/>
                <geom name="flange" type="cylinder" fromto="-0.03 0 0 0 0 0" size="0.11" mass="5"
                      contype="0" conaffinity="0"/>
                <body name="linac" pos="0 0 0">
                  <geom name="linac" type="box" size="0.45 0.20 0.20" pos="0.45 0 0" mass="160"
                        rgba="0.85 0.85 0.9 1"/>
                  <site name="source" pos="0.20 0 0"/>
                  <site name="beam" pos="0.90 0 0" size="0.02" rgba="1 0 0 1"/>
                  <site name="focus" pos="1.00 0 0" size="0.015" rgba="0 1 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="target" mocap="true" pos="1.7118 0 0.7577">
      <geom name="needle_tip" type="sphere" size="0.008" contype="0" conaffinity="0" rgba="1 0 0 0.7"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link4" body2="linac"/>
    <exclude body1="link5" body2="linac"/>
    <exclude body1="link3" body2="link5"/>
  </contact>
  <keyframe>
    <!-- treatment pose: beam pointing straight down (-z) onto the couch; focus at the target -->
    <key name="home" qpos="0 0.15 -0.25 0 1.6707963 0" mpos="1.7118 0 0.7577" mquat="1 0 0 0"/>
  </keyframe>
  <actuator>
    <motor name="m1" joint="a1" ctrlrange="-9000 9000"/>
    <motor name="m2" joint="a2" ctrlrange="-14000 14000"/>
    <motor name="m3" joint="a3" ctrlrange="-9000 9000"/>
    <motor name="m4" joint="a4" ctrlrange="-1800 1800"/>
    <motor name="m5" joint="a5" ctrlrange="-1800 1800"/>
    <motor name="m6" joint="a6" ctrlrange="-900 900"/>
  </actuator>
</mujoco>
