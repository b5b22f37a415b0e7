"""The augmented plant G_Psi(P) of Figure 7.4 as an LFT, built through the structure of the
prediction (Sections 7.2.2 and 7.3).

Signals, for the lifted horizon parameters P = [rho^(0); ...; rho^(N-1)] (rho^(0) = rho_k):

    free response      xf_0 = x,  xf_{j+1} = A(rho^(j)) xf_j                  (Phi(P) x)
    forced response    xg_0 = 0,  xg_{j+1} = A(rho^(j)) xg_j + B(rho^(j)) w_j  (Gamma(P) w)
    adjoint            lam_N = Pf xf_N,  lam_j = A(rho^(j))' lam_{j+1} + Q xf_j,
                       (Gamma(P)' Qhat Phi(P) x)_j = B(rho^(j))' lam_{j+1}
    plant              x+ = A(rho_k) x + B(rho_k) w_0   ("shared": = xf_1 + xg_1;
                       "independent": its own copy of the one-step LFT, parameter rho_plant)

Each recursion is an implicit linear system whose components are copies of the one-step LFT
of [A(rho) B(rho)] (or its transpose), so a lifted parameter enters with the one-step rank r
per recursion it appears in: 3r ("thesis": z = [v; Gamma w; w], v = K_x x = -2 Gamma' Qhat Phi x,
(7.12)) or 2r ("trajectory": z = [Phi x; Gamma w; w]).  Output rows (x+, z), input columns (x, w).
"""
from __future__ import annotations

import numpy as np

from ..params import lft as L


class _Signals:
    """Bookkeeping of the component inputs a and outputs b of an implicit linear system."""

    def __init__(self):
        self.comps, self.a_off, self.b_off = [], [], []
        self.na = self.nb = 0

    def add(self, F):
        self.comps.append(F)
        self.a_off.append(self.na)
        self.b_off.append(self.nb)
        self.na += F.q
        self.nb += F.p
        return len(self.comps) - 1

    def a(self, k, lo=0, hi=None):
        hi = self.comps[k].q if hi is None else hi
        return slice(self.a_off[k] + lo, self.a_off[k] + hi)

    def b(self, k, lo=0, hi=None):
        hi = self.comps[k].p if hi is None else hi
        return slice(self.b_off[k] + lo, self.b_off[k] + hi)


def lifted_step(step, j, n_rho, n_delta):
    """The one-step LFT with its parameters moved to those of prediction step j."""
    return L.relabel(step, [j * n_rho + l for l in range(n_rho)], n_delta)


def augmented_plant_lft(step, N, n, m, Q, R, Pf, plant="shared", factorization="thesis", tol=L.RANK_TOL):
    """LFT of G_Psi(P): (x, w) -> (x+, z) over the normalized lifted parameters (ordered as in
    lpvcert.verify.dissipation: step j parameter l has index j n_rho + l, rho_plant last)."""
    if plant not in ("shared", "independent"):
        raise ValueError(f"plant_parameter must be 'shared' or 'independent', not {plant!r}")
    if factorization not in ("thesis", "trajectory"):
        raise ValueError(f"factorization must be 'thesis' or 'trajectory', not {factorization!r}")
    n_rho = step.n_delta
    n_delta = (N + (plant == "independent")) * n_rho
    sig = _Signals()
    fwd = [sig.add(lifted_step(step, j, n_rho, n_delta)) for j in range(N)]
    frc = [sig.add(lifted_step(step, j, n_rho, n_delta)) for j in range(N)]
    adj = [sig.add(L.transpose(lifted_step(step, j, n_rho, n_delta))) for j in range(N)] \
        if factorization == "thesis" else []
    pl = sig.add(lifted_step(step, N, n_rho, n_delta)) if plant == "independent" else None

    nu = n + N * m                                    # external inputs (x, w)
    nz = (N * m if factorization == "thesis" else N * n) + N * n + N * m
    ny = n + nz
    Lb, Lu = np.zeros((sig.na, sig.nb)), np.zeros((sig.na, nu))
    Rb, Ru = np.zeros((ny, sig.nb)), np.zeros((ny, nu))
    wcol = lambda j: slice(n + j * m, n + (j + 1) * m)   # noqa: E731
    In = np.eye(n)
    for j in range(N):
        # free response: state input from x (j = 0) or the previous step; input u = 0
        if j == 0:
            Lu[sig.a(fwd[0], 0, n), :n] = In
        else:
            Lb[sig.a(fwd[j], 0, n), sig.b(fwd[j - 1])] = In
        # forced response: xg_0 = 0, inputs w_j
        if j > 0:
            Lb[sig.a(frc[j], 0, n), sig.b(frc[j - 1])] = In
        Lu[sig.a(frc[j], n, n + m), wcol(j)] = np.eye(m)
    if factorization == "thesis":
        Qs, Pfs = np.asarray(Q, float), np.asarray(Pf, float)
        Lb[sig.a(adj[N - 1]), sig.b(fwd[N - 1])] = Pfs                 # lam_N = Pf xf_N
        for j in range(N - 1):                                         # lam_{j+1} = A' lam_{j+2} + Q xf_{j+1}
            Lb[sig.a(adj[j]), sig.b(adj[j + 1], 0, n)] = In
            Lb[sig.a(adj[j]), sig.b(fwd[j])] = Qs
    if pl is not None:
        Lu[sig.a(pl, 0, n), :n] = In
        Lu[sig.a(pl, n, n + m), wcol(0)] = np.eye(m)

    # outputs: x+ then z
    if pl is None:
        Rb[:n, sig.b(fwd[0])] = In
        Rb[:n, sig.b(frc[0])] = In
    else:
        Rb[:n, sig.b(pl)] = In
    row = n
    for j in range(N):                                                 # v or Phi x
        if factorization == "thesis":
            Rb[row + j * m: row + (j + 1) * m, sig.b(adj[j], n, n + m)] = -2 * np.eye(m)
        else:
            Rb[row + j * n: row + (j + 1) * n, sig.b(fwd[j])] = In
    row += N * m if factorization == "thesis" else N * n
    for j in range(N):                                                 # Gamma w
        Rb[row + j * n: row + (j + 1) * n, sig.b(frc[j])] = In
    row += N * n
    Ru[row:row + N * m, n:] = np.eye(N * m)                            # w
    return L.interconnect(sig.comps, Lb, Lu, Rb, Ru, tol=tol)
