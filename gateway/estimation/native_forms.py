"""The designs in the form the native cycle takes them (gateway/native/fused.hpp, bound with
GatewayCycle.set_fused and set_stiffness).

The Python reference runs the equations as written (fused.py, stiffness.py); the native cycle runs
the same equations rearranged into a few products over its preallocated input. This module makes
those products from the reference's design, nothing else: the reference never uses them.

- The fused cycle (``fused_native_design``). The native input is w = (z, u_(k-1), a_(k-1), a_k,
  theta, tau_J, y3_nl). One product gives the prior's q, q', d, b, o from (z, u_(k-1), a_(k-1))
  (the prediction with a_k = a_(k-1), where (11) evaluates T_A and W_A); a second gives the posterior
  z_k = (I - L H) (Phi z + Gu u + G0 a_(k-1) + G1 a_k) + L y_k with y3's terms that are linear in the
  input (M0 b, S theta'' of the motor row, the prior's d, b, o) folded in, so the native cycle
  computes only y3_nl = tau_J,meas - RNEA(q, q', a - b).
- The stiffness estimate (``stiffness_native_parameters``). The regressor filter of (K3) over a block
  of samples as one matrix (``block_maps``), the forgetting weights lambda^(B-1-i) of (K4) within a
  block and lambda^B across blocks, and the gate's figures.
"""

from __future__ import annotations

import numpy as np

from gateway.estimation.fused_design import STATES, DesignInputs, FusedDesign, GainSet


def _posterior(design: FusedDesign, transition: np.ndarray, gs: GainSet) -> np.ndarray:
    """z_k = (I - L H) (T v + G1 (a_k - a_(k-1))) + L y_k over (v, a_k - a_(k-1), y),
    v = (z_(k-1), u_(k-1), a_(k-1), a_(k-1)), T = [Phi Gu G0 G1]."""
    ns = transition.shape[0]
    return np.hstack([(np.eye(ns) - gs.L @ gs.H) @ transition, (np.eye(ns) - gs.L @ gs.H) @ design.G1, gs.L])


def _folded(inputs: DesignInputs, transition: np.ndarray, post: np.ndarray, gs: GainSet) -> np.ndarray:
    """The posterior with y3's terms that are linear in (v, a_k - a_(k-1), tau_J) folded in:
    y3 = y3_nl + C_v v + C_da da + C_tau tau_J (FusedEstimator.link_row_residual with b, d, o from
    the prior and a = da + a_(k-1)); Post (v, da, y1, y2, y3) = Post' (v, da, y1, y2, y3_nl)."""
    n = len(inputs.B)
    post = post.copy()
    rows = list(gs.link_rows)
    if not rows:
        return post
    nv = STATES * n + 3 * n
    P = transition  # prior of z from v (the d, b, o rows have no a_k term)
    Pb, Pd, Po = P[5 * n:6 * n], P[4 * n:5 * n], P[6 * n:7 * n]
    Eu = np.zeros((n, nv))
    Eu[:, STATES * n:STATES * n + n] = np.eye(n)
    Ea = np.zeros((n, nv))
    Ea[:, STATES * n + n:STATES * n + 2 * n] = np.eye(n)  # a_(k-1)
    SB = np.zeros((n, n)) if inputs.S is None else inputs.S / inputs.B
    ST = np.zeros((n, n)) if inputs.S is None else inputs.S.T
    C_v = -inputs.M0 @ Pb - SB @ (Eu + Pd + Po) + SB @ ST @ (Ea - Pb)
    C_da = SB @ ST
    C_tau = SB
    L3 = post[:, nv + n + 2 * n:]  # the y3 columns
    post[:, :nv] += L3 @ C_v[rows]
    post[:, nv:nv + n] += L3 @ C_da[rows]
    post[:, nv + 2 * n:nv + 3 * n] += L3 @ C_tau[rows]
    return post


def _over_input(folded: np.ndarray, n: int, r: int) -> np.ndarray:
    """The folded posterior over the native input w = (z, u_(k-1), a_(k-1), a_k, theta, tau_J, y3_nl):
    a_(k-1)'s two columns and -da's summed, da's moved to a_k; zero y3 columns where the mode has
    fewer link rows than the input has slots."""
    ns = STATES * n
    cz, cu = folded[:, :ns], folded[:, ns:ns + n]
    c0, c1, cda = folded[:, ns + n:ns + 2 * n], folded[:, ns + 2 * n:ns + 3 * n], folded[:, ns + 3 * n:ns + 4 * n]
    rest = folded[:, ns + 4 * n:]
    pad = np.zeros((ns, r - (rest.shape[1] - 2 * n)))
    return np.hstack([cz, cu, c0 + c1 - cda, cda, rest, pad])


