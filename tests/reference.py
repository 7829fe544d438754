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
    n = A.shape[0]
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


def closed_loop_numpy(Ap, Bp, Cp, K_mpc, K_obs, r, steps, k, e_max, u_min=-255.0, u_max=255.0):
    """The loop of the core issue as a plain NumPy loop (n_constrained = 1: a clip)."""
    A, B, C = augment(Ap, Bp, Cp)
    n = Ap.shape[0]
    xp = np.zeros(n)
    xh = np.zeros(n + 1)
    u_prev = 0.0
    ys, us = np.zeros(steps), np.zeros(steps)
    for t in range(steps):
        y = float(Cp.ravel() @ xp)
        e = xh[-1] - r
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


def enumerate_qp(Om, q, G, l, h, feas_tol=1e-9):
    """Brute force: the minimum of ``1/2 x'Om x + q'x`` over ``l <= G x <= h`` by enumerating every
    active set of at most ``N`` rows, each at its lower or upper bound.

    For each set ``S`` (with sides) the equality-constrained optimum is solved in closed form;
    among those feasible (to ``feas_tol``) the one with the least cost is returned as
    ``(x, cost)``. The optimum is one of them: it minimises the cost on the affine set of a
    linearly independent subset of its active rows whose normals span its gradient.
    Singular sets (relative determinant below 1e-12) are skipped.
    """
    import itertools

    N, P = Om.shape[0], G.shape[0]
    x_u = -np.linalg.solve(Om, q)
    W = np.linalg.solve(Om, G.T)
    H = G @ W
    Gxu = G @ x_u
    cost = lambda x: 0.5 * np.einsum("...i,ij,...j->...", x, Om, x) + x @ q  # noqa: E731
    if np.all(Gxu <= h + feas_tol) and np.all(Gxu >= l - feas_tol):
        return x_u, float(cost(x_u))
    best = (None, np.inf)
    for k in range(1, min(N, P) + 1):
        combos = np.array(list(itertools.combinations(range(P), k)), dtype=np.int64)
        sides = np.array(list(itertools.product((1, -1), repeat=k)), dtype=np.int64)
        S = np.repeat(combos, len(sides), axis=0)
        sg = np.tile(sides, (len(combos), 1))
        b = np.where(sg > 0, h[S], l[S])
        ok = np.all(np.isfinite(b), axis=1)
        S, b = S[ok], b[ok]
        HS = H[S[:, :, None], S[:, None, :]]
        good = np.linalg.det(HS) > 1e-12 * np.prod(np.diagonal(HS, axis1=1, axis2=2), axis=1)
        S, b, HS = S[good], b[good], HS[good]
        if not len(S):
            continue
        lam = np.linalg.solve(HS, (Gxu[S] - b)[..., None])[..., 0]
        x = x_u[None] - np.einsum("nkp,nk->np", W.T[S], lam)
        g = x @ G.T
        feas = np.all(g <= h + feas_tol, axis=1) & np.all(g >= l - feas_tol, axis=1)
        if feas.any():
            f = cost(x[feas])
            i = int(np.argmin(f))
            if f[i] < best[1]:
                best = (x[feas][i], float(f[i]))
    return best
