"""The qLPV Kalman filter of Section 4.4.1 (lpvcert.runtime.observer)."""
import tomllib

import numpy as np
import scipy.linalg

from lpvcert.model import model_from_dict
from lpvcert.runtime.observer import QLPVKalmanFilter, VelocityObserver
from lpvcert.runtime.velocity import VelocityController, simulate_velocity


def test_constant_model_converges_to_the_riccati_covariance():
    """With A, B constant the filter is the Kalman filter: its predicted covariance converges to
    the solution of the filter Riccati equation (scipy's DARE on the dual system)."""
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    B = np.array([[0.0], [0.1]])
    C = np.array([[1.0, 0.0]])
    W, V = np.diag([0.01, 0.02]), np.array([[0.1]])
    kf = QLPVKalmanFilter(lambda r: A, lambda r: B, C, W, V, np.zeros(2))
    for _ in range(400):
        kf.update([0.0])
        kf.predict(None, [0.0])
    Pinf = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
    np.testing.assert_allclose(kf.P, Pinf, rtol=1e-9)


def test_filter_tracks_a_scheduled_system_from_noisy_measurements():
    rng = np.random.default_rng(3)
    A = lambda r: np.array([[1.0, 0.05], [-0.05 * np.cos(r), 0.98]])   # noqa: E731
    B = lambda r: np.array([[0.0], [0.05]])                              # noqa: E731
    C = np.array([[1.0, 0.0]])
    kf = QLPVKalmanFilter(A, B, C, 1e-6 * np.eye(2), np.array([[1e-4]]), np.array([0.5, 0.0]))
    x = np.array([0.3, 0.2])
    errs = []
    for k in range(300):
        kf.update(C @ x + 1e-2 * rng.standard_normal(1))
        errs.append(np.abs(kf.x - x).max())
        u = np.array([np.sin(0.05 * k)])
        kf.predict(x[0], u)                       # rho = x1 measured (scheduling known)
        x = A(x[0]) @ x + B(x[0]) @ u
    assert errs[0] > 0.1 and max(errs[-50:]) < 1e-2


def test_robot_closed_loop_with_the_qlpv_filter():
    """Section 4.4.1: the controller gets [y; delta x] estimated from noisy joint angles
    (Q_e = I_6, R_e = 0.001 I_2); the ceiling is kept and the velocities are estimated."""
    with open("examples/robot_velocity.toml", "rb") as fh:
        m = model_from_dict(tomllib.load(fh))
    x0 = np.array([0.0, -np.pi / 2, 0.0, 0.0])
    u0 = m.equilibrium_input(x0)
    rec = lambda xi: np.r_[xi[:2], xi[2:4]]                 # theta = y, omega = first half of xdot  # noqa: E731
    obs = VelocityObserver(m, rec, m.velocity_state(x0, u0), u0)
    ctrl = VelocityController(m, horizon=15, iterations=3, tol=1e-5)
    run = simulate_velocity(ctrl, x0, 120, observer=obs, noise_std=1e-3, seed=1)
    X = run["x"]
    pz = 0.3048 * np.cos(run["x_sub"][..., 0]) + 0.4064 * np.cos(run["x_sub"][..., 0] + run["x_sub"][..., 1])
    assert pz.max() <= 0.55
    assert X[-1, 1] > X[0, 1] + 0.3                          # the arm moves towards y_sp
    xi_true = m.velocity_state(X[-2], run["u"][-2])        # the last update used the measurement of x_{K-1}
    est = obs.kf.x
    assert np.abs(est[2:4] - xi_true[2:4]).max() < 0.05     # joint rates from angles alone
