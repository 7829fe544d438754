"""Perturbed plants: the rig the identified model of eq. (1) leaves out.

Each family is a pure, per-scenario transformation of the plant step of
:mod:`ngmpc_jax.model` (y in mm, u in PWM counts). One scenario's values are a
:class:`Perturbation` (scalars; batched with a leading axis by the rollout).
:class:`PerturbationStatic` (hashable, static under ``jit``) switches families
on or off, so a family that is off costs nothing.

The command ``u(k)`` from the controller reaches the rod through, in order:

1. PWM quantisation: ``round(u)`` to an integer count (``pwm_quantise``);
2. transport delay: ``u(k - delay)`` with ``delay`` in whole samples (``u = 0`` before ``k = 0``);
3. valve dead-zone: ``u - dz_ext`` if ``u > dz_ext``, ``u + dz_ret`` if ``u < -dz_ret``, else 0
   (asymmetric, in counts);
4. gain: ``gain * gain_extend * u`` for ``u > 0`` and ``gain * gain_retract * u`` for ``u < 0``
   (payload, supply pressure, asymmetric chamber areas);
5. friction on the rod: a Coulomb loss ``coulomb`` (counts) opposing the drive, and
   stiction: while ``|drive| < stiction`` the rod holds (its velocity states are zeroed
   and ``y`` does not move);
6. the plant, possibly with displaced poles (a different ``Ap`` per scenario, built
   when scenarios are drawn: :func:`displace_poles`);
7. end stops: ``y`` is held in ``[0, stroke]`` and the velocity states are zeroed when
   the rod hits one.

The measurement the controller sees is ``y`` quantised to the encoder resolution
(``round(y / q) q``) plus Gaussian noise of standard deviation ``noise_std_mm``,
drawn by a counter-based generator from (seed, scenario index, sample index)
(:func:`gaussian_noise`). It is therefore independent of the batch, the
chunking and the device count.
"""

from __future__ import annotations

from . import _x64  # noqa: F401  (float64 on)

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._soa import dot
from .config import PlantConfig, default_of
from .model import Plant, PlantState, plant_step

__all__ = [
    "Perturbation",
    "PerturbationStatic",
    "PerturbedState",
    "nominal_perturbation",
    "perturbed_init",
    "perturbed_measure",
    "perturbed_step",
    "command_path",
    "displace_poles",
    "gaussian_noise",
    "encoder_inverse",
    "companion_step",
    "is_companion",
    "FAMILIES",
]

# Field names of Perturbation that are drawn from distributions (config keys).
FAMILIES = ("gain", "gain_extend", "gain_retract", "pole_shift", "deadzone_extend", "deadzone_retract",
            "delay", "stiction", "coulomb", "encoder_mm", "noise_std_mm")


class Perturbation(NamedTuple):
    """One scenario's perturbation values (see the module docstring for each)."""

    gain: object
    gain_extend: object
    gain_retract: object
    deadzone_extend: object
    deadzone_retract: object
    delay: object          # int32 samples
    stiction: object
    coulomb: object
    encoder_mm: object     # 0: no quantisation
    noise_std_mm: object
    noise_key: object      # uint32 (2,): raw PRNG key data for this scenario


@dataclasses.dataclass(frozen=True)
class PerturbationStatic:
    """Which families are on, and the static sizes they need."""

    max_delay: int = 0
    pwm_quantise: bool = False
    deadzone: bool = False
    gain: bool = False
    friction: bool = False
    end_stops: bool = False
    stroke_mm: float = default_of(PlantConfig, "stroke_mm")
    encoder: bool = False
    noise: bool = False
    companion: bool = False  # Ap is companion form with Bp = e_n (as displace_poles makes it)


def nominal_perturbation(dtype=jnp.float64) -> Perturbation:
    z = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    return Perturbation(one, one, one, z, z, jnp.zeros((), jnp.int32), z, z, z, z,
                        jnp.zeros((2,), jnp.uint32))


class PerturbedState(NamedTuple):
    plant: PlantState
    delay_line: tuple  # u(k-1), ..., u(k-max_delay)


def perturbed_init(base: PlantState, ps: PerturbationStatic) -> PerturbedState:
    z = jnp.zeros((), base.y.dtype)
    return PerturbedState(base, tuple(z for _ in range(ps.max_delay)))


def perturbed_measure(pert: Perturbation, ps: PerturbationStatic, y, k, inv_q=None):
    """What the controller measures at sample ``k`` when the rod is at ``y``.

    ``inv_q`` (``1 / encoder_mm``, or 0 for none) may be passed precomputed to spare a division.
    """
    if ps.encoder:
        q = pert.encoder_mm
        if inv_q is None:
            inv_q = encoder_inverse(q)
        y = jnp.where(q > 0, jnp.round(y * inv_q) * q, y)
    if ps.noise:
        y = y + pert.noise_std_mm * gaussian_noise(pert.noise_key, k).astype(y.dtype)
    return y


