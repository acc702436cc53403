<!--
  Starship-like upper stage for the 2-D belly-flop and landing problem (starship-mj).

  Frames and units (SI, radians):
    * World: +X = north, +Z = up, the motion is in the X-Z plane; +Y completes the right-handed frame.
    * Body `vehicle`: origin at the centre of mass (CM), +z along the long axis towards the nose.
      Hull from body z = -20 (feet plane, l_cm below the CM) to z = +30 (nose tip): 50 m long,
      9 m diameter. The gimbal point (site `gimbal_site`) is also at z = -20, as in SPEC section 1.
    * Joints, in qpos order: slide_x (north, m), slide_z (CM altitude, m), pitch (rad, hinge about
      +Y). A pitch angle theta puts the nose at world (X, Z) = (sin theta, cos theta), so theta is
      the SPEC's phi: 0 = upright, -pi/2 = horizontal with the nose pointing south.

  Collision: only geoms named `leg_foot_*` (feet) and `hull_*` (body tube, nose, engine skirt)
  collide, so a contact with the ground is classified by the vehicle geom's name prefix.
  Everything else (legs, flaps, engine bells, heat shield) is visual only (class `visual`).

  This file is the seed vehicle written out by hand. The harness builds every vehicle, this one
  included, from the scenario's length, diameter and CM position (starship_mj/vehicle_spec.py,
  docs/vehicle.md); tests/test_vehicle_spec.py checks that the seed's build compiles to exactly
  this file's model. Mass and inertia below are the seed's (roll: the solid cylinder's
  m r^2 / 2); the harness takes them from the scenario. The project applies its own
  aerodynamics, hence density = viscosity = 0.
