"""Steady states for tracking and hand-made terminal ingredients (uncertified helpers).

Target selector without disturbance (Section 3.5.2, the equality part of (3.19)): for a
reference r on the outputs y = C x, find (x_s, u_s) with

    [I - A(rho_s)  -B(rho_s)] [x_s]   [0]
    [   C              0    ] [u_s] = [r],     rho_s = varrho(x_s, u_s),

by fixed-point iterations on rho_s (least squares when the system is not square).
"""
from __future__ import annotations

import numpy as np


def steady_state(model, r, C=None, iterations=20, tol=1e-12, kernel=None):
    """Steady state (x_s, u_s) of the target selector (the equality part of (3.19)).

    Solves ``[I - A(rho_s), -B(rho_s); C, 0] [x_s; u_s] = [0; r]`` by fixed-point iterations
    on ``rho_s = varrho(x_s, u_s)``, starting from ``x_s = 0, u_s = 0``; each iteration is a
    least-squares solve, so a non-square system gives the minimum-norm least-squares point.
    No feasibility check (input bounds, parameter set) is made: this is an uncertified helper.

    Parameters
    ----------
    model : StateSpaceModel
        The quasi-LPV model (3.1) with ``n`` states and ``m`` inputs.
    r : array_like, shape (p,)
        The reference on the outputs ``y = C x``.
    C : array_like, shape (p, n), optional
        The output matrix; by default the model's constant C (its first ``p`` rows), or the
        first ``p`` states when the model's C depends on the parameter or is absent.
    iterations : int, optional
        Maximum number of fixed-point iterations on ``rho_s``.
    tol : float, optional
        Stop when the largest change of ``[x_s; u_s]`` is at most ``tol``.
    kernel : ModelKernel, optional
        Evaluates ``A(rho), B(rho)`` (default: the model itself).

    Returns
    -------
    xs : ndarray, shape (n,)
        The steady state.
    us : ndarray, shape (m,)
        The steady-state input.

    Raises
    ------
    ValueError
        If ``C`` is not ``len(r) x n``.
    """
    n, m = model.n, model.m
    r = np.atleast_1d(np.asarray(r, float))
    if C is None:                                   # the model's (constant) C, first len(r) outputs
        C = model.C() if model.C_expr is not None and not model.C_expr.free_symbols else np.eye(n)
        C = np.atleast_2d(np.asarray(C, float))[:len(r)]
    C = np.atleast_2d(np.asarray(C, float))
    if C.shape != (len(r), n):
        raise ValueError(f"C must be {len(r)}x{n} for a reference of length {len(r)}")
    ev = kernel if kernel is not None else model
    xs, us = np.zeros(n), np.zeros(m)
    for _ in range(iterations):
        rho = np.atleast_2d(model.schedule(xs, us))
        A, B = ev.AB(rho)
        M = np.block([[np.eye(n) - A[0], -B[0]], [C, np.zeros((len(r), m))]])
        rhs = np.concatenate([np.zeros(n), r])
        z = np.linalg.lstsq(M, rhs, rcond=None)[0]
        change = float(np.max(np.abs(z - np.concatenate([xs, us]))))
        xs, us = z[:n], z[n:]
        if change <= tol:
            break
    return xs, us


def lqr_terminal(model, rho=None, alpha=None):
    """Hand-made, uncertified terminal ingredients from an LQR design at one parameter point.

    ``P`` solves the discrete algebraic Riccati equation for the frozen ``(A(rho), B(rho))``
    with the model's Q and R, ``F = -(R + B'PB)^-1 B'PA`` (so ``u = F x``), and the terminal
    set is ``x' P x <= alpha`` when ``alpha`` is given.  Nothing of Theorem 3.1 is checked.

    Parameters
    ----------
    model : StateSpaceModel
        The quasi-LPV model, with ``Q``, ``R`` and ``parameter_set``.
    rho : array_like, shape (s,), optional
        The parameter point; by default the centre of the parameter box.
    alpha : float, optional
        Level of the terminal set ``x' P x <= alpha``; no terminal set if None.

    Returns
    -------
    Terminal
        Constant terminal ingredients (P, F) and the terminal set.
    """
    from scipy.linalg import solve_discrete_are

    from .terminal import Terminal

    if rho is None:
        rho = np.asarray(model.parameter_set, float).reshape(-1, 2).mean(axis=1)
    A, B = model.AB(np.atleast_2d(rho))
    A, B = A[0], B[0]
    P = solve_discrete_are(A, B, model.Q, model.R)
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    return Terminal.constant_ingredients(0.5 * (P + P.T), F, alpha=alpha)
