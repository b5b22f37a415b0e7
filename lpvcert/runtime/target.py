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
    """(x_s, u_s) of the target selector; C defaults to the model's C (or the first states)."""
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
    """Hand-made, uncertified terminal ingredients: the DARE solution P and the LQR gain F at
    one parameter point (default: the centre of P), terminal set x' P x <= alpha if given."""
    from scipy.linalg import solve_discrete_are

    from .terminal import Terminal

    if rho is None:
        rho = np.asarray(model.parameter_set, float).reshape(-1, 2).mean(axis=1)
    A, B = model.AB(np.atleast_2d(rho))
    A, B = A[0], B[0]
    P = solve_discrete_are(A, B, model.Q, model.R)
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    return Terminal.constant_ingredients(0.5 * (P + P.T), F, alpha=alpha)
