<!--
  The landing site of starship-mj, without a vehicle: a gridded ground plane at z = 0,
  the landing pad at the origin (the target is north = 0), sky, lights and cameras.

  Cameras (all look along +Y, so world +X = north is screen-right and +Z = up is screen-up; the
  vehicle brings a third, `tracking`, which follows its centre of mass):
    wide     : fixed; shows the whole descent from 550 m to the ground over about +-150 m north.
    pad      : fixed, low, near the pad; for the last seconds and touchdown.
-->
<mujoco model="landing_site">
  <statistic center="0 0 275" extent="300" meansize="5"/>

  <visual>
    <global offwidth="1920" offheight="1080" fovy="45" azimuth="90" elevation="-5"/>
    <headlight ambient="0.35 0.35 0.38" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <!-- znear = 0.003 * extent = 0.9 m, zfar = 60 * extent = 18 km: depth precision enough to keep
         the pad markings from z-fighting with the ground even in the wide view. -->
    <map znear="0.003" zfar="60" shadowclip="2" shadowscale="0.6"/>
    <quality shadowsize="4096" offsamples="4" numslices="16" numstacks="8"/>
    <rgba haze="0.72 0.80 0.90 1"/>
  </visual>

  <asset>
    <texture name="sky_texture" type="skybox" builtin="gradient" rgb1="0.30 0.50 0.78"
      rgb2="0.82 0.88 0.95" width="32" height="192"/>
    <!-- 2 x 2 checker cells per repeat, 0.05 repeats per metre: 10 m grid cells. -->
    <texture name="ground_texture" type="2d" builtin="checker" mark="edge" rgb1="0.42 0.40 0.36"
      rgb2="0.46 0.44 0.40" markrgb="0.62 0.60 0.55" width="400" height="400"/>
    <material name="ground_material" texture="ground_texture" texuniform="true"
      texrepeat="0.05 0.05" reflectance="0"/>
    <material name="pad_concrete" rgba="0.62 0.62 0.60 1" specular="0.1" shininess="0.1"/>
    <material name="pad_marking" rgba="0.95 0.85 0.15 1" specular="0.1" shininess="0.1"
      emission="0.2"/>
    <material name="marker_material" rgba="0.85 0.25 0.15 1"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="-200 -300 800" dir="0.25 0.35 -0.9"
      diffuse="0.75 0.73 0.68" specular="0.3 0.3 0.3" castshadow="true"/>
    <light name="fill_light" directional="true" pos="200 300 400" dir="-0.3 -0.4 -0.8"
      diffuse="0.2 0.22 0.25" specular="0 0 0" castshadow="false"/>

    <!-- The only collision geom of the world: the vehicle's feet and hull touch this. -->
    <geom name="ground" type="plane" size="3000 3000 100" material="ground_material"
      condim="3" friction="1 0.005 0.0001"/>

    <!-- Visual-only pad, 0.05 m proud of the ground so it does not z-fight. -->
    <geom name="landing_pad" type="cylinder" size="22 0.025" pos="0 0 0.025"
      material="pad_concrete" contype="0" conaffinity="0"/>
    <geom name="pad_ring" type="cylinder" size="16 0.03" pos="0 0 0.03" material="pad_marking"
      contype="0" conaffinity="0"/>
    <geom name="pad_ring_inner" type="cylinder" size="14.5 0.035" pos="0 0 0.035"
      material="pad_concrete" contype="0" conaffinity="0"/>
    <geom name="pad_cross_north" type="box" size="8 0.8 0.04" pos="0 0 0.04"
      material="pad_marking" contype="0" conaffinity="0"/>
    <geom name="pad_cross_east" type="box" size="0.8 8 0.04" pos="0 0 0.04"
      material="pad_marking" contype="0" conaffinity="0"/>

    <!-- Scale cues: 10 m tall marker posts every 50 m north along the ground, off the track. -->
    <geom name="marker_north_m100" type="box" size="0.6 0.6 5" pos="-100 40 5"
      material="marker_material" contype="0" conaffinity="0"/>
    <geom name="marker_north_m50" type="box" size="0.6 0.6 5" pos="-50 40 5"
      material="marker_material" contype="0" conaffinity="0"/>
    <geom name="marker_north_p50" type="box" size="0.6 0.6 5" pos="50 40 5"
      material="marker_material" contype="0" conaffinity="0"/>
    <geom name="marker_north_p100" type="box" size="0.6 0.6 5" pos="100 40 5"
      material="marker_material" contype="0" conaffinity="0"/>
    <!-- A 100 m tower beside the pad gives a height reference in the wide view. -->
    <geom name="tower" type="box" size="3 3 50" pos="-30 35 50" material="leg_steel"
      contype="0" conaffinity="0"/>

    <camera name="wide" mode="fixed" pos="0 -900 290" xyaxes="1 0 0 0 0.0333 0.9994"
      fovy="40"/>
    <camera name="pad" mode="fixed" pos="-60 -150 25" xyaxes="0.928 -0.371 0 0.045 0.112 0.993"
      fovy="45"/>
  </worldbody>
</mujoco>
