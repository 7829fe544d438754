"""Independent reference implementations in plain NumPy, written from the paper's equations.

Nothing here imports ngmpc_jax: these are the yardsticks the tests hold the library to.
"""

import numpy as np


def augment(Ap, Bp, Cp):
    """Eq. (8) written out."""
    n = Ap.shape[0]
    A = np.eye(n + 1)
    A[:n, :n] = Ap
    A[n, :n] = (Cp @ Ap).ravel()
    B = np.vstack([Bp.reshape(n, 1), (Cp @ Bp).reshape(1, 1)])
    C = np.zeros((1, n + 1))
    C[0, n] = 1.0
    return A, B, C


def laguerre_direct(alpha, N, length):
    """Laguerre functions from their z-transform, by impulse response of the filters
    Gamma_i(z) = sqrt(1 - a^2) / (1 - a z^-1) * ((z^-1 - a) / (1 - a z^-1))^(i-1),
    i.e. independently of the state-space recursion of eq. (17)."""
    beta = 1.0 - alpha**2
    imp = np.zeros(length)
    imp[0] = 1.0
    # first filter: sqrt(beta) / (1 - a z^-1)
    l = np.zeros(length)
    for k in range(length):
        l[k] = np.sqrt(beta) * imp[k] + (alpha * l[k - 1] if k else 0.0)
    out = [l]
    for _ in range(1, N):
        prev = out[-1]
        nxt = np.zeros(length)
        for k in range(length):
            # all-pass (z^-1 - a) / (1 - a z^-1): y[k] = a y[k-1] + x[k-1] - a x[k]
            nxt[k] = (alpha * nxt[k - 1] if k else 0.0) + (prev[k - 1] if k else 0.0) - alpha * prev[k]
        out.append(nxt)
    return np.stack(out, axis=1)  # (length, N): row k is L(k)^T


def omega_psi_direct(A, B, C, alpha, R, N, Np):
    """Omega and Psi from eqs. (12)-(14): Y = F x + Phi dU with dU = Lstack eta, Q = C^T C."""
    F = np.vstack([C @ np.linalg.matrix_power(A, m) for m in range(1, Np + 1)])  # (Np, n)
    Phi = np.zeros((Np, Np))
    for i in range(Np):
        for j in range(i + 1):
            Phi[i, j] = (C @ np.linalg.matrix_power(A, i - j) @ B).item()
    Lstack = laguerre_direct(alpha, N, Np)  # (Np, N): du(k+i) = L(i)^T eta
    G = Phi @ Lstack
    Omega = G.T @ G + R * np.eye(N)
    Psi = G.T @ F
    return Omega, Psi, Lstack


def closed_loop_numpy(Ap, Bp, Cp, K_mpc, K_obs, r, steps, k, e_max, u_min=-255.0, u_max=255.0, y0=0.0):
    """The loop of the core issue as a plain NumPy loop (n_constrained = 1: a clip), from rest
    at ``y0`` (plant and observer; ``u(-1) = 0``). The linear model describes the motion about
    the start: ``y = y0 + Cp xp`` with ``xp`` from rest at 0 (superposition)."""
    A, B, C = augment(Ap, Bp, Cp)
    n = Ap.shape[0]
    xp = np.zeros(n)
    xh = np.zeros(n + 1)
    xh[-1] = y0
    u_prev = 0.0
    ys, us = np.zeros(steps), np.zeros(steps)
    r_seq = np.broadcast_to(np.asarray(r, np.float64), (steps,))   # a constant r, or one per sample
    for t in range(steps):
        y = y0 + float(Cp.ravel() @ xp)
        e = xh[-1] - r_seq[t]
        g = np.cosh(k * np.clip(e, -e_max, e_max))
        xs = np.concatenate([xh[:-1], [g * e]])
        du = -float(K_mpc @ xs)
        u = min(max(u_prev + du, u_min), u_max)
        du = u - u_prev
        xp = Ap @ xp + Bp.ravel() * u
        xh = A @ xh + B.ravel() * du + K_obs * (y - xh[-1])
        u_prev = u
        ys[t], us[t] = y, u
    return ys, us


