"""starship-mj: solve, verify and fly the optimal belly-flop landing of a Starship-like vehicle.

Layers (data flows one way): :mod:`starship_mj.scenario` -> :mod:`starship_mj.physics` -> engines
(``optimize/`` with CasADi, :mod:`starship_mj.verify` with ``solve_ivp``, the MuJoCo harness) ->
result files -> plots, video and report. :mod:`starship_mj.cli` is a thin layer on top.
"""

__version__ = "0.1.0"
