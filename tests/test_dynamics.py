"""Vehicle models: analytic Jacobians against finite differences, and the bicycle model against
highway-env's own ego (``highway_env.vehicle.kinematics.Vehicle``)."""

from __future__ import annotations

import numpy as np
import pytest

from cilqr_agent.core.dynamics import VehicleModel, steering_from_yaw_rate
from cilqr_agent.errors import ConfigError


def fd_jacobians(model: VehicleModel, x: np.ndarray, u: np.ndarray, eps: float = 1e-6):
    """Central-difference ``(df/dx, df/du)``; the step is relative to each coordinate's size."""
    A = np.empty((4, 4))
    B = np.empty((4, 2))
    for j in range(4):
        h = eps * max(1.0, abs(x[j]))
        e = np.zeros(4)
        e[j] = h
        A[:, j] = (model.step(x + e, u) - model.step(x - e, u)) / (2 * h)
    for j in range(2):
        h = eps * max(1.0, abs(u[j]))
        e = np.zeros(2)
        e[j] = h
        B[:, j] = (model.step(x, u + e) - model.step(x, u - e)) / (2 * h)
    return A, B


def assert_jacobians_match(model, x, u):
    A, B = model.jacobians(x, u)
    A_fd, B_fd = fd_jacobians(model, x, u)
    # ~1e-6 relative to the size of the Jacobian (rounding of the step dominates below that).
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(A_fd).max()))
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(B_fd).max()))


def random_state(rng, speed_range=(-30.0, 38.0)):
    return np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(*speed_range),
                     rng.uniform(-np.pi, np.pi)])


@pytest.mark.parametrize("substeps", [1, 3])
def test_bicycle_jacobians_match_finite_differences(substeps):
    """Inside the speed limits: every entry of A = df/dx and B = df/du, several sub-steps."""
    model = VehicleModel("bicycle", dt=0.2, substeps=substeps)
    rng = np.random.default_rng(1)
    for _ in range(40):
        x = random_state(rng)
        u = np.array([rng.uniform(-5, 5), rng.uniform(-0.7, 0.7)])
        assert_jacobians_match(model, x, u)


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("side", ["above", "below", "crossing"])
def test_bicycle_jacobians_in_the_speed_clipping_branch(substeps, side):
    """Beyond v_max (or below v_min) the held acceleration becomes ``v_limit - v``: its derivative by
    the speed must enter A (and the control's must leave B). "crossing": the speed passes v_max during
    the step, so the clip starts at a later sub-step."""
    model = VehicleModel("bicycle", dt=0.2, substeps=substeps, v_min=-40.0, v_max=40.0)
    h = 0.2 / substeps
    rng = np.random.default_rng({"above": 2, "below": 3, "crossing": 10}[side])
    n_clipped = 0
    for _ in range(40):
        a = rng.uniform(-5, 5)
        if side == "above":
            x = random_state(rng, (41.0, 60.0))
            kink = a - (40.0 - x[2])  # keep the central difference on one side of a = v_max - v
            clipped = kink > 0
        elif side == "below":
            x = random_state(rng, (-60.0, -41.0))
            kink = a - (-40.0 - x[2])
            clipped = kink < 0
        else:
            x = random_state(rng, (38.6, 39.99))
            a = rng.uniform(4.0, 6.0)
            kink = x[2] + a * h - 40.0  # above v_max after the first sub-step?
            clipped = substeps > 1 and kink > 0
        if abs(kink) < 1e-2:
            continue
        n_clipped += clipped
        u = np.array([a, rng.uniform(-0.7, 0.7)])
        assert_jacobians_match(model, x, u)
        if clipped and side != "crossing":
            _, B = model.jacobians(x, u)
            assert B[2, 0] == 0.0  # the clipped acceleration does not depend on the command
    assert n_clipped >= 10 or (side == "crossing" and substeps == 1)  # the branch was exercised


def test_paper_model_jacobians_match_finite_differences():
    model = VehicleModel("paper", dt=0.1)
    rng = np.random.default_rng(4)
    for _ in range(60):
        x = random_state(rng)
        u = np.array([rng.uniform(-5, 5), rng.uniform(-1.0, 1.0)])
        assert_jacobians_match(model, x, u)


def test_paper_model_is_exact_for_zero_yaw_rate():
    """``px' = px + cos(theta) (v dt + a dt^2 / 2)``: the exact distance under constant acceleration."""
    model = VehicleModel("paper", dt=0.3)
    x = np.array([1.0, -2.0, 10.0, 0.4])
    y = model.step(x, np.array([2.0, 0.0]))
    dist = 10.0 * 0.3 + 0.5 * 2.0 * 0.09
    np.testing.assert_allclose(y, [1.0 + np.cos(0.4) * dist, -2.0 + np.sin(0.4) * dist, 10.6, 0.4],
                               rtol=0, atol=1e-12)
    y = model.step(x, np.array([0.0, 0.5]))
    assert y[3] == pytest.approx(0.4 + 0.5 * 0.3, abs=1e-14)


