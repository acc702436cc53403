"""The optimizer: LGR-segment direct collocation of the landing problem, solved by IPOPT.

Public API: :func:`solve` (scenario -> :class:`Solution`), :func:`audit` (Pontryagin checks of a
solution), :func:`diagnose` (the least-violation solve of an infeasible start -> :class:`Diagnosis`)
and :func:`optimize.plots.write_plots`. See ``docs/optimize.md``.
"""

from optimize.audit import AuditReport, audit
from optimize.elastic import Diagnosis, diagnose
from optimize.solution import Solution
from optimize.solve import solve

__all__ = ["AuditReport", "Diagnosis", "Solution", "audit", "diagnose", "solve"]
