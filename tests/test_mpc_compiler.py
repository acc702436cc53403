"""The MPC's compiled re-planners (``[mpc] compiled``, ``starship_mj/guidance/mpc.py``) on a
machine without a C compiler: the re-plans run on CasADi's virtual machine (the same re-plans),
as the native flight and the navigation filter fall back to their references."""

from __future__ import annotations

from test_native import realistic_solution  # noqa: F401  (the realistic preset's plan)

from starship_mj import cbuild, guidance
from starship_mj.errors import EnvironmentFailure


def test_without_a_c_compiler_the_mpc_replans_on_the_virtual_machine(
    realistic_solution,  # noqa: F811
    monkeypatch,
):
    realistic_plan = realistic_solution
    assert realistic_plan.scenario.mpc.compiled  # the default asks for compiled re-plans

    def no_compiler() -> str:
        raise EnvironmentFailure("compiled C code needs a C compiler (cc or gcc) on PATH")

    monkeypatch.setattr(cbuild, "compiler", no_compiler)
    controller = guidance.make_controller(
        "mpc", realistic_plan.trajectory, realistic_plan.scenario, latency_default="budget"
    )
    solver = controller.replanner.nlp.solver
    kinds = {solver.get_function(name).class_name() for name in solver.get_function()}
    assert "External" not in kinds