-->
<mujoco model="starship">
  <compiler angle="radian" autolimits="true"/>

  <!-- 1/600 s divides both 1/50 s (50 Hz control) and 1/30 s (30 fps video) exactly. -->
  <option timestep="0.0016666666666666668" integrator="RK4" gravity="0 0 -9.81"
    density="0" viscosity="0"/>

  <default>
    <default class="starship">
      <geom contype="0" conaffinity="0" group="2" material="stainless"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="collision">
        <!-- Mass-normalised soft contact: time constant 8 ms (about 5 timesteps), damping
             ratio 3 (over-damped, like a leg shock absorber): a 5 m/s touchdown compresses
             about 2 cm and does not lift off again; at rest the feet sink well under 1 mm. -->
        <geom contype="1" conaffinity="1" group="3" condim="3" friction="1 0.005 0.0001"
          solref="0.008 3" solimp="0.95 0.99 0.002 0.5 2" margin="0" priority="1"/>
        <default class="foot">
          <geom type="box" size="0.45 0.45 0.1" material="foot_steel" group="2"/>
        </default>
      </default>
      <default class="leg">
        <geom type="capsule" size="0.22" material="leg_steel" contype="0" conaffinity="0"/>
      </default>
      <default class="flap">
        <geom type="box" material="heat_tile" contype="0" conaffinity="0"/>
      </default>
      <default class="bell">
        <geom type="mesh" material="engine_bell" contype="0" conaffinity="0"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="stainless" rgba="0.76 0.78 0.80 1" specular="0.9" shininess="0.7"
      reflectance="0"/>
    <material name="heat_tile" rgba="0.07 0.07 0.08 1" specular="0.2" shininess="0.2"/>
    <material name="engine_bell" rgba="0.30 0.26 0.24 1" specular="0.6" shininess="0.5"/>
    <material name="leg_steel" rgba="0.45 0.46 0.48 1" specular="0.5" shininess="0.4"/>
    <material name="foot_steel" rgba="0.25 0.25 0.27 1" specular="0.3" shininess="0.3"/>

    <!-- Tangent ogive, 4.5 m base radius, 9 m long; vertices in the geom frame (base at z = 0). -->
    <mesh name="nose_mesh"
      vertex="4.500 0.000 0.000  4.157 1.722 0.000  3.182 3.182 0.000  1.722 4.157 0.000
          0.000 4.500 0.000  -1.722 4.157 0.000  -3.182 3.182 0.000  -4.157 1.722 0.000
          -4.500 0.000 0.000  -4.157 -1.722 0.000  -3.182 -3.182 0.000  -1.722 -4.157 0.000
          0.000 -4.500 0.000  1.722 -4.157 0.000  3.182 -3.182 0.000  4.157 -1.722 0.000
          4.400 0.000 1.500  4.065 1.684 1.500  3.111 3.111 1.500  1.684 4.065 1.500
          0.000 4.400 1.500  -1.684 4.065 1.500  -3.111 3.111 1.500  -4.065 1.684 1.500
          -4.400 0.000 1.500  -4.065 -1.684 1.500  -3.111 -3.111 1.500  -1.684 -4.065 1.500
          0.000 -4.400 1.500  1.684 -4.065 1.500  3.111 -3.111 1.500  4.065 -1.684 1.500
          4.093 0.000 3.000  3.781 1.566 3.000  2.894 2.894 3.000  1.566 3.781 3.000
          0.000 4.093 3.000  -1.566 3.781 3.000  -2.894 2.894 3.000  -3.781 1.566 3.000
          -4.093 0.000 3.000  -3.781 -1.566 3.000  -2.894 -2.894 3.000  -1.566 -3.781 3.000
          0.000 -4.093 3.000  1.566 -3.781 3.000  2.894 -2.894 3.000  3.781 -1.566 3.000
          3.561 0.000 4.500  3.290 1.363 4.500  2.518 2.518 4.500  1.363 3.290 4.500
          0.000 3.561 4.500  -1.363 3.290 4.500  -2.518 2.518 4.500  -3.290 1.363 4.500
          -3.561 0.000 4.500  -3.290 -1.363 4.500  -2.518 -2.518 4.500  -1.363 -3.290 4.500
          0.000 -3.561 4.500  1.363 -3.290 4.500  2.518 -2.518 4.500  3.290 -1.363 4.500
          2.766 0.000 6.000  2.556 1.059 6.000  1.956 1.956 6.000  1.059 2.556 6.000
          0.000 2.766 6.000  -1.059 2.556 6.000  -1.956 1.956 6.000  -2.556 1.059 6.000
          -2.766 0.000 6.000  -2.556 -1.059 6.000  -1.956 -1.956 6.000  -1.059 -2.556 6.000
          0.000 -2.766 6.000  1.059 -2.556 6.000  1.956 -1.956 6.000  2.556 -1.059 6.000
          1.635 0.000 7.500  1.511 0.626 7.500  1.156 1.156 7.500  0.626 1.511 7.500
          0.000 1.635 7.500  -0.626 1.511 7.500  -1.156 1.156 7.500  -1.511 0.626 7.500
          -1.635 0.000 7.500  -1.511 -0.626 7.500  -1.156 -1.156 7.500  -0.626 -1.511 7.500
          0.000 -1.635 7.500  0.626 -1.511 7.500  1.156 -1.156 7.500  1.511 -0.626 7.500
          0.000 0.000 9.000"/>
    <!-- Sea-level engine bell: throat at z = 0, exit plane 1.3 m below. -->
    <mesh name="bell_mesh"
      vertex="0.400 0.000 0.000  0.346 0.200 0.000  0.200 0.346 0.000  0.000 0.400 0.000
          -0.200 0.346 0.000  -0.346 0.200 0.000  -0.400 0.000 0.000  -0.346 -0.200 0.000
          -0.200 -0.346 0.000  0.000 -0.400 0.000  0.200 -0.346 0.000  0.346 -0.200 0.000
          0.800 0.000 -1.300  0.693 0.400 -1.300  0.400 0.693 -1.300  0.000 0.800 -1.300
          -0.400 0.693 -1.300  -0.693 0.400 -1.300  -0.800 0.000 -1.300  -0.693 -0.400 -1.300
          -0.400 -0.693 -1.300  0.000 -0.800 -1.300  0.400 -0.693 -1.300  0.693 -0.400 -1.300"/>
    <!-- Vacuum engine bell: wider and shorter, exit inside the aft skirt footprint. -->
    <mesh name="rvac_mesh"
      vertex="0.550 0.000 0.000  0.476 0.275 0.000  0.275 0.476 0.000  0.000 0.550 0.000
          -0.275 0.476 0.000  -0.476 0.275 0.000  -0.550 0.000 0.000  -0.476 -0.275 0.000
          -0.275 -0.476 0.000  0.000 -0.550 0.000  0.275 -0.476 0.000  0.476 -0.275 0.000
          1.100 0.000 -1.100  0.953 0.550 -1.100  0.550 0.953 -1.100  0.000 1.100 -1.100
          -0.550 0.953 -1.100  -0.953 0.550 -1.100  -1.100 0.000 -1.100  -0.953 -0.550 -1.100
          -0.550 -0.953 -1.100  0.000 -1.100 -1.100  0.550 -0.953 -1.100  0.953 -0.550 -1.100"/>
    <!-- Black heat-shield tiles on the belly (-x) half of the tube, 8 cm proud of the steel. -->
    <mesh name="heat_shield_mesh"
      vertex="0.000 4.580 -18.300  -1.185 4.424 -18.300  -2.290 3.966 -18.300  -3.239 3.239 -18.300
          -3.966 2.290 -18.300  -4.424 1.185 -18.300  -4.580 0.000 -18.300  -4.424 -1.185 -18.300
          -3.966 -2.290 -18.300  -3.239 -3.239 -18.300  -2.290 -3.966 -18.300  -1.185 -4.424 -18.300
          0.000 -4.580 -18.300  0.000 4.580 21.000  -1.185 4.424 21.000  -2.290 3.966 21.000
          -3.239 3.239 21.000  -3.966 2.290 21.000  -4.424 1.185 21.000  -4.580 0.000 21.000
          -4.424 -1.185 21.000  -3.966 -2.290 21.000  -3.239 -3.239 21.000  -2.290 -3.966 21.000
          -1.185 -4.424 21.000  0.000 -4.580 21.000"/>
  </asset>

  <worldbody>
    <body name="vehicle" pos="0 0 0" childclass="starship">
      <inertial pos="0 0 0" mass="181000" diaginertia="3.7708e7 3.7708e7 1832625"/>
      <joint name="slide_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="slide_z" type="slide" axis="0 0 1" damping="0" armature="0"/>
      <joint name="pitch" type="hinge" axis="0 1 0" damping="0" armature="0"/>

      <!-- Collision hull: the tube (z -18.3 .. 21), the nose (z 21 .. 30), the aft skirt. -->
      <geom name="hull_tube" class="collision" type="cylinder" size="4.5 19.65" pos="0 0 1.35"
        material="stainless" group="2"/>
      <geom name="hull_nose" class="collision" type="mesh" mesh="nose_mesh" pos="0 0 21"
        material="stainless" group="2"/>
      <geom name="hull_aft_skirt" class="collision" type="cylinder" size="4.3 0.15"
        pos="0 0 -18.35" material="engine_bell" group="2"/>

      <geom name="heat_shield" class="visual" type="mesh" mesh="heat_shield_mesh"
        material="heat_tile"/>
      <geom name="nose_tip" class="visual" type="sphere" size="0.35" pos="0 0 29.7"
        material="heat_tile"/>

      <!-- Flaps: forward pair near the nose (deployed), aft pair stowed (folded against the hull
           towards the leeward +x side). Thin plates on the +-y sides of the belly. -->
      <geom name="flap_forward_left" class="flap" size="0.12 1.1 2.6" pos="-1.6 5.3 21.2"
        euler="0 0.12 0.35"/>
      <geom name="flap_forward_right" class="flap" size="0.12 1.1 2.6" pos="-1.6 -5.3 21.2"
        euler="0 0.12 -0.35"/>
      <geom name="flap_aft_left" class="flap" size="0.12 1.6 4.8" pos="-0.9 5.1 -12.5"
        euler="0 0 1.1"/>
      <geom name="flap_aft_right" class="flap" size="0.12 1.6 4.8" pos="-0.9 -5.1 -12.5"
        euler="0 0 -1.1"/>

      <!-- Engines: three sea-level bells in the centre, three vacuum bells outboard. -->
      <geom name="engine_sea_level_0" class="bell" mesh="bell_mesh" pos="1.3 0 -18.4"/>
      <geom name="engine_sea_level_1" class="bell" mesh="bell_mesh" pos="-0.65 1.126 -18.4"/>
      <geom name="engine_sea_level_2" class="bell" mesh="bell_mesh" pos="-0.65 -1.126 -18.4"/>
      <geom name="engine_vacuum_0" class="bell" mesh="rvac_mesh" pos="-3.0 0 -18.4"/>
      <geom name="engine_vacuum_1" class="bell" mesh="rvac_mesh" pos="1.5 2.598 -18.4"/>
      <geom name="engine_vacuum_2" class="bell" mesh="rvac_mesh" pos="1.5 -2.598 -18.4"/>

      <!-- Landing legs: six struts from the aft skirt to feet whose soles lie on z = -20. -->
      <geom name="leg_strut_0" class="leg" fromto="3.377 1.950 -15.500 4.330 2.500 -19.700"/>
      <geom name="leg_foot_0" class="foot" pos="4.330 2.500 -19.900" euler="0 0 0.5236"/>
      <geom name="leg_strut_1" class="leg" fromto="0.000 3.900 -15.500 0.000 5.000 -19.700"/>
      <geom name="leg_foot_1" class="foot" pos="0.000 5.000 -19.900" euler="0 0 1.5708"/>
      <geom name="leg_strut_2" class="leg" fromto="-3.377 1.950 -15.500 -4.330 2.500 -19.700"/>
      <geom name="leg_foot_2" class="foot" pos="-4.330 2.500 -19.900" euler="0 0 2.6180"/>
      <geom name="leg_strut_3" class="leg" fromto="-3.377 -1.950 -15.500 -4.330 -2.500 -19.700"/>
      <geom name="leg_foot_3" class="foot" pos="-4.330 -2.500 -19.900" euler="0 0 3.6652"/>
      <geom name="leg_strut_4" class="leg" fromto="0.000 -3.900 -15.500 0.000 -5.000 -19.700"/>
      <geom name="leg_foot_4" class="foot" pos="0.000 -5.000 -19.900" euler="0 0 4.7124"/>
      <geom name="leg_strut_5" class="leg" fromto="3.377 -1.950 -15.500 4.330 -2.500 -19.700"/>
      <geom name="leg_foot_5" class="foot" pos="4.330 -2.500 -19.900" euler="0 0 5.7596"/>

      <camera name="tracking" mode="trackcom" pos="-45 -105 8" xyaxes="0.9191 -0.3939 0 0.0275 0.0642 0.9976" fovy="45"/>

      <site name="gimbal_site" pos="0 0 -20" size="0.3" rgba="1 0.5 0 1" group="4"/>
      <site name="cm_site" pos="0 0 0" size="0.3" rgba="0 1 0 1" group="4"/>
      <site name="nose_site" pos="0 0 30" size="0.3" rgba="0 0 1 1" group="4"/>
    </body>
  </worldbody>
</mujoco>
