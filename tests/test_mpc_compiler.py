"""The MPC's compiled re-planners (``[mpc] compiled``, ``starship_mj/guidance/mpc.py``) on a
machine without a C compiler, or with ``STARSHIP_MJ_NO_NATIVE`` set: the re-plans run on
CasADi's virtual machine (the same re-plans), as the native flight and the navigation filter
fall back to their references."""

from __future__ import annotations

import pytest
from test_native import realistic_solution  # noqa: F401  (the realistic preset's plan)

from starship_mj import cbuild, guidance
from starship_mj.errors import EnvironmentFailure


def _no_compiler() -> str:
    raise EnvironmentFailure("compiled C code needs a C compiler (cc or gcc) on PATH")


@pytest.mark.parametrize("why", ["no compiler", "no native"])
def test_the_mpc_replans_on_the_virtual_machine_without_compiled_code(
    realistic_solution,  # noqa: F811
    monkeypatch,
    why,
):
    realistic_plan = realistic_solution
    assert realistic_plan.scenario.mpc.compiled  # the default asks for compiled re-plans
    if why == "no compiler":
        monkeypatch.setattr(cbuild, "compiler", _no_compiler)
    else:
        monkeypatch.setenv(cbuild.DISABLE_ENV, "1")
    controller = guidance.make_controller(
        "mpc", realistic_plan.trajectory, realistic_plan.scenario, latency_default="budget"
    )
    solver = controller.replanner.nlp.solver
    kinds = {solver.get_function(name).class_name() for name in solver.get_function()}
    assert "External" not in kinds