def fused_native_design(design: FusedDesign, inputs: DesignInputs, rest_calibration: bool) -> tuple:
    """The design as GatewayCycle.set_fused takes it: (prior_w, fast_w accel, fast_w model, L, H of
    each mode (the first cycle's correction), M0, S B^-1, S^T, has S, link rows, accel joints, rest
    calibration)."""
    n, c = len(inputs.B), np.ascontiguousarray
    ns = STATES * n
    transition = design.transition
    rows = np.r_[n:2 * n, 3 * n:4 * n]
    prior = transition[np.r_[rows, 4 * n:7 * n]].copy()  # q, q', d, b, o of the prior
    prior_w = np.hstack([prior[:, :ns + n], prior[:, ns + n:ns + 2 * n] + prior[:, ns + 2 * n:ns + 3 * n]])
    r = len(inputs.link_rows)
    fast = [_over_input(_folded(inputs, transition, _posterior(design, transition, gs), gs), n, r)
            for gs in (design.accel, design.model)]
    SB = np.zeros((n, n)) if inputs.S is None else inputs.S / inputs.B
    ST = np.zeros((n, n)) if inputs.S is None else inputs.S.T
    ga, gm = design.accel, design.model
    return (c(prior_w), c(fast[0]), c(fast[1]), c(ga.L), c(ga.H), c(gm.L), c(gm.H), c(inputs.M0), c(SB), c(ST),
            inputs.S is not None, r, inputs.accel_joints, rest_calibration)


def column_map(Ad: np.ndarray, Bd: np.ndarray, block: int) -> np.ndarray:
    """The filter x_(i+1) = Ad x_i + Bd u_i of one signal over a block as one matrix: from
    (x_0, u_0 .. u_(block-1)) to (x_block, x_0 .. x_(block-1)). Built by running unit inputs through it."""
    order = len(Bd)
    n_in = order + block
    out = np.zeros((order * (block + 1), n_in))
    for c in range(n_in):
        e = np.zeros(n_in)
        e[c] = 1.0
        x, reads = e[:order], []
        for i in range(block):
            reads.append(x)
            x = Ad @ x + Bd * e[order + i]
        out[:, c] = np.concatenate([x] + reads)
    return out


def block_maps(Ad: np.ndarray, Bd: np.ndarray, rows: np.ndarray, cols: int, block: int) -> np.ndarray:
    """The filter over a block of ``block`` samples of ``cols`` signals as one matrix: from (x_0
    flattened, u_0 .. u_(block-1)) to (x_block, and ``rows`` @ x_i for each sample i), each readout
    row picking filter states (rows: r x (order * cols), over x flattened row-major, x of shape
    (order, cols)): column_map spread over the signals, x_block per signal (a Kronecker product with
    the identity) and each sample's readouts contracted with that sample's state rows."""
    order = len(Bd)
    M = column_map(Ad, Bd, block)
    per_state = rows.reshape(rows.shape[0], order, cols)
    reads = [np.einsum("rsc,sk->rkc", per_state, M[order * (i + 1):order * (i + 2)]).reshape(rows.shape[0], -1)
             for i in range(block)]
    return np.vstack([np.kron(M[:order], np.eye(cols))] + reads)


def readout_rows(joints: int, p: int, D_nom: np.ndarray, order: int) -> np.ndarray:
    """(K3)'s readouts as rows over the filter states x (order x 3 m, signals q'', theta, tau_J of each
    joint, flattened row-major): phi_K = s^(p+2) F theta - s^p F q'' and
    y - D phi_D = s^(p+2) F tau_J - D (s^(p+3) F theta - s^(p+1) F q'')."""
    m = joints
    cols = 3 * m
    rows = np.zeros((2 * m, order * cols))
    dd, th, tq = 0, m, 2 * m  # column offsets
    for j in range(m):
        rows[j, (p + 2) * cols + th + j], rows[j, p * cols + dd + j] = 1.0, -1.0
        rows[m + j, (p + 2) * cols + tq + j] = 1.0
        rows[m + j, (p + 3) * cols + th + j] = -D_nom[j]
        rows[m + j, (p + 1) * cols + dd + j] = D_nom[j]
    return rows


def stiffness_native_parameters(est) -> dict:
    """What GatewayCycle.set_stiffness takes for a StiffnessEstimator ``est``: the block map, the
    forgetting weights lambda^(B-1-i) of (K4) within a block and lambda^B across blocks, the noise's
    share of a block and the gate's figures."""
    s, f, m, c = est.settings, est.filter, est.joints, np.ascontiguousarray
    block = s.block_cycles
    order = len(f.Bd)
    rows = readout_rows(m, est.p, est.D_nom, order)
    weights = s.forgetting ** np.arange(block - 1, -1, -1.0)
    return dict(block_map=c(block_maps(f.Ad, f.Bd, rows, 3 * m, block)), joints=m, block=block, c0=float(f.c[0]),
                weights=c(weights), lam_block=float(s.forgetting**block),
                noise_block=c(est.noise_var[:m] * weights.sum()),
                K_nom=c(est.K_nom), lo=c(est.lo), hi=c(est.hi), kappa=float(s.excitation_ratio),
                fit_min=float(s.fit_min), tol=float(s.steady_tolerance), deadband=float(s.deadband),
                settle=int(est.settle_blocks), steady=int(est.steady_blocks))
