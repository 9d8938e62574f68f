<!--
  A 450-class X quadrotor close to the PX4 Iris (PX4-SITL_gazebo-classic models/iris; numbers in
  docs/sources.md). The single source of truth for the vehicle: mjxnav.quadrotor reads mass,
  inertia, rotor positions, yaw coefficients, thrust limits and the motor time constant from the
  compiled model by name, and the controller's mixer is built from them.

  Frames: world z up (gravity -z); body x forward, y left, z up (MuJoCo FLU, not PX4's FRD).

  mjxnav.arena composes this file with a floor, walls and cylinders into one worldbody, so it stays
  a plain single file (no include) and everything vehicle-specific lives in the "quadrotor"
  default class: nothing here changes the defaults of the geoms the arena adds.
-->
<mujoco model="quadrotor">
  <compiler angle="radian" autolimits="true"/>

  <!-- 1 kHz physics (paper Section 2.1: the rate loop runs at 1 kHz), semi-implicit Euler as
       measured in docs/sources.md. Contacts are off: collisions are decided analytically from the
       arena geometry, and the vehicle never touches anything in flight. -->
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <default class="quadrotor">
      <!-- Visual only: no collisions, no mass (the body's inertial element sets the mass), and
           group 1 so that ray casts and renderers can exclude the vehicle (obstacles use 0). -->
      <geom contype="0" conaffinity="0" group="1" mass="0" material="quadrotor_frame"/>
      <site group="1" size="0.01"/>
      <!-- One rotor: thrust T in newtons along the site z axis, so ctrl is the commanded thrust.
           Range [0, f_max] with f_max = k_f w_max^2 = 5.84e-6 * 1100^2 = 7.0664 N (Iris
           motorConstant and maxRotVelocity); the Iris thrust-to-weight is 4 f_max / (m g) = 1.92.
           Motor lag: Iris has 0.0125 s spinning up and 0.025 s spinning down; MuJoCo's filter has
           one constant, so we use their mean, 0.01875 s: a symmetric up-and-down excursion then
           takes as long in total as with the asymmetric motor. filterexact integrates the lag
           exactly (act += (ctrl - act)(1 - exp(-dt / tau))), so the 1 ms step adds no error.
           actearly is off: the force of a step comes from the current act, as in docs/sources.md. -->
      <general dyntype="filterexact" dynprm="0.01875" gaintype="fixed" gainprm="1"
               biastype="none" ctrlrange="0 7.0664" actrange="0 7.0664" actearly="false"/>
    </default>
  </default>

  <asset>
    <!-- mjx.ray indexes mat_rgba and crashes on a model without materials (docs/sources.md). -->
    <material name="quadrotor_frame" rgba="0.15 0.15 0.18 1"/>
    <material name="quadrotor_front" rgba="0.85 0.2 0.15 1"/>
    <material name="quadrotor_prop" rgba="0.6 0.65 0.7 0.5"/>
  </asset>

  <worldbody>
    <body name="quadrotor" pos="0 0 1" childclass="quadrotor">
      <freejoint name="quadrotor_root"/>
      <!-- Iris: 1.5 kg, principal inertia 0.029125, 0.029125, 0.055225 kg m^2, centre of mass at
           the body origin (mjxnav.quadrotor checks both the position and the orientation). -->
      <inertial pos="0 0 0" mass="1.5" diaginertia="0.029125 0.029125 0.055225"/>

      <geom name="quadrotor_hull" type="box" size="0.1 0.06 0.03"/>
      <geom name="quadrotor_nose" type="box" size="0.02 0.04 0.02" pos="0.11 0 0"
            material="quadrotor_front"/>
      <geom name="quadrotor_arm_fr" type="capsule" size="0.008" fromto="0 0 0 0.13 -0.22 0.015"/>
      <geom name="quadrotor_arm_bl" type="capsule" size="0.008" fromto="0 0 0 -0.13 0.22 0.015"/>
      <geom name="quadrotor_arm_fl" type="capsule" size="0.008" fromto="0 0 0 0.13 0.22 0.015"/>
      <geom name="quadrotor_arm_br" type="capsule" size="0.008" fromto="0 0 0 -0.13 -0.22 0.015"/>
      <!-- 10-inch propellers (0.127 m radius) drawn as thin discs. -->
      <geom name="quadrotor_prop_fr" type="cylinder" size="0.127 0.003" pos="0.13 -0.22 0.023"
            material="quadrotor_prop"/>
      <geom name="quadrotor_prop_bl" type="cylinder" size="0.127 0.003" pos="-0.13 0.22 0.023"
            material="quadrotor_prop"/>
      <geom name="quadrotor_prop_fl" type="cylinder" size="0.127 0.003" pos="0.13 0.22 0.023"
            material="quadrotor_prop"/>
      <geom name="quadrotor_prop_br" type="cylinder" size="0.127 0.003" pos="-0.13 -0.22 0.023"
            material="quadrotor_prop"/>

      <!-- Rotor hubs, Iris positions (+-0.13 m forward, +-0.22 m lateral, 0.023 m up), numbered
           as PX4's quad-X: 1 front right, 2 back left, 3 front left, 4 back right. -->
      <site name="rotor_fr" pos="0.13 -0.22 0.023"/>
      <site name="rotor_bl" pos="-0.13 0.22 0.023"/>
      <site name="rotor_fl" pos="0.13 0.22 0.023"/>
      <site name="rotor_br" pos="-0.13 -0.22 0.023"/>

      <!-- Chase camera: 2 m behind, 0.8 m above, looking along the world x axis and down. -->
      <camera name="chase" mode="track" pos="-2 0 0.8" xyaxes="0 -1 0 0.37 0 0.93"/>
      <!-- Forward-looking camera on the nose, fixed to the body. -->
      <camera name="fpv" mode="fixed" pos="0.14 0 0" xyaxes="0 -1 0 0 0 1"/>
    </body>
  </worldbody>

  <actuator>
    <!-- gear = (force 0 0 1, moment 0 0 +-0.06): thrust along the site z axis and a rotor drag
         yaw moment of 0.06 m x T (Iris momentConstant, docs/sources.md).
         A rotor spinning counter-clockwise seen from above (PX4 motors 1 and 2) pushes the body
         clockwise, so its moment is -0.06 T; the other diagonal spins clockwise, +0.06 T. -->
    <general name="rotor_fr" class="quadrotor" site="rotor_fr" gear="0 0 1 0 0 -0.06"/>
    <general name="rotor_bl" class="quadrotor" site="rotor_bl" gear="0 0 1 0 0 -0.06"/>
    <general name="rotor_fl" class="quadrotor" site="rotor_fl" gear="0 0 1 0 0 0.06"/>
    <general name="rotor_br" class="quadrotor" site="rotor_br" gear="0 0 1 0 0 0.06"/>
  </actuator>
</mujoco>
