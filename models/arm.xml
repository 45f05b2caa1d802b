<!--
  A seated adult's right arm on a welded torso, for jointlimit.

  Frames (MuJoCo world: z up; the person faces -y, toward the "front" camera):
  * torso: a box welded to the world (no joint); the right shoulder is at its -x side.
  * upper_arm: origin at the shoulder centre; its ball joint "shoulder" rotates it
    relative to the torso. The limb axis is the body's -z axis (from shoulder to
    elbow), so at qpos = identity the arm hangs straight down.
  * The neutral direction (the centre of the shoulder cone) is the arm raised 30 degrees
    from hanging, in the scapular plane (30 degrees forward of the frontal plane):
    neutral orientation N = (0.965926, -0.129410, 0.224144, 0), limb direction
    (-0.433, -0.25, -0.866) in the torso frame. A 45 degree half-angle cone about it
    admits the hanging arm (30 degrees off centre) and elevation up to 75 degrees.
    The custom numerics below carry these to jointlimit.attach.
  * forearm: hinge "elbow" about the upper arm's -x axis, 0 (straight) to 145 degrees
    (flexed forward); hand: fixed to the forearm.
  Segment lengths and masses follow adult anthropometric tables (upper arm 0.30 m,
  2.1 kg; forearm 0.26 m, 1.3 kg; hand 0.19 m, 0.5 kg).
-->
<mujoco model="jointlimit_arm">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <numeric name="jointlimit:shoulder:limb_axis" data="0 0 -1"/>
    <numeric name="jointlimit:shoulder:neutral" data="0.965926 -0.129410 0.224144 0"/>
  </custom>

  <visual>
    <global offwidth="800" offheight="600"/>
    <quality shadowsize="1024"/>
  </visual>

  <default>
    <joint damping="0.6" armature="0.02"/>
    <geom type="capsule" rgba="0.86 0.72 0.62 1" condim="3"/>
    <motor ctrllimited="true" ctrlrange="-60 60"/>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.18 0.22 0.26"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="6 6" reflectance="0"/>
    <material name="cone" rgba="0.85 0.2 0.25 0.25"/>
    <mesh name="shoulder_cone" vertex="0.0000 0.0000 0.0000 -0.1010 0.1659 -0.2668 -0.0600 0.1561 -0.2845 -0.0205 0.1381 -0.2990 0.0158 0.1125 -0.3098 0.0477 0.0804 -0.3165 0.0738 0.0429 -0.3188 0.0933 0.0016 -0.3165 0.1053 -0.0421 -0.3099 0.1093 -0.0864 -0.2992 0.1053 -0.1296 -0.2847 0.0933 -0.1700 -0.2670 0.0738 -0.2062 -0.2468 0.0477 -0.2367 -0.2250 0.0158 -0.2603 -0.2022 -0.0205 -0.2762 -0.1794 -0.0600 -0.2837 -0.1575 -0.1010 -0.2825 -0.1374 -0.1421 -0.2728 -0.1197 -0.1815 -0.2547 -0.1051 -0.2179 -0.2292 -0.0943 -0.2498 -0.1970 -0.0877 -0.2759 -0.1596 -0.0854 -0.2954 -0.1182 -0.0876 -0.3073 -0.0746 -0.0942 -0.3114 -0.0303 -0.1050 -0.3073 0.0129 -0.1195 -0.2954 0.0533 -0.1372 -0.2759 0.0895 -0.1573 -0.2498 0.1200 -0.1792 -0.2179 0.1436 -0.2020 -0.1815 0.1595 -0.2247 -0.1421 0.1670 -0.2466" face="0 1 2 0 2 3 0 3 4 0 4 5 0 5 6 0 6 7 0 7 8 0 8 9 0 9 10 0 10 11 0 11 12 0 12 13 0 13 14 0 14 15 0 15 16 0 16 17 0 17 18 0 18 19 0 19 20 0 20 21 0 21 22 0 22 23 0 23 24 0 24 25 0 25 26 0 26 27 0 27 28 0 28 29 0 29 30 0 30 31 0 31 32 0 32 1"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.6 -1.5 2.6" dir="-0.2 0.5 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="2 2 0.1" material="grid" contype="0" conaffinity="0"/>
    <camera name="front" pos="-0.45 -2.0 1.45" xyaxes="0.98 -0.2 0 0.05 0.25 0.97"/>

    <body name="torso" pos="0 0 1.0">
      <geom name="torso" type="box" size="0.17 0.1 0.26" mass="30" rgba="0.45 0.5 0.65 1"/>
      <geom name="head" type="sphere" size="0.1" pos="0 0 0.4" mass="5" rgba="0.86 0.72 0.62 1"/>
      <geom name="neck" size="0.045" fromto="0 0 0.26 0 0 0.31" mass="1"/>
      <geom name="shoulder_cone" type="mesh" mesh="shoulder_cone" material="cone" pos="-0.21 0 0.2"
            contype="0" conaffinity="0" group="2" mass="0"/>
      <site name="shoulder" pos="-0.21 0 0.2" size="0.02" rgba="0.9 0.2 0.2 1"/>

      <body name="upper_arm" pos="-0.21 0 0.2">
        <joint name="shoulder" type="ball" damping="1.0"/>
        <geom name="upper_arm" size="0.045" fromto="0 0 0 0 0 -0.3" mass="2.1"/>
        <site name="elbow_tip" pos="0 0 -0.3" size="0.012" rgba="0.2 0.4 0.9 1"/>

        <body name="forearm" pos="0 0 -0.3">
          <joint name="elbow" type="hinge" axis="-1 0 0" range="0 145"/>
          <geom name="forearm" size="0.035" fromto="0 0 0 0 0 -0.26" mass="1.3"/>

          <body name="hand" pos="0 0 -0.26">
            <geom name="hand" type="box" size="0.012 0.045 0.085" pos="0 0 -0.09" mass="0.5"/>
            <site name="hand_tip" pos="0 0 -0.19" size="0.012" rgba="0.2 0.7 0.3 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="torso" body2="upper_arm"/>
    <exclude body1="torso" body2="forearm"/>
    <exclude body1="torso" body2="hand"/>
  </contact>

  <actuator>
    <motor name="shoulder_x" joint="shoulder" gear="1 0 0"/>
    <motor name="shoulder_y" joint="shoulder" gear="0 1 0"/>
    <motor name="shoulder_z" joint="shoulder" gear="0 0 1"/>
    <motor name="elbow" joint="elbow" gear="1" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