def perturbed_plant_numpy(Ap, Bp, Cp, u_seq, *, gain=1.0, gain_extend=1.0, gain_retract=1.0,
                          deadzone_extend=0.0, deadzone_retract=0.0, delay=0, stiction=0.0, coulomb=0.0,
                          pwm_quantise=False, end_stops=False, stroke_mm=200.0):
    """The perturbed plant of ngmpc_jax.perturbations as a plain loop in the original coordinates
    ``xp`` with an output offset ``c`` (``y = Cp xp + c``). When the rod holds (stiction) or hits an
    end stop it is put at rest: ``xp`` becomes the plant's steady state for the present drive and
    ``c`` keeps ``y`` where the rod is. Returns the rod positions y(k), k = 0..T-1."""
    n = Ap.shape[0]
    xp = np.zeros(n)
    c = 0.0
    hist = [0.0] * (delay + 1)
    ys = []
    Bv, Cv = Bp.ravel(), Cp.ravel()
    rest = lambda u: np.linalg.solve(np.eye(n) - Ap, Bv * u)  # noqa: E731
    for u in u_seq:
        y = float(Cv @ xp) + c
        ys.append(y)
        if pwm_quantise:
            u = float(np.round(u))
        hist = [u] + hist[:-1]
        u = hist[delay]
        if u > deadzone_extend:
            u = u - deadzone_extend
        elif u < -deadzone_retract:
            u = u + deadzone_retract
        else:
            u = 0.0
        u = u * gain * (gain_extend if u > 0 else gain_retract)
        stuck = abs(u) < stiction
        u = np.sign(u) * max(abs(u) - coulomb, 0.0)
        if stuck:
            xp = rest(u)
            c = y - float(Cv @ xp)
            continue
        xp = Ap @ xp + Bv * u
        y_next = float(Cv @ xp) + c
        # (1e-9 mm of slack: rest() carries round-off that must not count as a new hit)
        if end_stops and (y_next < -1e-9 or y_next > stroke_mm + 1e-9):
            xp = rest(u)
            c = min(max(y_next, 0.0), stroke_mm) - float(Cv @ xp)
    return np.array(ys)


def _active_set_points(Om, q, G, l, h, feas_tol):
    """Every active set of at most ``N`` rows (each at its lower or upper bound) whose
    equality-constrained optimum is feasible to ``feas_tol``, in float64: ``(sets, sides, x, cost)``,
    the unconstrained optimum first as the empty set."""
    import itertools

    N, P = Om.shape[0], G.shape[0]
    x_u = -np.linalg.solve(Om, q)
    W = np.linalg.solve(Om, G.T)
    H = G @ W
    Gxu = G @ x_u
    cost = lambda x: 0.5 * np.einsum("...i,ij,...j->...", x, Om, x) + x @ q  # noqa: E731
    out = []
    if np.all(Gxu <= h + feas_tol) and np.all(Gxu >= l - feas_tol):
        out.append(((), (), x_u, float(cost(x_u))))
    for k in range(1, min(N, P) + 1):
        combos = np.array(list(itertools.combinations(range(P), k)), dtype=np.int64)
        sides = np.array(list(itertools.product((1, -1), repeat=k)), dtype=np.int64)
        S = np.repeat(combos, len(sides), axis=0)
        sg = np.tile(sides, (len(combos), 1))
        b = np.where(sg > 0, h[S], l[S])
        ok = np.all(np.isfinite(b), axis=1)
        S, sg, b = S[ok], sg[ok], b[ok]
        HS = H[S[:, :, None], S[:, None, :]]
        good = np.linalg.det(HS) > 1e-12 * np.prod(np.diagonal(HS, axis1=1, axis2=2), axis=1)
        S, sg, b, HS = S[good], sg[good], b[good], HS[good]
        if not len(S):
            continue
        lam = np.linalg.solve(HS, (Gxu[S] - b)[..., None])[..., 0]
        x = x_u[None] - np.einsum("nkp,nk->np", W.T[S], lam)
        g = x @ G.T
        feas = np.all(g <= h + feas_tol, axis=1) & np.all(g >= l - feas_tol, axis=1)
        for i in np.flatnonzero(feas):
            out.append((tuple(S[i]), tuple(sg[i]), x[i], float(cost(x[i]))))
    return out


