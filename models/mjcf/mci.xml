<!--
  Motion compensation instrument (MCI) of Yuen et al. (2009), Section 3: one DOF.
  A linear ball-bearing stage (slide joint along x) carries the moving coil of a voice-coil motor
  and the anchor driver; a potentiometer reads the stage position.  The target platform is a mocap
  body that the simulation moves along the mitral trajectory.

  Geometry: the tool points along -x and the target platform sits on its -x side, so a positive
  target displacement (+x, the direction of the template's rapid recoil, "towards the operator" in
  Section 7) drives the platform into the tool.  At q = 0 and zero target displacement the tool tip
  (site "tip", x = -0.080) touches the platform's near face (x = -0.0815 + 0.0015 = -0.080).
  The compliant pad (Section 5.1: 0.5 cm foam, 4.5 N/mm with the pen) is not a MuJoCo contact:
  models/mci.py applies it as a smooth one-sided spring (``contact_force``).

  SI units (m, kg, s, N).  Numbers taken from the paper: 5.4 cm range of motion (hard limits at
  +-27 mm), friction force below 0.009 N (frictionloss 0.008 N), accelerations up to 17.5 m/s^2
  (actuator force range +-m*17.5 = +-1.75 N for the assumed moving mass).  The moving mass (0.1 kg:
  coil + carriage + anchor driver) is NOT stated in the paper; it is an assumption of this model.
  models/mci.py builds the constraint-free variant used by MJX (limits and friction as smooth
  forces) from this file.
-->
<mujoco model="mci">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 0"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 -0.3 0.4" dir="0 1 -1"/>
    <geom name="base" type="box" size="0.06 0.012 0.004" pos="0 0 -0.012" rgba="0.5 0.5 0.55 1"/>
    <body name="carriage" pos="0 0 0">
      <joint name="slide" type="slide" axis="1 0 0" range="-0.027 0.027" limited="true"
             frictionloss="0.008" damping="0" armature="0"/>
      <geom name="carriage" type="box" size="0.015 0.01 0.006" mass="0.085" rgba="0.2 0.4 0.8 1"/>
      <geom name="anchor_driver" type="capsule" fromto="-0.015 0 0 -0.08 0 0" size="0.00105"
            mass="0.015" rgba="0.8 0.8 0.8 1"/>
      <site name="tip" pos="-0.08 0 0" size="0.002"/>
    </body>
    <body name="target" mocap="true" pos="-0.0815 0 0">
      <geom name="platform" type="box" size="0.0015 0.015 0.015" rgba="0.9 0.3 0.3 0.6"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="voice_coil" joint="slide" gear="1" ctrlrange="-1.75 1.75"/>
  </actuator>
  <sensor>
    <jointpos name="potentiometer" joint="slide"/>
  </sensor>
</mujoco>
