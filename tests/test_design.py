"""Plant augmentation, Laguerre basis, DMPC design and observer against independent references."""

import numpy as np
import pytest
import scipy.signal
from jax.test_util import check_grads
import jax.numpy as jnp

from ngmpc_jax import dmpc, laguerre, model, observer
from ngmpc_jax.nonlinear_gain import k_nl, k_nl_max

from . import reference as ref


def test_augmented_eigenvalues_match_paper(paper_design):
    _, _, _, d = paper_design
    eig = np.sort(np.linalg.eigvals(np.asarray(d.A)).real)
    # The paper, section 4.1: 1, 0.9992, 0.6811, 0.1887.
    np.testing.assert_allclose(eig, [0.1887, 0.6811, 0.9992, 1.0], atol=5e-5)


def test_augmented_matrices_match_eq9(paper_design):
    plant, _, _, d = paper_design
    A, B, C = ref.augment(np.asarray(plant.Ap), np.asarray(plant.Bp), np.asarray(plant.Cp))
    np.testing.assert_array_equal(np.asarray(d.A), A)
    np.testing.assert_array_equal(np.asarray(d.B), B)
    np.testing.assert_array_equal(np.asarray(d.C), C)
    # eq. (9) as printed
    np.testing.assert_allclose(A[3], [0, 0.0016, 0, 1], atol=0)


def test_rank_checks():
    Ap = np.array([[0.5, 0.0], [0.0, 0.3]])
    assert model.is_observable_np(*[model.augment_np(Ap, np.ones((2, 1)), np.array([[1.0, 1.0]]))[i] for i in (0, 2)])
    # A mode invisible from y is not observable.
    A, _, C = model.augment_np(Ap, np.ones((2, 1)), np.array([[1.0, 0.0]]))
    assert not model.is_observable_np(A, C)
    # A mode not driven by u is not controllable.
    A, B, _ = model.augment_np(Ap, np.array([[1.0], [0.0]]), np.array([[1.0, 1.0]]))
    assert not model.is_controllable_np(A, B)


@pytest.mark.parametrize("alpha,N", [(0.0, 1), (0.1, 3), (0.5, 4), (0.9, 6)])
def test_laguerre_matches_filter_impulse_responses(alpha, N):
    Al, L0 = laguerre.lagd(alpha, N)
    seq = np.asarray(laguerre.laguerre_sequence(Al, L0, 40))
    np.testing.assert_allclose(seq, ref.laguerre_direct(alpha, N, 40), atol=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.6])
def test_laguerre_functions_are_orthonormal(alpha):
    Al, L0 = laguerre.lagd(alpha, 4)
    seq = np.asarray(laguerre.laguerre_sequence(Al, L0, 600))
    np.testing.assert_allclose(seq.T @ seq, np.eye(4), atol=1e-10)


def test_lagd_initial_condition_eq18():
    a, N = 0.3, 4
    _, L0 = laguerre.lagd(a, N)
    np.testing.assert_allclose(np.asarray(L0), np.sqrt(1 - a * a) * np.array([1, -a, a**2, -a**3]), rtol=1e-14)


@pytest.mark.parametrize("alpha,R,N,Np", [(0.1, 0.1, 3, 20), (0.5, 2.0, 4, 30), (0.0, 0.01, 1, 5)])
def test_omega_psi_against_direct_prediction_matrices(paper_design, alpha, R, N, Np):
    plant, _, _, d = paper_design
    A, B, C = (np.asarray(x) for x in (d.A, d.B, d.C))
    Om, Ps, _, _ = dmpc.omega_psi(d.A, d.B, alpha, R, N, Np)
    Om_ref, Ps_ref, _ = ref.omega_psi_direct(A, B, C, alpha, R, N, Np)
    np.testing.assert_allclose(np.asarray(Om), Om_ref, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(Ps), Ps_ref, rtol=1e-10, atol=1e-12 * np.abs(Ps_ref).max())