def test_linear_model_step_and_jacobians():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(4, 4))
    B = rng.normal(size=(4, 2))
    model = VehicleModel("linear", dt=0.1, A=A, B=B)
    for _ in range(10):
        x, u = rng.normal(size=4), rng.normal(size=2)
        np.testing.assert_allclose(model.step(x, u), A @ x + B @ u, rtol=1e-13, atol=1e-13)
        Aj, Bj = model.jacobians(x, u)
        np.testing.assert_array_equal(Aj, A)
        np.testing.assert_array_equal(Bj, B)
    with pytest.raises(ConfigError, match=r"\(4, 4\)"):
        VehicleModel("linear", dt=0.1, A=np.eye(3), B=B)
    with pytest.raises(ConfigError, match="unknown"):
        VehicleModel("unicycle")


def test_rollout_is_repeated_step():
    model = VehicleModel("bicycle", dt=0.2, substeps=3)
    rng = np.random.default_rng(6)
    x0 = np.array([0.0, 4.0, 25.0, 0.05])
    U = np.column_stack([rng.uniform(-5, 3, 15), rng.uniform(-0.2, 0.2, 15)])
    X = model.rollout(x0, U)
    assert X.shape == (16, 4)
    x = x0
    for k in range(15):
        x = model.step(x, U[k])
        np.testing.assert_array_equal(X[k + 1], x)


# --- highway-env ---------------------------------------------------------------------------------

def _highway_vehicle(x):
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(3))
    return Vehicle(road, [x[0], x[1]], heading=x[3], speed=x[2])


def _highway_state(vehicle):
    return np.array([vehicle.position[0], vehicle.position[1], vehicle.speed, vehicle.heading], dtype=float)


@pytest.mark.parametrize("dt,substeps", [(0.2, 3), (1 / 15, 1), (0.5, 5)])
def test_bicycle_reproduces_highway_env_ego_step(dt, substeps):
    """One planner step = ``substeps`` simulator sub-steps of ``dt / substeps`` under a held action,
    including speeds beyond highway-env's soft limits [-40, 40] where it clips the acceleration."""
    from highway_env.vehicle.kinematics import Vehicle

    assert (Vehicle.MIN_SPEED, Vehicle.MAX_SPEED, Vehicle.LENGTH) == (-40.0, 40.0, 5.0)
    model = VehicleModel("bicycle", dt=dt, substeps=substeps, length=5.0, v_min=-40.0, v_max=40.0)
    rng = np.random.default_rng(7)
    n_out = 0
    for i in range(200):
        x = random_state(rng, (-55.0, 55.0))
        u = np.array([rng.uniform(-6, 6), rng.uniform(-np.pi / 4, np.pi / 4)])
        if i < 40:  # at a limit, pushing across it during the step
            x[2] = rng.choice([-1.0, 1.0]) * rng.uniform(39.0, 40.0)
            u[0] = np.sign(x[2]) * rng.uniform(3.0, 6.0)
        n_out += abs(x[2]) > 40.0
        vehicle = _highway_vehicle(x)
        vehicle.act({"acceleration": float(u[0]), "steering": float(u[1])})
        for _ in range(substeps):
            vehicle.step(dt / substeps)
        np.testing.assert_allclose(model.step(x, u), _highway_state(vehicle), rtol=0, atol=1e-9)
    assert n_out >= 30  # the clipping branch was exercised


def test_bicycle_rollout_reproduces_highway_env_over_many_steps():
    """A new action at every planner step (the clip of the previous step must not persist)."""
    model = VehicleModel("bicycle", dt=0.2, substeps=3)
    rng = np.random.default_rng(8)
    x0 = np.array([10.0, 4.0, 38.0, 0.1])
    U = np.column_stack([rng.uniform(-6, 6, 40), rng.uniform(-0.3, 0.3, 40)])
    U[:10, 0] = 5.0  # drive beyond v_max first, then come back
    X = model.rollout(x0, U)
    vehicle = _highway_vehicle(x0)
    for k in range(40):
        vehicle.act({"acceleration": float(U[k, 0]), "steering": float(U[k, 1])})
        for _ in range(3):
            vehicle.step(0.2 / 3)
        np.testing.assert_allclose(X[k + 1], _highway_state(vehicle), rtol=0, atol=1e-9)
    assert X[:, 2].max() > 40.0


def test_yaw_rate_and_steering_conversion_round_trip():
    """``steering_from_yaw_rate`` inverts ``VehicleModel.yaw_rate``; the heading change over a short
    sub-step equals yaw rate x time."""
    model = VehicleModel("bicycle", dt=1e-4, substeps=1)
    rng = np.random.default_rng(9)
    for _ in range(50):
        v = rng.uniform(1.0, 40.0)
        omega = rng.uniform(-0.5, 0.5) * min(1.0, v / 5.0)
        delta = steering_from_yaw_rate(omega, v, 5.0)
        x = np.array([0.0, 0.0, v, rng.uniform(-3, 3)])
        u = np.array([0.0, delta])
        assert model.yaw_rate(x, u) == pytest.approx(omega, rel=1e-12, abs=1e-12)
        assert (model.step(x, u)[3] - x[3]) / 1e-4 == pytest.approx(omega, rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="speed"):
        steering_from_yaw_rate(0.1, 0.0)
