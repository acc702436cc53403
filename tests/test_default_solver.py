"""The default solver (riccati, docs/optimize.md "Which solver is the default"): how a caller
chooses its evaluations, and what the CLI says when IPOPT answers in its place."""

from __future__ import annotations

from pathlib import Path

import pytest

from optimize import riccati_nlp
from starship_mj.cli import main
from starship_mj.defaults import DEFAULT_SOLVER

OPTIONS = {"tol": 1e-8, "max_iter": 10, "max_cpu_time": 1.0}


def test_the_default_is_riccati_evaluating_in_c() -> None:
    assert DEFAULT_SOLVER == "riccati"
    assert riccati_nlp.riccati_options(OPTIONS).evaluator == riccati_nlp.IPM_EVALUATOR == "c"


def test_evaluations_overrides_the_evaluator_only_within_its_block() -> None:
    with riccati_nlp.evaluations("python"):
        assert riccati_nlp.riccati_options(OPTIONS).evaluator == "python"
        with riccati_nlp.evaluations("c"):
            assert riccati_nlp.riccati_options(OPTIONS).evaluator == "c"
        assert riccati_nlp.riccati_options(OPTIONS).evaluator == "python"
    assert riccati_nlp.riccati_options(OPTIONS).evaluator == riccati_nlp.IPM_EVALUATOR


def test_the_cli_says_when_ipopt_solved_in_riccatis_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))  # no cc, no gcc
    monkeypatch.setenv("CC", "cc")
    out = tmp_path / "sol"
    assert main(["solve", "--out", str(out), "--nodes", "12", "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert (
        "solve: IPOPT solved it after riccati: compiled C code needs a C compiler (cc or gcc) "
        "on PATH"
    ) in printed
