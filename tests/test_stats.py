"""Campaign statistics against closed forms and scipy: the Wilson interval, the truncated-normal
dispersion draws, and the campaign plots drawn from plain result data (no engine)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image
from scipy import stats as sps

from starship_mj import montecarlo as mc
from starship_mj.montecarlo_plots import CampaignData, write_plots
from starship_mj.stats import run_table_prefix, wilson_interval

# Closed forms against scipy: both are exact formulas, they differ by floating-point round-off.
ROUND_OFF_REL = 1e-12
# Kolmogorov-Smirnov on a fixed seed (deterministic): reject "same distribution" only below this.
KS_P_MIN = 1e-3
# Draws per KS test / moment check: the sample std of 20000 draws is within ~1.5 % at 99.9 %.
N_DRAWS = 20000
STD_REL_TOL = 0.015


def wilson_closed_form(k: int, n: int, z: float) -> tuple[float, float]:
    """Wilson (1927) score interval, written out: centre +- half-width."""
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return centre - half, centre + half


def test_wilson_interval_equals_the_closed_form() -> None:
    z = sps.norm.ppf(0.975)
    for n in (1, 2, 7, 20, 100, 1000):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            ref_lo, ref_hi = wilson_closed_form(k, n, z)
            assert lo == pytest.approx(max(ref_lo, 0.0), rel=ROUND_OFF_REL, abs=1e-15)
            assert hi == pytest.approx(min(ref_hi, 1.0), rel=ROUND_OFF_REL)


def test_wilson_interval_known_values_and_exact_bounds() -> None:
    z2 = sps.norm.ppf(0.975) ** 2
    # x = 0: the upper bound is z^2 / (n + z^2) (Wilson 1927); p = 1/2 is symmetric.
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z2 / (10 + z2), rel=ROUND_OFF_REL)
    lo, hi = wilson_interval(10, 20)
    assert lo + hi == pytest.approx(1.0, rel=ROUND_OFF_REL)
    # No successes (or no failures): the bound is exactly 0 (or 1), not round-off beside it.
    for n in (1, 3, 10, 200, 1000, 12345):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
    # 990/1000 -> [0.9817, 0.9946] (Newcombe 1998, method 3, recomputed).
    lo, hi = wilson_interval(990, 1000)
    assert (lo, hi) == (pytest.approx(0.98169, abs=5e-5), pytest.approx(0.99456, abs=5e-5))
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no trials: no information
    assert mc.wilson_interval is wilson_interval  # the engine reports the same interval


def test_dispersion_draws_follow_scipy_truncnorm(seed_scenario) -> None:
    # The project keeps its rejection sampler (speed, and stable published draws); scipy's
    # truncated normal is the reference distribution it must reproduce.
    disp = seed_scenario.dispersions
    sigma = mc.sigma_vector(disp)
    z = mc.draw_dispersions(disp, seed=5, runs=N_DRAWS // 10) / sigma
    ref = sps.truncnorm(-mc.TRUNCATION_SIGMA, mc.TRUNCATION_SIGMA)
    pooled = z[:, sigma > 0].ravel()
    assert np.max(np.abs(pooled)) <= mc.TRUNCATION_SIGMA
    assert sps.kstest(pooled, ref.cdf).pvalue > KS_P_MIN
    assert pooled.std() == pytest.approx(ref.std(), rel=STD_REL_TOL)


def test_ks_check_rejects_an_untruncated_normal() -> None:
    # The check above can fail: plain normals (5 % beyond 2 sigma, 0.3 % beyond 3) are rejected.
    rng = np.random.default_rng(0)
    ref = sps.truncnorm(-mc.TRUNCATION_SIGMA, mc.TRUNCATION_SIGMA)
    assert sps.kstest(1.1 * rng.standard_normal(N_DRAWS), ref.cdf).pvalue < KS_P_MIN


# ---------------------------------------------------------------- plots from data alone


def _synthetic_results(runs: int, modes: tuple[str, ...]) -> tuple[dict, dict]:
    """A run table and summary shaped like montecarlo_runs.npz / montecarlo.json, no flights."""
    rng = np.random.default_rng(1)
    table: dict[str, np.ndarray] = {"run": np.arange(runs)}
    summary: dict = {
        "runs": runs,
        "seed": 1,
        "criteria": {
            "max_v_up_m_s": 2.0,
            "max_v_north_m_s": 1.0,
            "max_north_miss_m": 10.0,
            "max_pitch_deg": 5.0,
            "max_pitch_rate_deg_s": 5.0,
        },
        "scenario": {"final": {"north_m": 0.0}},
        "nominal": {m: {"landed": True} for m in modes},
    }
    for mode in modes:
        prefix = run_table_prefix(mode)
        v_up = np.abs(rng.normal(0.0, 1.5, runs))
        landed = v_up <= 2.0
        table[prefix + "landed"] = landed
        table[prefix + "touchdown"] = np.ones(runs, bool)
        table[prefix + "outcome"] = np.where(landed, "landed", "hard_landing")
        table[prefix + "time_s"] = 8.8 + rng.normal(0, 0.1, runs)
        table[prefix + "v_up_m_s"] = -v_up
        for name in ("v_north_m_s", "north_m", "pitch_deg", "pitch_rate_deg_s"):
            table[prefix + name] = rng.normal(0.0, 1.0, runs)
        summary[mode] = {"landed_fraction": float(landed.mean())}
    return table, summary


def test_campaign_plots_are_drawn_from_the_result_files(tmp_path) -> None:
    modes = ("open-loop", "tracking", "pd")  # a third mode, as the next controllers add
    table, summary = _synthetic_results(60, modes)
    np.savez(tmp_path / "montecarlo_runs.npz", **table)
    (tmp_path / "montecarlo.json").write_text(json.dumps(summary), encoding="utf-8")
    data = CampaignData.from_folder(tmp_path)
    assert data.modes == modes and data.runs == 60
    np.testing.assert_array_equal(data.column("pd", "landed"), table["pd_landed"])
    paths = write_plots(table, summary, tmp_path)
    assert [p.name for p in paths] == [
        "montecarlo_scatter.png",
        "montecarlo_histograms.png",
        "montecarlo_landed.png",
    ]
    for path in paths:
        pixels = np.asarray(Image.open(path).convert("L"), dtype=float)
        assert pixels.std() > 1.0, f"{path.name} is blank"
