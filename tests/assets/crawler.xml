<!-- A small user robot for tests: a free-floating box base with a welded "shoulder"
     body (no joint) carrying two two-joint legs, one leg with an unactuated (passive)
     hinge in the middle, and a tail whose two hinges sit on one body. -->
<mujoco model="crawler">
  <compiler angle="degree"/>
  <option timestep="0.01"/>
  <default>
    <joint damping="0.5" armature="0.1" limited="true" range="-60 60"/>
    <geom contype="1" conaffinity="0" friction="1 0.5 0.5" density="200"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1" conaffinity="1"/>
    <body name="base" pos="0 0 0.4">
      <freejoint name="root"/>
      <geom type="box" size="0.2 0.1 0.05"/>
      <body name="shoulder" pos="0.2 0 0">
        <geom type="sphere" size="0.05"/>
        <body name="leg_a" pos="0 0.1 0">
          <joint name="hip_a" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 0 0 0.2 0" size="0.03"/>
          <body name="shin_a" pos="0 0.2 0">
            <joint name="knee_a" type="hinge" axis="1 0 0"/>
            <geom type="capsule" fromto="0 0 0 0 0.1 -0.3" size="0.03"/>
          </body>
        </body>
        <body name="leg_b" pos="0 -0.1 0">
          <joint name="hip_b" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 0 0 -0.2 0" size="0.03"/>
          <body name="mid_b" pos="0 -0.2 0">
            <joint name="passive_b" type="hinge" axis="0 0 1" range="-5 5"/>
            <geom type="sphere" size="0.03"/>
            <body name="shin_b" pos="0 0 0">
              <joint name="knee_b" type="hinge" axis="-1 0 0"/>
              <geom type="capsule" fromto="0 0 0 0 -0.1 -0.3" size="0.03"/>
            </body>
          </body>
        </body>
      </body>
      <body name="tail" pos="-0.2 0 0">
        <joint name="tail_yaw" type="hinge" axis="0 0 1"/>
        <joint name="tail_pitch" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 -0.3 0 -0.3" size="0.03"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="hip_a" joint="hip_a" gear="30" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="knee_a" joint="knee_a" gear="30" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="hip_b" joint="hip_b" gear="30" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="knee_b" joint="knee_b" gear="30" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="tail_pitch" joint="tail_pitch" gear="20" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="tail_yaw" joint="tail_yaw" gear="20" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
