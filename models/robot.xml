<!--
  Pioneer-class differential-drive robot (about the size of a Pioneer 3-DX).

  Chassis: a cylinder of 0.22 m radius inside a 0.265 m bumper ring, 8 kg; the bumper is the footprint (it
  encloses the wheels, so nothing else of the robot touches an obstacle first). Two driven wheels of
  0.0975 m radius, 0.33 m apart, on hinge joints with velocity actuators (max 12 rad/s, about 1.2 m/s).
  A frictionless passive caster at the back. A ring of rangefinder sites at 0.30 m height, ray 0 along +x
  (the heading), counter-clockwise; the simulation replaces the ring when a scenario asks for another ray
  count. Follows MuJoCo Menagerie conventions: the robot file holds only the robot; scene.xml adds the
  world. Visual geoms are in group 2, collision geoms in group 3 (wheel collisions are spheres).
-->
<mujoco model="pioneer">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.002" integrator="implicitfast"/>

  <default>
    <default class="pioneer">
      <geom contype="1" conaffinity="1" friction="1.0 0.005 0.0001" solref="0.005 1"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" density="0"/>
      </default>
      <default class="collision">
        <geom group="3"/>
      </default>
      <default class="wheel">
        <joint type="hinge" axis="0 1 0" damping="0.01" armature="0.002"/>
        <!-- A sphere rolls with one smooth contact point; a cylinder's rim contacts make the robot hop. -->
        <geom type="sphere" size="0.0975" mass="0.5" friction="1.2 0.005 0.0001" group="3"/>
        <default class="wheel_visual">
          <geom rgba="0.1 0.1 0.1 1" group="2" contype="0" conaffinity="0" mass="0"/>
        </default>
      </default>
      <default class="caster">
        <geom type="sphere" size="0.04" condim="1" friction="0 0 0" mass="0.2" group="3"/>
      </default>
      <default class="rangefinder">
        <site type="sphere" size="0.01" rgba="1 0.3 0.1 1" group="4"/>
      </default>
      <default class="wheel_drive">
        <velocity kv="10.0" ctrlrange="-12 12" forcerange="-8 8"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" pos="0 0 0.0975" childclass="pioneer">
      <freejoint name="root"/>
      <inertial pos="-0.06 0 0.06" mass="8.0" diaginertia="0.12 0.12 0.2"/>
      <geom name="chassis_collision" class="collision" type="cylinder" size="0.265 0.075" pos="0 0 0.1" mass="0"/>
      <geom name="chassis_visual" class="visual" type="cylinder" size="0.22 0.075" pos="0 0 0.1"
            rgba="0.75 0.12 0.1 1"/>
      <geom name="bumper_visual" class="visual" type="cylinder" size="0.265 0.02" pos="0 0 0.05"
            rgba="0.15 0.15 0.15 1"/>
      <geom name="heading_visual" class="visual" type="box" size="0.08 0.015 0.005" pos="0.12 0 0.18"
            rgba="1 1 1 1"/>
      <geom name="caster" class="caster" pos="-0.17 0 -0.0575"/>
      <body name="left_wheel" pos="0 0.165 0">
        <joint name="left_wheel" class="wheel"/>
        <geom name="left_wheel_collision" class="wheel"/>
        <geom name="left_wheel_visual" class="wheel_visual" type="cylinder" size="0.0975 0.025"
              euler="1.5707963 0 0"/>
      </body>
      <body name="right_wheel" pos="0 -0.165 0">
        <joint name="right_wheel" class="wheel"/>
        <geom name="right_wheel_collision" class="wheel"/>
        <geom name="right_wheel_visual" class="wheel_visual" type="cylinder" size="0.0975 0.025"
              euler="1.5707963 0 0"/>
      </body>
      <!-- The rangefinder ignores the body its site is on, so the housing lives here with the sites. -->
      <body name="rangefinder_ring" pos="0 0 0.2025">
        <geom name="rangefinder_housing_visual" class="visual" type="cylinder" size="0.04 0.025"
              rgba="0.2 0.2 0.2 1"/>
        <site name="ray_000" class="rangefinder" zaxis="1.000000 0.000000 0"/>
        <site name="ray_001" class="rangefinder" zaxis="0.984808 0.173648 0"/>
        <site name="ray_002" class="rangefinder" zaxis="0.939693 0.342020 0"/>
        <site name="ray_003" class="rangefinder" zaxis="0.866025 0.500000 0"/>
        <site name="ray_004" class="rangefinder" zaxis="0.766044 0.642788 0"/>
        <site name="ray_005" class="rangefinder" zaxis="0.642788 0.766044 0"/>
        <site name="ray_006" class="rangefinder" zaxis="0.500000 0.866025 0"/>
        <site name="ray_007" class="rangefinder" zaxis="0.342020 0.939693 0"/>
        <site name="ray_008" class="rangefinder" zaxis="0.173648 0.984808 0"/>
        <site name="ray_009" class="rangefinder" zaxis="0.000000 1.000000 0"/>
        <site name="ray_010" class="rangefinder" zaxis="-0.173648 0.984808 0"/>
        <site name="ray_011" class="rangefinder" zaxis="-0.342020 0.939693 0"/>
        <site name="ray_012" class="rangefinder" zaxis="-0.500000 0.866025 0"/>
        <site name="ray_013" class="rangefinder" zaxis="-0.642788 0.766044 0"/>
        <site name="ray_014" class="rangefinder" zaxis="-0.766044 0.642788 0"/>
        <site name="ray_015" class="rangefinder" zaxis="-0.866025 0.500000 0"/>
        <site name="ray_016" class="rangefinder" zaxis="-0.939693 0.342020 0"/>
        <site name="ray_017" class="rangefinder" zaxis="-0.984808 0.173648 0"/>
        <site name="ray_018" class="rangefinder" zaxis="-1.000000 0.000000 0"/>
        <site name="ray_019" class="rangefinder" zaxis="-0.984808 -0.173648 0"/>
        <site name="ray_020" class="rangefinder" zaxis="-0.939693 -0.342020 0"/>
        <site name="ray_021" class="rangefinder" zaxis="-0.866025 -0.500000 0"/>
        <site name="ray_022" class="rangefinder" zaxis="-0.766044 -0.642788 0"/>
        <site name="ray_023" class="rangefinder" zaxis="-0.642788 -0.766044 0"/>
        <site name="ray_024" class="rangefinder" zaxis="-0.500000 -0.866025 0"/>
        <site name="ray_025" class="rangefinder" zaxis="-0.342020 -0.939693 0"/>
        <site name="ray_026" class="rangefinder" zaxis="-0.173648 -0.984808 0"/>
        <site name="ray_027" class="rangefinder" zaxis="-0.000000 -1.000000 0"/>
        <site name="ray_028" class="rangefinder" zaxis="0.173648 -0.984808 0"/>
        <site name="ray_029" class="rangefinder" zaxis="0.342020 -0.939693 0"/>
        <site name="ray_030" class="rangefinder" zaxis="0.500000 -0.866025 0"/>
        <site name="ray_031" class="rangefinder" zaxis="0.642788 -0.766044 0"/>
        <site name="ray_032" class="rangefinder" zaxis="0.766044 -0.642788 0"/>
        <site name="ray_033" class="rangefinder" zaxis="0.866025 -0.500000 0"/>
        <site name="ray_034" class="rangefinder" zaxis="0.939693 -0.342020 0"/>
        <site name="ray_035" class="rangefinder" zaxis="0.984808 -0.173648 0"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left_wheel" class="wheel_drive" joint="left_wheel"/>
    <velocity name="right_wheel" class="wheel_drive" joint="right_wheel"/>
  </actuator>

  <sensor>
    <rangefinder name="range_000" site="ray_000"/>
    <rangefinder name="range_001" site="ray_001"/>
    <rangefinder name="range_002" site="ray_002"/>
    <rangefinder name="range_003" site="ray_003"/>
    <rangefinder name="range_004" site="ray_004"/>
    <rangefinder name="range_005" site="ray_005"/>
    <rangefinder name="range_006" site="ray_006"/>
    <rangefinder name="range_007" site="ray_007"/>
    <rangefinder name="range_008" site="ray_008"/>
    <rangefinder name="range_009" site="ray_009"/>
    <rangefinder name="range_010" site="ray_010"/>
    <rangefinder name="range_011" site="ray_011"/>
    <rangefinder name="range_012" site="ray_012"/>
    <rangefinder name="range_013" site="ray_013"/>
    <rangefinder name="range_014" site="ray_014"/>
    <rangefinder name="range_015" site="ray_015"/>
    <rangefinder name="range_016" site="ray_016"/>
    <rangefinder name="range_017" site="ray_017"/>
    <rangefinder name="range_018" site="ray_018"/>
    <rangefinder name="range_019" site="ray_019"/>
    <rangefinder name="range_020" site="ray_020"/>
    <rangefinder name="range_021" site="ray_021"/>
    <rangefinder name="range_022" site="ray_022"/>
    <rangefinder name="range_023" site="ray_023"/>
    <rangefinder name="range_024" site="ray_024"/>
    <rangefinder name="range_025" site="ray_025"/>
    <rangefinder name="range_026" site="ray_026"/>
    <rangefinder name="range_027" site="ray_027"/>
    <rangefinder name="range_028" site="ray_028"/>
    <rangefinder name="range_029" site="ray_029"/>
    <rangefinder name="range_030" site="ray_030"/>
    <rangefinder name="range_031" site="ray_031"/>
    <rangefinder name="range_032" site="ray_032"/>
    <rangefinder name="range_033" site="ray_033"/>
    <rangefinder name="range_034" site="ray_034"/>
    <rangefinder name="range_035" site="ray_035"/>
  </sensor>
</mujoco>