def encoder_inverse(encoder_mm):
    """``1 / encoder_mm``, or 0 where there is no encoder quantisation (``encoder_mm = 0``)."""
    on = encoder_mm > 0
    return jnp.where(on, 1.0 / jnp.where(on, encoder_mm, 1.0), 0.0)


def _pcg_hash(x):
    """The PCG hash of Jarzynski and Olano (JCGT 2020), uint32 -> uint32."""
    state = x * jnp.uint32(747796405) + jnp.uint32(2891336453)
    word = ((state >> ((state >> jnp.uint32(28)) + jnp.uint32(4))) ^ state) * jnp.uint32(277803737)
    return (word >> jnp.uint32(22)) ^ word


def gaussian_noise(key, k):
    """Standard normal number for sample ``k`` of the scenario with ``key = (seed, index)``.

    A counter-based generator, so the stream depends only on (seed, scenario, k):
    the PCG hash ``h(h(seed ^ h(index)) ^ k)`` split into two 16-bit uniforms
    ``u1, u2`` in (0, 1), turned into a normal by Box-Muller,
    ``sqrt(-2 ln u1) cos(2 pi u2)``, in float32. It costs a few integer operations
    per sample instead of a threefry block (tests check it against a NumPy
    transcription and its moments).
    """
    key = jnp.asarray(key, jnp.uint32)
    base = _pcg_hash(key[0] ^ _pcg_hash(key[1]))
    h = _pcg_hash(base ^ jnp.asarray(k).astype(jnp.uint32))
    # Two 16-bit uniforms in (0, 1) from one hash and a float32 transform: u1 >= 2^-17
    # still allows tails to 4.85 sigma, and float32 transcendentals vectorise twice as wide.
    f32 = jnp.float32
    scale = f32(1.0 / 65536.0)
    u1 = ((h >> jnp.uint32(16)).astype(f32) + f32(0.5)) * scale
    u2 = ((h & jnp.uint32(0xFFFF)).astype(f32) + f32(0.5)) * scale
    return jnp.sqrt(f32(-2.0) * jnp.log(u1)) * _cos_2pi(u2)


def _cos_2pi(u):
    """``cos(2 pi u)`` for ``u`` in (0, 1) as ``-cos(x)``, ``x = 2 pi u - pi``, by its Taylor
    series to ``x^16`` (error below 5e-6 on [-pi, pi]). A polynomial vectorises where the
    library cosine may not; the tests check it against ``numpy.cos``."""
    x = u * jnp.float32(2.0 * np.pi) - jnp.float32(np.pi)
    x2 = x * x
    acc = jnp.float32(1.0 / math.factorial(16))
    for n in range(14, -1, -2):
        acc = acc * x2 * (-1) + jnp.float32(1.0 / math.factorial(n))
    return -acc


def _drive(pert: Perturbation, ps: PerturbationStatic, u):
    """Steps 3-5 on the (quantised, delayed) valve command: the effective plant input."""
    if ps.deadzone:
        u = jnp.where(u > pert.deadzone_extend, u - pert.deadzone_extend,
                      jnp.where(u < -pert.deadzone_retract, u + pert.deadzone_retract, 0.0))
    if ps.gain:
        u = u * pert.gain * jnp.where(u > 0, pert.gain_extend, pert.gain_retract)
    stuck = None
    if ps.friction:
        stuck = jnp.abs(u) < pert.stiction
        u = jnp.sign(u) * jnp.maximum(jnp.abs(u) - pert.coulomb, 0.0)
    return u, stuck


def command_path(pert: Perturbation, ps: PerturbationStatic, line: tuple, u):
    """Steps 1-2 (PWM quantisation, transport delay): ``(command reaching the valves, new delay line)``."""
    if ps.pwm_quantise:
        u = jnp.round(u)
    if ps.max_delay:
        hist = (u,) + line  # hist[j] = u(k - j)
        applied = hist[0]
        for j in range(1, ps.max_delay + 1):
            applied = jnp.where(pert.delay == j, hist[j], applied)
        line = hist[:-1]
        u = applied
    return u, line


