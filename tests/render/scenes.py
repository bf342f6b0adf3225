"""Small MJCF scenes for the renderer tests: every primitive type in arbitrary poses."""

PRIMITIVES_XML = """
<mujoco model="primitives">
  <visual><headlight ambient="0.2 0.2 0.2" diffuse="0.6 0.6 0.6"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="blue" rgba="0.1 0.2 0.9 1"/></asset>
  <worldbody>
    <light name="key" pos="0.3 -0.4 1.5" dir="0 0 -1" directional="true" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.4 0.5 0.4 1"/>
    <geom name="tile" type="plane" size="0.15 0.1 0.1" pos="-0.3 0.35 0.06" euler="20 -15 30" rgba="0.9 0.9 0.2 1"/>
    <geom name="ghost" type="box" size="0.2 0.2 0.2" pos="0 0 0.3" rgba="1 0 0 0"/>
    <geom name="hidden_group" type="sphere" size="0.25" pos="0 0 0.3" group="4"/>
    <body name="b_box" pos="0.2 0.1 0.12" euler="30 40 10">
      <freejoint/>
      <geom name="box" type="box" size="0.08 0.05 0.03" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="b_sphere" pos="-0.15 -0.1 0.1">
      <freejoint/>
      <geom name="sphere" type="sphere" size="0.07" rgba="0.1 0.9 0.1 1"/>
    </body>
    <body name="b_capsule" pos="0.05 -0.25 0.15" euler="60 20 -40">
      <freejoint/>
      <geom name="capsule" type="capsule" size="0.03 0.09" material="blue"/>
    </body>
    <body name="b_cylinder" pos="-0.25 0.15 0.12" euler="-30 70 0">
      <freejoint/>
      <geom name="cylinder" type="cylinder" size="0.05 0.06" rgba="0.8 0.4 0.1 1"/>
    </body>
    <body name="b_ellipsoid" pos="0.3 -0.2 0.1" euler="10 -50 80">
      <freejoint/>
      <geom name="ellipsoid" type="ellipsoid" size="0.09 0.04 0.06" rgba="0.6 0.2 0.7 1"/>
    </body>
    <body name="arm" pos="0 0.3 0.3">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="link" type="capsule" fromto="0 0 0 0.25 0 0" size="0.02" rgba="0.3 0.3 0.3 1"/>
      <camera name="onboard" pos="0.1 0 0.15" xyaxes="1 0 0 0 0.6 0.8" fovy="70"/>
    </body>
    <camera name="top" pos="0 0 1.2" fovy="60"/>
    <camera name="oblique" pos="0.7 -0.8 0.6" xyaxes="0.75 0.66 0 -0.3 0.34 0.89" fovy="50"/>
    <camera name="close" pos="0.0 -0.35 0.12" xyaxes="1 0 0 0 0.2 1" fovy="90"/>
  </worldbody>
</mujoco>
"""

# One sphere in front of a camera, lit by the headlight only: for the shading check.
SPHERE_XML = """
<mujoco model="sphere">
  <visual><headlight ambient="0.15 0.1 0.05" diffuse="0.7 0.8 0.9"/></visual>
  <worldbody>
    <geom name="ball" type="sphere" size="0.2" pos="0 0 0" rgba="0.8 0.6 0.4 1" contype="0" conaffinity="0"/>
    <geom name="floor" type="plane" size="0 0 0.1" pos="0 0 -0.5" rgba="0.3 0.6 0.9 1" contype="0" conaffinity="0"/>
    <camera name="front" pos="0.2 -1 0.3" xyaxes="1 0 0 0 0.3 1" fovy="45"/>
  </worldbody>
</mujoco>
"""


# One camera inside each closed primitive: depth is then the distance to where the ray leaves it.
INSIDE_XML = """
<mujoco model="inside">
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="sphere" type="sphere" size="0.3" pos="0 0 0" euler="10 20 30"/>
    <geom name="box" type="box" size="0.3 0.2 0.25" pos="2 0 0" euler="10 20 30"/>
    <geom name="capsule" type="capsule" size="0.2 0.3" pos="4 0 0" euler="10 20 30"/>
    <geom name="cylinder" type="cylinder" size="0.25 0.3" pos="6 0 0" euler="10 20 30"/>
    <geom name="ellipsoid" type="ellipsoid" size="0.3 0.25 0.35" pos="8 0 0" euler="10 20 30"/>
    <camera name="in_sphere" pos="-0.02 0.03 -0.01" xyaxes="1 0 0 0 0.8 0.6" fovy="120"/>
    <camera name="in_box" pos="1.98 0.03 -0.01" xyaxes="1 0 0 0 0.8 0.6" fovy="120"/>
    <camera name="in_capsule" pos="3.98 0.03 0.1" xyaxes="1 0 0 0 0.8 0.6" fovy="120"/>
    <camera name="in_cylinder" pos="5.98 0.03 -0.01" xyaxes="1 0 0 0 0.8 0.6" fovy="120"/>
    <camera name="in_ellipsoid" pos="7.98 0.03 -0.01" xyaxes="1 0 0 0 0.8 0.6" fovy="120"/>
  </worldbody>
</mujoco>
"""
