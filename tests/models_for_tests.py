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
