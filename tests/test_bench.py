"""The benchmark's plumbing on a tiny grid: schema, JSON-ability, finite positive times (no timing targets)."""

import importlib.util
import json
import math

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
