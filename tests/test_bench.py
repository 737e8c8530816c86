"""The benchmark's plumbing on a tiny grid: schema, JSON-ability, finite positive times (no timing targets)."""

import importlib.util
import json
import math

import pytest

from cilqr_agent.tools.bench import run_bench


def _positive_finite(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


def test_run_bench_tiny_grid_schema_and_times():
    with_ipopt = importlib.util.find_spec("casadi") is not None
    steps = 3
    results = run_bench(horizons=(10,), obstacle_counts=(1,), steps=steps, seed=3, ipopt=with_ipopt)

    json.dumps(results, allow_nan=False)  # strict JSON: no NaN or infinities anywhere
    assert {"machine", "config", "scenario", "settings", "ipopt", "first_call_s", "cells",
            "wall_time_s"} <= set(results)
    assert {"platform", "cpu_count", "numpy", "numba", "casadi"} <= set(results["machine"])
    assert results["config"]["horizon"] == 30  # the base config; each cell replaces the horizon
    assert results["ipopt"]["enabled"] is with_ipopt
    assert _positive_finite(results["first_call_s"])

    (cell,) = results["cells"]
    assert (cell["horizon"], cell["obstacles"]) == (10, 1)
    assert len(cell["samples"]) == steps + 1
    for mode, count in (("cold", steps + 1), ("warm", steps)):
        summary = cell[mode]["cilqr"]
        assert summary["samples"] == count
        for key in ("median_ms", "p95_ms", "mean_ms", "min_ms", "max_ms"):
            assert _positive_finite(summary[key]), (mode, key, summary[key])
        assert summary["p95_ms"] >= summary["median_ms"]
        assert summary["mean_iterations"] >= 0
        assert sum(summary["status_counts"].values()) == count
        assert summary["max_violation"] >= 0
        if with_ipopt:
            ipopt = cell[mode]["ipopt"]
            assert ipopt["samples"] == count
            assert _positive_finite(ipopt["median_ms"]) and _positive_finite(ipopt["p95_ms"])
            assert sum(ipopt["status_counts"].values()) == count
            assert _positive_finite(cell[mode]["comparison"]["time_ratio"])
            if cell[mode]["comparison"]["compared"]:
                assert _positive_finite(cell[mode]["comparison"]["cost_ratio_median"])
        else:
            assert "ipopt" not in cell[mode]

    # The shared evaluation reproduces the solver's own objective and violations on its plans.
    for entry in cell["samples"]:
        for mode in ("cold", "warm"):
            sample = entry.get(f"cilqr_{mode}")
            if sample is None:
                continue
            assert math.isclose(sample["objective"], sample["solver_objective"], rel_tol=1e-9, abs_tol=1e-12)
            assert math.isclose(sample["max_violation"], sample["solver_max_violation"], rel_tol=1e-9,
                                abs_tol=1e-12)


def test_stage_times_add_up_per_stage_and_keep_each_solve():
    from cilqr_agent.planning.timing import KEPT_SOLVES, StageTimes

    times = StageTimes()
    for _ in range(2):
        with times.stage("references"):
            sum(range(1000))
    times.solve(1, "comfort", 0.002)
    times.solve(2, "emergency", 0.003)
    assert times.seconds["references"] > 0.0 and set(times.seconds) == {"references", "solves"}
    assert math.isclose(times.seconds["solves"], 0.005)
    assert list(times.solves) == [(1, "comfort", 0.002), (2, "emergency", 0.003)]
    for _ in range(2 * KEPT_SOLVES):
        times.solve(0, "comfort", 0.0)
    assert len(times.solves) == KEPT_SOLVES  # bounded, whoever forgets to clear it
    times.clear()
    assert not times.seconds and not times.solves


@pytest.mark.sim
def test_the_step_breakdown_covers_the_policy_call():
    from cilqr_agent.planning.timing import STAGES
    from cilqr_agent.tools.step_breakdown import REST, format_breakdown, step_breakdown

    result = step_breakdown("highway-fast-v0", steps=3, seed=0)
    json.dumps(result, allow_nan=False)
    assert result["steps"] == 3 and set(result["stages"]) == {*STAGES, REST}
    for name in ("scene", "prediction", "references", "problem", "solves"):
        assert _positive_finite(result["stages"][name]["mean_ms"]), name
    # The stages and the rest make up the call (the rest is what no stage covers, never negative).
    assert math.isclose(sum(s["mean_ms"] for s in result["stages"].values()), result["call"]["mean_ms"],
                        rel_tol=1e-9)
    assert result["solves_per_step"] >= 1 and _positive_finite(result["solve_p50_ms"])
    assert _positive_finite(result["env_step"]["mean_ms"])
    assert "policy call" in format_breakdown(result)


def test_the_iteration_breakdown_times_each_part_of_an_iteration_for_both_models():
    from cilqr_agent.tools.iteration_breakdown import PARTS, format_iteration_breakdown, iteration_breakdown

    result = iteration_breakdown(horizon=10, obstacles=3, repeats=10)
    json.dumps(result, allow_nan=False)
    assert set(result["models"]) == {"bicycle", "bicycle_rates"}
    assert result["loops"] >= 5 and result["loops"] * result["calls_per_loop"] <= 10
    for model, times in result["models"].items():
        for part in PARTS:
            assert _positive_finite(times[f"{part}_us"]), (model, part)
        assert math.isclose(times["iteration_us"], sum(times[f"{part}_us"] for part in PARTS))
        assert 0 <= times["near_obstacles"] <= 3 and times["solve_iterations"] >= 1
        assert _positive_finite(times["solve_us_per_iteration"])
    assert "bicycle_rates" in format_iteration_breakdown(result)
    with pytest.raises(ValueError, match="repeats"):
        iteration_breakdown(repeats=1)
