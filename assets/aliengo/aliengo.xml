<!-- Unitree Aliengo for MuJoCo 3.17, written from the published robot facts (Unitree's BSD-3
     robot description and the HIMLoco training copy of it): kinematics, masses and inertias with
     the fixed rotor links merged into their parents, mechanical joint ranges, joint armature /
     damping / friction identified on a real Aliengo, description torque limits.
     Simple collision geometry: a trunk box, capsules for thighs and calves, foot spheres.
     Joints, actuators and touch sensors are in the Unitree SDK's motor order (FR, FL, RR, RL;
     hip, thigh, calf), so qpos[7 + i], qvel[6 + i] and ctrl[i] belong to SDK motor i.
     The actuators are plain torque motors: the physics plant closes the motor drivers' PD law
     itself on every physics step; a trainer may turn them into PD servos at load time.
     Terrain geoms added by a scene should use class "terrain" (priority 1), so the ground's
     friction is the one that counts in a foot contact.
     Friction cones are elliptic: with the default pyramidal cones a robot standing still on a
     15 degree incline (friction 1.0) crept downhill by 2-3 cm/s, with elliptic ones by under
     1 mm/s. impratio stays 1: at 10 the trainer's 5 ms step (PD servos) no longer simulated the
     same gait (a policy that walks at 1 ms fell there at once). -->
