"""Quasi-LPV Kalman filter (Section 4.4.1): an EKF whose prediction of the state *and* of the
covariance uses the qLPV model at the current parameter estimate (numpy only).

    predict   x(k|k-1) = A(rho(k-1)) x(k-1|k-1) + B(rho(k-1)) u(k-1)
              P(k|k-1) = A(rho(k-1)) P(k-1|k-1) A(rho(k-1))' + W
    update    e = y_k - C x(k|k-1),   K = P C' (C P C' + V)^-1
              x(k|k) = x(k|k-1) + K e,   P(k|k) = (I - K C) P(k|k-1) (I - K C)' + K V K'   (Joseph form)

(The thesis prints A P A without the transpose and (I - K C) P; the Joseph form is the same
update for the optimal gain and keeps P symmetric positive definite in floating point.)
For the velocity model (4.20) the state is x^a = [y; delta x] and the input is Du; the thesis
uses W = Q_e = I_6 and V = R_e = 0.001 I_2 for the robot.
"""
from __future__ import annotations

import numpy as np


class QLPVKalmanFilter:
    """Quasi-LPV Kalman filter of Section 4.4.1 (prediction with the model frozen at rho).

    Parameters
    ----------
    A_of_rho : callable
        ``A_of_rho(rho)`` returns ``A(rho)``, shape (n, n).
    B_of_rho : callable
        ``B_of_rho(rho)`` returns ``B(rho)``, shape (n, m).
    C : array_like, shape (p, n), or callable
        The output matrix, or a callable of rho returning it.
    W : array_like, shape (n, n)
        Process noise covariance.
    V : array_like, shape (p, p)
        Measurement noise covariance.
    x0 : array_like, shape (n,)
        Initial state estimate.
    P0 : array_like, shape (n, n), optional
        Initial error covariance (default identity).

    Raises
    ------
    ValueError
        If ``W`` or ``P0`` is not n x n with n the size of ``x0``.
    """

    def __init__(self, A_of_rho, B_of_rho, C, W, V, x0, P0=None):
        self.A_of_rho, self.B_of_rho = A_of_rho, B_of_rho
        self.C = C
        self.W, self.V = np.asarray(W, float), np.asarray(V, float)
        self.x = np.asarray(x0, float).copy()
        n = len(self.x)
        self.P = np.eye(n) if P0 is None else np.asarray(P0, float).copy()
        if self.W.shape != (n, n) or self.P.shape != (n, n):
            raise ValueError("W and P0 must be n x n with n the size of x0")
        self.innovation = None

    def _C(self, rho):
        return np.asarray(self.C(rho) if callable(self.C) else self.C, float)

    def predict(self, rho, u):
        """Time update ``x = A(rho) x + B(rho) u``, ``P = A P A' + W``.

        Parameters
        ----------
        rho : array_like
            The parameter at the previous step.
        u : array_like, shape (m,)
            The input applied at the previous step.

        Returns
        -------
        ndarray, shape (n,)
            The predicted state ``x(k|k-1)`` (also stored in ``self.x``).
        """
        A = np.asarray(self.A_of_rho(rho), float)
        B = np.asarray(self.B_of_rho(rho), float)
        self.x = A @ self.x + B @ np.asarray(u, float)
        self.P = A @ self.P @ A.T + self.W
        self.P = 0.5 * (self.P + self.P.T)
        return self.x

    def update(self, y, rho=None):
        """Measurement update with the Kalman gain, covariance in Joseph form.

        Parameters
        ----------
        y : array_like, shape (p,)
            The measurement.
        rho : array_like, optional
            The parameter, needed only if ``C`` is a callable of rho.

        Returns
        -------
        ndarray, shape (n,)
            The filtered state ``x(k|k)``; the innovation is kept in ``self.innovation``.
        """
        C = self._C(rho)
        e = np.asarray(y, float) - C @ self.x
        S = C @ self.P @ C.T + self.V
        K = np.linalg.solve(S, C @ self.P).T                    # P C' S^-1 (S, P symmetric)
        self.x = self.x + K @ e
        IKC = np.eye(len(self.x)) - K @ C
        self.P = IKC @ self.P @ IKC.T + K @ self.V @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.innovation = e
        return self.x


class VelocityObserver:
    """Quasi-LPV Kalman filter (Section 4.4.1) on the velocity state ``xi = [y; delta x]`` of (4.10).

    The filter's input is the increment ``Du`` and its measurement ``y = [I 0] xi``; the
    prediction uses the model at ``rho = varrho(x_hat, u)``, with the absolute state given by
    ``reconstruct(xi_hat)``.  ``estimate`` is the observer interface of
    lpvcert.runtime.velocity.simulate_velocity.

    Parameters
    ----------
    model : StateSpaceModel
        A continuous-time velocity model with a linear output (``n`` velocity states,
        ``l`` outputs, ``nx`` plant states).
    reconstruct : callable
        ``reconstruct(xi)`` returns the absolute plant state used by the scheduling.
    xi0 : array_like, shape (n,)
        Initial velocity-state estimate.
    u_prev : array_like, shape (m,)
        The input before the first step.
    W : array_like, shape (n, n), optional
        Process covariance (default identity).
    V : array_like, shape (l, l), optional
        Measurement covariance (default ``1e-3 I``).
    P0 : array_like, shape (n, n), optional
        Initial error covariance (default identity).

    Raises
    ------
    ValueError
        If the model is not continuous-time with a linear output.
    """

    def __init__(self, model, reconstruct, xi0, u_prev, W=None, V=None, P0=None):
        if model.time != "continuous" or not model.linear_output:
            raise ValueError("VelocityObserver: continuous-time velocity models with a linear output")
        self.model, self.reconstruct = model, reconstruct
        n, l = model.n, model.l
        self._rho = model.schedule(reconstruct(np.asarray(xi0, float)), u_prev)
        C = np.hstack([np.eye(l), np.zeros((l, model.nx))])
        mats = lambda rho: model.matrices(rho)  # noqa: E731
        self.kf = QLPVKalmanFilter(lambda r: mats(r)[0][0], lambda r: mats(r)[1][0], C,
                                   np.eye(n) if W is None else W, 1e-3 * np.eye(l) if V is None else V,
                                   xi0, P0)
        self._first = True

    def estimate(self, y_meas, u_prev, du_prev):
        """Predict with the last increment, update with the new measurement.

        Parameters
        ----------
        y_meas : array_like, shape (l,)
            The measured outputs.
        u_prev : array_like, shape (m,)
            The input applied at the previous step (for the scheduling).
        du_prev : array_like, shape (m,)
            The increment applied at the previous step (ignored at the first call).

        Returns
        -------
        x_hat : ndarray
            The reconstructed absolute state.
        xi_hat : ndarray, shape (n,)
            The velocity-state estimate (a copy).
        """
        if not self._first:
            self.kf.predict(self._rho, du_prev)
        self._first = False
        xi = self.kf.update(y_meas)
        x = self.reconstruct(xi)
        self._rho = self.model.schedule(x, u_prev)
        return x, xi.copy()
