<!--
  Landing scene for starship-mj: the landing site (landing_site.xml: ground, pad, sky, lights, the
  fixed cameras) and the seed vehicle (starship.xml). starship_mj.vehicle_spec builds the same
  model from a scenario's geometry with MjSpec (the site first, then the vehicle, as here);
  tests/test_vehicle_spec.py checks that the seed's build equals this file's compiled model.
-->
<mujoco model="starship_scene">
  <include file="landing_site.xml"/>
  <include file="starship.xml"/>
</mujoco>
