<!-- A tiny robot for the docs and tests of galilai_envs.custom: a torso on two slides (x, z) over a
     floor, and a two-link leg (thigh, shin) with a motor at the hip and at the knee. At qpos0 the
     straight leg stands on the floor (its foot touches it): experiments start from rest there. -->
<mujoco model="two_link_leg">
  <option timestep="0.005"/>
  <default>
    <geom friction="1 0.1 0.1" density="500"/>
    <joint damping="0.5"/>
  </default>
  <worldbody>
    <!-- MuJoCo takes the larger friction of two geoms in contact: the floor's is low, so the foot's own counts. -->
    <geom name="floor" type="plane" size="5 5 0.1" friction="0.2 0.005 0.0001"/>
    <body name="torso" pos="0 0 0.58">
      <joint name="slide_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="slide_z" type="slide" axis="0 0 1" damping="0"/>
      <geom name="torso_geom" type="box" size="0.1 0.1 0.05"/>
      <body name="thigh" pos="0 0 -0.05">
        <joint name="hip" type="hinge" axis="0 1 0" range="-90 90"/>
        <geom name="thigh_geom" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.03"/>
        <body name="shin" pos="0 0 -0.25">
          <joint name="knee" type="hinge" axis="0 1 0" range="-120 0"/>
          <geom name="foot_geom" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.03"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="hip_motor" joint="hip" gear="10" ctrlrange="-1 1"/>
    <motor name="knee_motor" joint="knee" gear="10" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