<mujoco model="aliengo">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" solver="Newton" iterations="20" ls_iterations="20" cone="elliptic"/>
  <size memory="4M"/>

  <default>
    <default class="aliengo">
      <geom contype="1" conaffinity="0" condim="3" friction="0.8 0.02 0.01" density="0"/>
      <joint limited="true"/>
      <motor ctrllimited="true"/>
      <default class="hip">
        <joint axis="1 0 0" range="-1.2217 1.2217"/>
        <motor ctrlrange="-35.278 35.278" forcerange="-35.278 35.278"/>
      </default>
      <default class="thigh">
        <joint axis="0 1 0" range="-2.094 4.189"/>
        <motor ctrlrange="-35.278 35.278" forcerange="-35.278 35.278"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.775 -0.646"/>
        <motor ctrlrange="-44.4 44.4" forcerange="-44.4 44.4"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="1" density="0"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.0265" condim="3" priority="0"/>
      </default>
    </default>
    <default class="terrain">
      <geom contype="0" conaffinity="1" condim="3" priority="1" friction="1.0 0.005 0.0001" rgba="0.55 0.58 0.6 1"/>
    </default>
  </default>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.42 0.46 0.5" rgb2="0.5 0.54 0.58" width="512" height="512" mark="edge" markrgb="0.3 0.32 0.35"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.05"/>
    <material name="body" rgba="0.16 0.17 0.19 1"/>
    <material name="leg" rgba="0.22 0.23 0.25 1"/>
    <material name="plate" rgba="0.85 0.86 0.88 1"/>
    <material name="tag" rgba="0.05 0.05 0.05 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0.3 0.2 -1" directional="true" castshadow="true" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" class="terrain" type="plane" size="0 0 0.05" material="grid"/>
    <body name="trunk" pos="0 0 0.40" childclass="aliengo">
      <freejoint name="root"/>
      <inertial mass="12.229" pos="0.00839 0.00366 0.00026" fullinertia="0.0541269 0.2587609 0.2843961 0.0016848 0.0002346 0.0001192"/>
      <geom name="trunk" type="box" size="0.3235 0.075 0.056" material="body"/>
      <!-- The landing plate (50 x 40 cm) with the AprilTag at its centre; its mass is in the trunk's. -->
      <geom name="plate" type="box" size="0.25 0.20 0.003" pos="0 0 0.059" material="plate"/>
      <geom name="tag" class="visual" type="box" size="0.06 0.06 0.0005" pos="0 0 0.0625" material="tag"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <body name="FR_hip" pos="0.2407 -0.051 0">
        <inertial mass="2.139" pos="-0.02068 -0.01614 -1e-05" fullinertia="0.0025593 0.0041316 0.0043277 0.0006423 1.9e-06 -1.3e-06"/>
        <joint name="FR_hip_joint" class="hip" armature="0.0096" damping="0.1" frictionloss="0.4756"/>
        <geom name="FR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" zaxis="0 1 0" material="leg"/>
        <body name="FR_thigh" pos="0 -0.0868 0">
          <inertial mass="0.771" pos="-0.00465 0.02028 -0.03995" fullinertia="0.005578 0.0047344 0.0014936 -6.91e-05 -0.0003484 -0.0006145"/>
          <joint name="FR_thigh_joint" class="thigh" armature="0.0126" damping="0.2542" frictionloss="0.2558"/>
          <geom name="FR_thigh" type="capsule" size="0.022" fromto="0 0 -0.02 0 0 -0.23" material="leg"/>
          <body name="FR_calf" pos="0 0 -0.25">
            <inertial mass="0.267" pos="0.00216 -5e-05 -0.16667" fullinertia="0.0026835 0.0026961 5.48e-05 0 -8.1e-06 8e-07"/>
            <joint name="FR_calf_joint" class="calf" armature="0.017" damping="0.315" frictionloss="0.1965"/>
            <geom name="FR_calf" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.215" material="leg"/>
            <geom name="FR_foot" class="foot" pos="0 0 -0.25" material="body"/>
            <site name="FR_foot" pos="0 0 -0.25" type="sphere" size="0.03"/>
          </body>
        </body>
      </body>
      <body name="FL_hip" pos="0.2407 0.051 0">
        <inertial mass="2.139" pos="-0.02068 0.01614 -1e-05" fullinertia="0.0025593 0.0041316 0.0043277 -0.0006423 1.9e-06 1.3e-06"/>
        <joint name="FL_hip_joint" class="hip" armature="0.0062" damping="0.1744" frictionloss="0.4168"/>
        <geom name="FL_hip" type="cylinder" size="0.046 0.02" pos="0 0.045 0" zaxis="0 1 0" material="leg"/>
        <body name="FL_thigh" pos="0 0.0868 0">
          <inertial mass="0.771" pos="-0.00465 -0.02028 -0.03995" fullinertia="0.005578 0.0047344 0.0014936 6.91e-05 -0.0003484 0.0006145"/>
          <joint name="FL_thigh_joint" class="thigh" armature="0.0172" damping="0.1396" frictionloss="0.3451"/>
          <geom name="FL_thigh" type="capsule" size="0.022" fromto="0 0 -0.02 0 0 -0.23" material="leg"/>
          <body name="FL_calf" pos="0 0 -0.25">
            <inertial mass="0.267" pos="0.00216 5e-05 -0.16667" fullinertia="0.0026835 0.0026961 5.48e-05 0 -8.1e-06 -8e-07"/>
            <joint name="FL_calf_joint" class="calf" armature="0.0269" damping="0.1588" frictionloss="0.4909"/>
            <geom name="FL_calf" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.215" material="leg"/>
            <geom name="FL_foot" class="foot" pos="0 0 -0.25" material="body"/>
            <site name="FL_foot" pos="0 0 -0.25" type="sphere" size="0.03"/>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.2407 -0.051 0">
        <inertial mass="2.139" pos="0.02068 -0.01614 -1e-05" fullinertia="0.0025593 0.0041316 0.0043277 -0.0006423 -1.9e-06 -1.3e-06"/>
        <joint name="RR_hip_joint" class="hip" armature="0.0119" damping="0.2535" frictionloss="0.6511"/>
        <geom name="RR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" zaxis="0 1 0" material="leg"/>
        <body name="RR_thigh" pos="0 -0.0868 0">
          <inertial mass="0.771" pos="0.00465 0.02028 -0.03995" fullinertia="0.005578 0.0047344 0.0014936 6.91e-05 0.0003484 -0.0006145"/>
          <joint name="RR_thigh_joint" class="thigh" armature="0.015" damping="0.2233" frictionloss="0.2998"/>
          <geom name="RR_thigh" type="capsule" size="0.022" fromto="0 0 -0.02 0 0 -0.23" material="leg"/>
          <body name="RR_calf" pos="0 0 -0.25">
            <inertial mass="0.267" pos="-0.00216 -5e-05 -0.16667" fullinertia="0.0026835 0.0026961 5.48e-05 0 8.1e-06 8e-07"/>
            <joint name="RR_calf_joint" class="calf" armature="0.0249" damping="0.3365" frictionloss="0.4363"/>
            <geom name="RR_calf" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.215" material="leg"/>
            <geom name="RR_foot" class="foot" pos="0 0 -0.25" material="body"/>
            <site name="RR_foot" pos="0 0 -0.25" type="sphere" size="0.03"/>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.2407 0.051 0">
        <inertial mass="2.139" pos="0.02068 0.01614 -1e-05" fullinertia="0.0025593 0.0041316 0.0043277 0.0006423 -1.9e-06 1.3e-06"/>
        <joint name="RL_hip_joint" class="hip" armature="0.0097" damping="0.1832" frictionloss="0.3773"/>
        <geom name="RL_hip" type="cylinder" size="0.046 0.02" pos="0 0.045 0" zaxis="0 1 0" material="leg"/>
        <body name="RL_thigh" pos="0 0.0868 0">
          <inertial mass="0.771" pos="0.00465 -0.02028 -0.03995" fullinertia="0.005578 0.0047344 0.0014936 -6.91e-05 0.0003484 0.0006145"/>
          <joint name="RL_thigh_joint" class="thigh" armature="0.016" damping="0.1884" frictionloss="0.2892"/>
          <geom name="RL_thigh" type="capsule" size="0.022" fromto="0 0 -0.02 0 0 -0.23" material="leg"/>
          <body name="RL_calf" pos="0 0 -0.25">
            <inertial mass="0.267" pos="-0.00216 5e-05 -0.16667" fullinertia="0.0026835 0.0026961 5.48e-05 0 8.1e-06 -8e-07"/>
            <joint name="RL_calf_joint" class="calf" armature="0.0233" damping="0.2531" frictionloss="0.3549"/>
            <geom name="RL_calf" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.215" material="leg"/>
            <geom name="RL_foot" class="foot" pos="0 0 -0.25" material="body"/>
            <site name="RL_foot" pos="0 0 -0.25" type="sphere" size="0.03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FR_hip" joint="FR_hip_joint" class="hip"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" class="thigh"/>
    <motor name="FR_calf" joint="FR_calf_joint" class="calf"/>
    <motor name="FL_hip" joint="FL_hip_joint" class="hip"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" class="thigh"/>
    <motor name="FL_calf" joint="FL_calf_joint" class="calf"/>
    <motor name="RR_hip" joint="RR_hip_joint" class="hip"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" class="thigh"/>
    <motor name="RR_calf" joint="RR_calf_joint" class="calf"/>
    <motor name="RL_hip" joint="RL_hip_joint" class="hip"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" class="thigh"/>
    <motor name="RL_calf" joint="RL_calf_joint" class="calf"/>
  </actuator>

  <sensor>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <touch name="FR_touch" site="FR_foot"/>
    <touch name="FL_touch" site="FL_foot"/>
    <touch name="RR_touch" site="RR_foot"/>
    <touch name="RL_touch" site="RL_foot"/>
  </sensor>

  <keyframe>
    <!-- Standing in the default (policy) pose. -->
    <key name="home" qpos="0 0 0.40 1 0 0 0  0 0.8 -1.5  0 0.8 -1.5  0 0.8 -1.5  0 0.8 -1.5"/>
    <!-- Lying down with the legs folded, as after a damped sit-down; drop it and let it settle. -->
    <key name="lying" qpos="0 0 0.16 1 0 0 0  -0.25 1.25 -2.72  0.25 1.25 -2.72  -0.25 1.25 -2.72  0.25 1.25 -2.72"/>
  </keyframe>
</mujoco>