def enumerate_qp(Om, q, G, l, h, feas_tol=1e-9):
    """Brute force: the minimum of ``1/2 x'Om x + q'x`` over ``l <= G x <= h`` by enumerating every
    active set of at most ``N`` rows, each at its lower or upper bound.

    For each set ``S`` (with sides) the equality-constrained optimum is solved in closed form;
    among those feasible (to ``feas_tol``) the one with the least cost is returned as
    ``(x, cost)``. The optimum is one of them: it minimises the cost on the affine set of a
    linearly independent subset of its active rows whose normals span its gradient.
    Singular sets (relative determinant below 1e-12) are skipped.

    In float64 this is exact only to round-off and to ``feas_tol``: a vertex infeasible by
    1e-10 is accepted and can cost less than the true optimum. :func:`exact_qp` settles it.
    """
    pts = _active_set_points(Om, q, G, l, h, feas_tol)
    if not pts:
        return None, np.inf
    x, f = min(((p[2], p[3]) for p in pts), key=lambda t: t[1])
    return x, f


def _fractions(a):
    from fractions import Fraction

    return [Fraction(float(v)) for v in np.ravel(a)]


def _solve_exact(A, b):
    """Gaussian elimination in rational arithmetic (A square, list of lists of Fractions);
    None when singular."""
    n = len(A)
    M = [row[:] + [b[i]] for i, row in enumerate(A)]
    for c in range(n):
        piv = next((r for r in range(c, n) if M[r][c] != 0), None)
        if piv is None:
            return None
        M[c], M[piv] = M[piv], M[c]
        for r in range(n):
            if r != c and M[r][c] != 0:
                f = M[r][c] / M[c][c]
                M[r] = [a - f * p for a, p in zip(M[r], M[c])]
    return [M[i][n] / M[i][i] for i in range(n)]


def exact_cost(Om, q, x):
    """``1/2 x'Om x + q'x`` in exact rational arithmetic of the float64 data (a Fraction)."""
    n = Om.shape[0]
    O, qq, xx = _fractions(Om), _fractions(q), _fractions(x)
    quad = sum(xx[i] * O[i * n + j] * xx[j] for i in range(n) for j in range(n))
    return quad / 2 + sum(a * b for a, b in zip(qq, xx))


def exact_qp(Om, q, G, l, h, window=1e-6):
    """The exact optimum's cost (a Fraction) of the QP whose data are the float64 numbers given,
    in rational arithmetic: the float64 enumeration proposes every active set whose point is
    feasible to a loose 1e-6 and costs within ``window`` (relative) of the best; each is solved
    exactly (the KKT system of Om and the set's rows), kept only if it is exactly feasible on
    every row, and the least exact cost wins. The window is measured from the best point feasible
    to 1e-9, which costs no more than the true optimum's float64 point; so the true optimum's set,
    feasible and optimal to round-off, is always proposed."""
    tight = [p[3] for p in _active_set_points(Om, q, G, l, h, 1e-9)]
    pts = _active_set_points(Om, q, G, l, h, 1e-6 * (1 + np.abs(np.r_[l[np.isfinite(l)], h[np.isfinite(h)]]).max(initial=0)))
    if not tight:
        return None
    f_best = min(tight)
    n, P = Om.shape[0], G.shape[0]
    O, qq, GG = _fractions(Om), _fractions(q), _fractions(G)
    lo, hi = [None if not np.isfinite(v) else _fractions([v])[0] for v in l], \
             [None if not np.isfinite(v) else _fractions([v])[0] for v in h]
    best = None
    for S, sides, _, f in pts:
        if f > f_best + window * max(1.0, abs(f_best)):
            continue
        k = len(S)
        A = [[O[i * n + j] for j in range(n)] + [GG[s * n + i] for s in S] for i in range(n)]
        A += [[GG[s * n + j] for j in range(n)] + [0] * k for s in S]
        rhs = [-v for v in qq] + [hi[s] if sd > 0 else lo[s] for s, sd in zip(S, sides)]
        sol = _solve_exact(A, rhs)
        if sol is None:
            continue
        x = sol[:n]
        g = [sum(GG[r * n + j] * x[j] for j in range(n)) for r in range(P)]
        if any((hi[r] is not None and g[r] > hi[r]) or (lo[r] is not None and g[r] < lo[r]) for r in range(P)):
            continue
        c = sum(x[i] * O[i * n + j] * x[j] for i in range(n) for j in range(n)) / 2 + sum(a * b for a, b in zip(qq, x))
        if best is None or c < best:
            best = c
    return best
