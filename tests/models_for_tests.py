"""MJCF models that several test modules share."""

# A tiny model with two independent limbs on a welded base, each on a ball joint. The
# limb axes are inferred from the geoms: (0, 0, -1) for both.
TWO_BALLS_XML = """
<mujoco model="two_balls">
  <option timestep="0.002"/>
  <default>
    <joint damping="0.5" armature="0.01"/>
    <geom type="capsule" size="0.04" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="base" pos="0 0 1">
      <body name="limb_a" pos="-0.3 0 0">
        <joint name="hip_a" type="ball"/>
        <geom fromto="0 0 0 0 0 -0.3" mass="1"/>
      </body>
      <body name="limb_b" pos="0.3 0 0">
        <joint name="hip_b" type="ball"/>
        <geom fromto="0 0 0 0 0 -0.3" mass="1"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

# The arm's sizes (nq 5, nv 4) with its hinge first and its ball joint after it: a model
# that a check of sizes alone would take for the arm.
SWAPPED_ARM_XML = """<mujoco><worldbody><body name="torso" pos="0 0 1">
<geom type="sphere" size="0.1" mass="1"/>
<body name="pre"><joint name="elbow" type="hinge" axis="0 1 0" range="0 150"/>
<geom type="sphere" size="0.05" mass="0.5"/>
<body name="upper"><joint name="shoulder" type="ball"/>
<geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="1"/>
</body></body></body></worldbody></mujoco>"""
