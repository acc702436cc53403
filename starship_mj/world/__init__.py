"""The world beyond the plan: wind, actuator dynamics, sensors and navigation (``docs/world.md``).

Pure, engine-free models. Each takes plain numbers (and the scenario's dataclasses) and returns
plain numbers, so the MuJoCo force callback, ``solve_ivp`` and the optimizer can all call them:
:mod:`~starship_mj.world.wind` (:class:`~starship_mj.world.wind.WindField`),
:mod:`~starship_mj.world.actuators`, :mod:`~starship_mj.world.sensors` and
:mod:`~starship_mj.world.ekf`; :func:`~starship_mj.world.build.build_world` builds one flight's.
"""