def test_kmpc_is_first_move_of_the_unconstrained_optimum(paper_design):
    _, _, _, d = paper_design
    A, B, C = (np.asarray(x) for x in (d.A, d.B, d.C))
    Om_ref, Ps_ref, Ls = ref.omega_psi_direct(A, B, C, 0.1, 0.1, 3, 20)
    x = np.array([1.0, -2.0, 0.5, 3.0])
    eta = np.linalg.solve(Om_ref, -Ps_ref @ x)  # eq. (22)
    np.testing.assert_allclose(-np.asarray(d.K_mpc) @ x, Ls[0] @ eta, rtol=1e-10)


def test_constraint_rows_eq26(paper_design):
    _, _, _, d = paper_design
    Ls = ref.laguerre_direct(0.1, 3, 5)
    M = np.asarray(dmpc.amplitude_rows(d.Al, d.L0, 5))
    np.testing.assert_allclose(M, np.cumsum(Ls, axis=0), atol=1e-14)
    np.testing.assert_allclose(np.asarray(dmpc.rate_rows(d.Al, d.L0, 5)), Ls, atol=1e-14)


@pytest.mark.parametrize("poles", [[0.0100, 0.0105, 0.0110, 0.0115], [0.2, 0.4, 0.6, 0.8], [-0.5, 0.1, 0.3, 0.9]])
def test_observer_gain_against_scipy_place_poles(paper_design, poles):
    _, _, _, d = paper_design
    A, C = np.asarray(d.A), np.asarray(d.C)
    K = np.asarray(observer.observer_gain(d.A, d.C, jnp.asarray(poles)))
    K_ref = scipy.signal.place_poles(A.T, C.T, poles).gain_matrix.ravel()
    np.testing.assert_allclose(K, K_ref, rtol=1e-6)
    # and the characteristic polynomial of A - K C is the one asked for (coefficients, not
    # eigenvalues: clustered poles such as the paper's make eigenvalues ill-conditioned)
    np.testing.assert_allclose(np.poly(A - np.outer(K, C[0])), np.poly(poles), atol=1e-9)


def test_nonlinear_gain_matches_paper():
    assert float(k_nl_max(12.0, 0.1)) == pytest.approx(1.811, abs=5e-4)  # section 4.3
    e = jnp.array([-1.0, -0.1, -0.05, 0.0, 0.05, 0.1, 1.0])
    np.testing.assert_allclose(np.asarray(k_nl(e, 12.0, 0.1)),
                               (np.exp(12 * np.clip(e, -0.1, 0.1)) + np.exp(-12 * np.clip(e, -0.1, 0.1))) / 2)
    assert float(k_nl(0.3, 0.0, 0.1)) == 1.0  # k = 0 is CMPC


@pytest.mark.slow  # 20-32 s: in the slow pass, to keep the default suite under 15 minutes
def test_grads_of_kmpc_in_R_and_alpha(paper_design):
    _, _, _, d = paper_design

    def K(R, alpha):
        Om, Ps, _, L0 = dmpc.omega_psi(d.A, d.B, alpha, R, 3, 20)
        return dmpc.kmpc(Om, Ps, L0)

    check_grads(K, (0.1, 0.1), order=1, modes=("fwd", "rev"), eps=1e-5)
    check_grads(K, (2.0, 0.7), order=2, modes=("fwd", "rev"), eps=1e-4)


def test_grads_of_kobs_in_poles(paper_design):
    _, _, _, d = paper_design
    f = lambda p: observer.observer_gain(d.A, d.C, p)  # noqa: E731
    check_grads(f, (jnp.array([0.2, 0.4, 0.6, 0.8]),), order=1, modes=("fwd", "rev"), eps=1e-5)
    check_grads(f, (jnp.array([0.0100, 0.0105, 0.0110, 0.0115]),), order=1, modes=("fwd", "rev"), eps=1e-6)