def perturbed_step(plant: Plant, pert: Perturbation, ps: PerturbationStatic, s: PerturbedState, u):
    """Advance the perturbed plant one sample with controller command ``u``."""
    u, line = command_path(pert, ps, s.delay_line, u)
    drive, stuck = _drive(pert, ps, u)
    base = s.plant
    nxt = companion_step(plant, base, drive) if ps.companion else plant_step(plant, base, drive)
    dxp, y = nxt.dxp, nxt.y
    if stuck is not None:
        # The rod holds: no motion this sample, and it starts again from rest.
        dxp = tuple(jnp.where(stuck, 0.0, x) for x in dxp)
        y = jnp.where(stuck, base.y, y)
    if ps.end_stops:
        hit = (y < 0.0) | (y > ps.stroke_mm)
        y = jnp.clip(y, 0.0, ps.stroke_mm)
        dxp = tuple(jnp.where(hit, 0.0, x) for x in dxp)
    return PerturbedState(PlantState(dxp, y, drive), line)


def companion_step(plant: Plant, state: PlantState, u) -> PlantState:
    """:func:`ngmpc_jax.model.plant_step` for a companion-form ``Ap`` with ``Bp = e_n``.

    Only the last row of ``Ap`` and ``Cp`` are read: the shift rows are structural. With one
    plant per scenario this reads 2n coefficients per step instead of n^2 + 2n.
    """
    du = u - state.u_prev
    x = state.dxp
    last = dot(plant.Ap[-1], x) + du
    dxp = tuple(x[1:]) + (last,)
    return PlantState(dxp, state.y + dot(plant.Cp[0], dxp), u)


def is_companion(Ap, Bp) -> bool:
    """True if ``Ap`` (or every ``Ap[s]``) is companion form with ``Bp = e_n``."""
    Ap = np.asarray(Ap, np.float64)
    Bp = np.asarray(Bp, np.float64)
    n = Ap.shape[-1]
    shift = np.eye(n, k=1)[:-1]
    e_n = np.zeros((n, 1))
    e_n[-1] = 1.0
    return bool(np.all(Ap[..., :-1, :] == shift) and np.all(Bp.reshape(Bp.shape[:-2] + (n, 1)) == e_n))


def displace_poles(Ap, Bp, Cp, shifts) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plants with the poles of ``(Ap, Bp, Cp)`` moved by ``shifts`` (shape ``(S, n)``), in NumPy.

    The transfer function ``Cp (zI - Ap)^-1 Bp = b(z) / a(z)`` keeps its numerator
    ``b``; the real poles ``p_i`` (sorted ascending) become ``p_i + shift_i``
    (a complex pair is moved radially by the shift of its first member), and the
    result is realised in the controllable companion form (``Bp = e_n``), which
    for the paper's plant is the form of eq. (1). Returns ``(Ap, Bp, Cp, max|pole|)``
    with shapes ``(S, n, n)``, ``(S, n, 1)``, ``(S, 1, n)``, ``(S,)``.
    """
    Ap, Bp, Cp = (np.asarray(x, np.float64) for x in (Ap, Bp, Cp))
    n = Ap.shape[0]
    shifts = np.asarray(shifts, np.float64).reshape(-1, n)
    poles = np.linalg.eigvals(Ap)
    order = np.argsort(poles.real + 1e-9 * poles.imag)
    poles = poles[order]
    a = np.poly(Ap)  # monic denominator, length n + 1
    # numerator of Cp (zI - Ap)^-1 Bp through the Markov parameters: b(z) = a(z) G(z)
    markov = [(Cp @ np.linalg.matrix_power(Ap, k) @ Bp).item() for k in range(n)]
    b = np.zeros(n)  # coefficients of z^(n-1) ... z^0
    for i in range(n):
        b[i] = sum(a[j] * markov[i - j] for j in range(i + 1))
    new_poles = np.empty((shifts.shape[0], n), np.complex128)
    for i, p in enumerate(poles):
        if abs(p.imag) < 1e-12:
            new_poles[:, i] = p.real + shifts[:, i]
        else:
            ref = i if p.imag > 0 else int(np.argmin(np.abs(poles - np.conj(p))))
            r = np.abs(p) + shifts[:, min(i, ref)]
            new_poles[:, i] = r * np.exp(1j * np.angle(p))
    S = shifts.shape[0]
    A_out = np.zeros((S, n, n))
    A_out[:, np.arange(n - 1), np.arange(1, n)] = 1.0
    # monic polynomials prod_i (z - p_i) for all plants at once: [1, a1, ..., an]
    coef = np.ones((S, 1), np.complex128)
    for i in range(n):
        coef = np.concatenate([coef, np.zeros((S, 1))], axis=1) - new_poles[:, i:i + 1] * np.concatenate(
            [np.zeros((S, 1)), coef], axis=1)
    A_out[:, -1, :] = -np.real(coef)[:, :0:-1]
    B_out = np.zeros((S, n, 1))
    B_out[:, -1, 0] = 1.0
    C_out = np.broadcast_to(b[::-1].reshape(1, 1, n), (S, 1, n)).copy()
    return A_out, B_out, C_out, np.max(np.abs(new_poles), axis=1)
