<!--
  The world of every sdaenav episode: floor, light, the robot, and the default classes of the obstacles.
  The simulation (sim/world.py) adds arena walls, static obstacles and moving obstacles from a scenario file.
  Moving obstacles are mocap bodies (kinematic: positions set by their motion model each physics step) with
  collision geoms, so contact with the robot is real.
-->
<mujoco model="sdaenav_scene">
  <include file="robot.xml"/>

  <statistic center="6 5 0" extent="12"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-90" elevation="-60"/>
  </visual>

  <default>
    <default class="obstacle">
      <geom contype="1" conaffinity="1" group="3" friction="0.8 0.005 0.0001"/>
      <default class="moving_obstacle">
        <geom type="cylinder" size="0.3 0.6" pos="0 0 0.6" rgba="0.2 0.5 0.9 1"/>
      </default>
      <default class="static_box">
        <geom type="box" size="0.5 0.5 0.5" pos="0 0 0.5" rgba="0.55 0.55 0.5 1"/>
      </default>
      <default class="static_cylinder">
        <geom type="cylinder" size="0.5 0.5" pos="0 0 0.5" rgba="0.55 0.55 0.5 1"/>
      </default>
      <default class="wall">
        <geom type="box" rgba="0.4 0.4 0.45 1"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.8" rgb2="0.72 0.72 0.7" width="512"
             height="512" mark="edge" markrgb="0.6 0.6 0.6"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="sun" pos="6 5 12" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="1" group="3"
          friction="1.0 0.005 0.0001"/>
  </worldbody>
</mujoco>
