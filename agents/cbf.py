"""The control-barrier-function math of the safety filter, written once for floats and arrays.

Every function here is elementwise: it runs on Python floats for one state (with the ``math``
namespace of :func:`ballbeam_env.dynamics.ops_for`) and on NumPy arrays for a batch (NumPy's
ufuncs), giving the same numbers, as the dynamics kernels do. The wrapper that applies it to an
agent is :class:`agents.safety.SafetyFilter`.

Why the report's filter fails
-----------------------------
The report's CBF acts as if the voltage set the ball's acceleration. Under eq. (1) it sets the
servo's angular acceleration: it first appears in the fourth derivative of ``z``. A barrier on
``z`` needs the whole chain ``z -> dz -> z'' -> z''' -> u``.

The barrier chain
-----------------
Write eq. (1) as a chain of four integrators plus one term (the worse approximation of Hauser et
al., :func:`agents.feedback_linearization.output_derivatives`)::

    z'' = zeta3 - d,    zeta3 = a sin(theta),   zeta4 = d zeta3/dt = a cos(theta) dtheta,
    d zeta4/dt = lf(x) + lg(x) u,               lg = a K cos(theta) / tau  (> 0 for |theta| < 90 deg)

with ``a = 5 g r_g / (7 L)`` and ``d = (5/7)(L/2 - z)(r_g/L)^2 dtheta^2 cos^2(theta)`` the
centripetal term. For each wall ``s = +1, -1`` and ``h = z_max - s z`` the filter builds the
exponential-CBF cascade (Nguyen and Sreenath 2016; Xiao and Belta 2019) with rates
``lambda_1..4 > 0``::

    psi_1 = h' + l1 h
    psi_2 = -s zeta3 + (l1 + l2) h' + l1 l2 h - [s=-1] D
    psi_3 = -s zeta4 - (l1 + l2) s zeta3 + l1 l2 h' - [s=-1] (l1 + l2) D + l3 psi_2

and enforces ``d psi_3/dt + l4 psi_3 >= 0`` with ``d`` at its worst (0 for ``s = +1``, ``D`` for
``s = -1``), affine in ``u`` with the coefficient ``-s lg``, which never vanishes. The neglected
term ``d`` enters every level with the sign ``+s``: it is ``>= 0``, so it can only help against
the upper wall (``s = +1``); against the lower wall it is bounded by
``D = (5/7)(L/2 + z_max)(r_g/L)^2 W^2``, because a second barrier keeps the servo rate
``|dtheta| <= W`` (exact, relative degree 1). A third keeps ``|theta| <= theta_max`` (exact,
relative degree 2: ``h_th'' + (m1 + m2) h_th' + m1 m2 h_th >= 0``).

A further acceleration ``f`` of the ball (friction, bounded by ``|f| <= F``,
:attr:`Constants.F`) enters like ``d``; section "Friction" below says where a wall is charged for
it. A beam offset (``PlantParams.theta_offset``: the ball feels ``theta + offset``) enters the
position walls' chain exactly, ``zeta3 = a sin(theta + offset)``, ``zeta4 = a cos(theta + offset)
dtheta``; the servo's own rows are on ``theta``.

Friction
--------
Eqs. (17)-(18), as :func:`ballbeam_env.dynamics.step` integrates them, add to the frictionless
acceleration ``a0 = zeta3 - d`` (times ``s``: towards the wall ``s``) a friction term ``f`` with
``n = (5 g / 7)(r_g / L)|cos(theta)| <= a`` and three cases, written for the upper wall
(``s = +1``; the lower one is its mirror, ``dz -> -dz``):

(a) rolling towards the wall, ``dz > 0``: ``f = -mu_r n <= 0``;
(b) at rest, ``dz = 0``: ``z'' = sign(a0) max(0, |a0| - mu_s n)`` lies between 0 and ``a0``, so
    ``f <= 0`` if ``a0 >= 0``, and if ``a0 < 0`` the ball does not move towards the wall
    (``z'' <= 0``) although ``f = z'' - a0`` is up to ``mu_s n`` towards it;
(c) rolling away from it, ``dz < 0``: ``f = +mu_r n <= F`` (a ball whose speed crosses zero stops:
    friction brings the ball to rest but never reverses it).

So friction pushes a ball towards a wall only while the ball leaves that wall (c), or cancels an
away push at rest (b). The rows charge ``F`` to a wall only where the ball may be leaving it
(``s dz < 0``; with the estimation bound, where any speed of the error set is: ``s dz - spread <
0``, :func:`barrier_terms`) and nothing where it is at rest or approaching. Where it is charged
the rows are those of the bounded disturbance above (``h'' >= -s zeta3 - F``, exact); in (a) and
in (b) with ``a0 >= 0`` friction only adds to ``h''`` (``h = z_max - s z``), so the frictionless
rows hold with the true friction: every level of the cascade is at least what the rows assume.

What this gives up, and the bound. Two gaps are left, both with the ball not moving towards the
wall: (i) a ball held by static friction against an away push (b, ``a0 < 0``): the rows count on
the push moving it away, the ball stays; (ii) the instant a ball turns from approaching to leaving,
where the charge switches on and ``psi_2, psi_3`` drop by ``F`` and ``(l1 + l2 + l3) F``. Neither
moves the ball towards the wall by itself; each leaves the cascade's levels a bounded negative part
that decays as for a start outside the safe set. A bound that holds for any friction sequence:
where ``F`` is charged the row is ``B_F = B_0 - q3 F`` with ``B_0`` the frictionless row, so the
rows as charged imply the frictionless rows at every state; and the frictionless rows, on a plant
whose ball acceleration towards the wall exceeds the modelled one by at most ``e_max``, give level
by level with the comparison lemma (each level obeys ``psi_k' + l_k psi_k >= psi_(k+1)`` minus what
the excess takes from it; the kernels ``exp(-l t)`` are positive)::

    psi_3 >= -k3 e_max / l4,                  k3 = l1 l2 + l3 (l1 + l2)
    psi_2 >= -(k3 / l4 + l1 + l2) e_max / l3
    h     >= -q3 e_max / (l1 l2 l3 l4),       q3 = l1 l2 + l3 (l1 + l2) + l4 (l1 + l2 + l3)

from a start in the safe set (``h, psi_1, psi_2, psi_3 >= 0``), continuous time, true state. With
``e_max = F`` and the default rates (``q3 / (l1 l2 l3 l4) = 709 / 3600 = 0.197 s^2``) the ball
passes the wall by at most ``0.197 F``: 6.2 mm on the fitted ``_hw`` plants (``mu_r = 0.0755``,
``F = 0.032 m/s^2``), inside the 1 cm between the wall and the score's 0.19 m, and 12.4 mm for
``mu_s = 0.15`` (``F = 0.063 m/s^2``), beyond it. The bounds per event are much smaller. Write
``m3 = 2.9e-4 s^3`` and ``m2 = 0.0116 s^2`` for the largest ``-h`` that a unit negative part of
``psi_3`` and of ``psi_2`` cause when they decay (``psi_3' = -l4 psi_3`` down the chain, default
rates). After (ii) the charged rows are exact again, so it costs at most ``m3 (l1 + l2 + l3) F +
m2 max(F - mu_s n, 0)``: 0.17 mm and 0.29 mm on the two plants. While (i) lasts the ball does not
move; it leaves ``psi_3 >= -k3 mu_s n / l4`` and ``psi_2 >= -(k3 / l4 + l1 + l2) mu_s n / l3``,
which cost ``(1.73 m3 + 0.77 m2) mu_s n = 0.0095 s^2 mu_s n`` once the ball moves towards the wall
(0.28 mm and 0.59 mm). Repeated events add their decaying parts; the uniform bound holds
whatever their number. With the
friction margin charged everywhere (before), the rows were exact, and a ball at rest near the wall
was charged ``F`` on top of its push: it was held where ``h >= (1 + (l1 + l2) / l3)(push + F) /
(l1 l2)`` (``docs/agents.md``).

The credit. Friction also *helps*: a ball rolling towards a wall (a) is slowed by
``mu_r n``, where ``n = a |cos(theta + offset)|`` follows the angle the ball feels, so by at least
``Fc = mu_r a cos(theta_max + |offset|)`` inside the angle wall (the filter takes ``mu_r`` and the
offset from its context, times ``SafetyConfig.friction_credit``, 1 by default). The rows credit
``Fc`` to a wall where every speed of the error set approaches it (``s dz - spread > 0``): there
they are those of a plant that pulls the ball back by ``Fc`` (``h'' >= -s zeta3 + Fc``, a lower
bound for the nominal plant in (a)), elsewhere as above. Without it the cascade is blind to the
friction that stops a ball near a wall: at rest (``h' = 0``, servo still) its third level lets the
beam push the ball towards the wall by at most ``l1 l2 l3 h / (l1 + l2 + l3)`` (5.6 ``h`` with the
default rates), so a ball pushed towards a wall stops where that falls below rolling friction,
about 6 mm inside it on the fitted plants (``tests/test_safety.py``: 6.2 mm; 2.9 mm with the
credit). What the credit changes in the bound: a credited row is ``B_C = B_0 + q3 Fc``, so every
row as enforced (credited, frictionless or charged, ``B_0 - q3 F``) implies ``B_0 + q3 Fc >= 0``,
the row of the frictionless plant pulled back by a constant ``Fc``, whose levels are those of
``B_0`` raised by ``Fc`` and ``(l1 + l2 + l3) Fc``; the true ball accelerates towards the wall by
at most ``F + Fc`` more than that plant (a ball at rest or leaving that the estimate has
approaching included; a plant with less rolling friction than the credit too, as its shortfall
on the credited rows is at most ``Fc``), and the comparison lemma above with ``e_max = F + Fc``
gives that the ball passes the wall by at most ``0.197 (F + Fc)``, 9.5 mm on the fitted plants
(``Fc = 0.0166 m/s^2``), still inside the 1 cm to 0.19 m (17.0 mm for ``mu_s = 0.15, mu_r =
0.1``, beyond it as the 12.4 mm without the credit were). A plant with more friction than the
nominal ``F`` adds its excess: the held-out group's draws up to 1.5 times the fitted coefficients
give 12.0-12.6 mm (8.7-9.3 mm without the credit), beyond the 1 cm. The per-event figures above
are without the credit; with it the switch from approaching to leaving drops ``psi_2`` by
``F + Fc`` instead of ``F``, and a ball that stops while approaching loses the credit (a drop of
``Fc``): both bounded events of the same kind, inside the uniform bound.

The filter's input is the closest voltage to the nominal one that meets every row
``A_u u + B >= 0`` within ``|u| <= u_max`` (:func:`safe_interval`): a one-dimensional quadratic
programme, solved exactly. When the rows cannot all be met, they are kept in the priority order
position walls, servo rate, servo angle.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.common import angle_barrier_terms
from ballbeam_env import dynamics

__all__ = [
    "Constants",
    "barrier_terms",
    "centripetal_bound",
    "position_cascade",
    "row_margins",
    "row_margins_components",
    "safe_interval",
    "start_set_margin",
    "worse_chain",
    "SCALAR",
    "ARRAY",
]

SCALAR = dynamics.ops_for(0.0)
ARRAY = dynamics.ops_for(np.zeros(1))


def worse_chain(theta: float, dtheta: float, p) -> tuple[float, float, float, float]:
    """``zeta3, zeta4, lf, lg`` of the worse approximation for one state, in plain floats.

    The same expressions as :func:`agents.feedback_linearization.output_derivatives` with
    ``better=False`` (a test checks that they agree), written with ``math`` for speed.
    """
    a = p.gain
    s, c = math.sin(theta), math.cos(theta)
    return a * s, a * c * dtheta, -a * s * dtheta * dtheta - a * c * dtheta / p.tau, a * c * p.K / p.tau


def centripetal_bound(p, z_max: float, rate_max: float) -> float:
    """``D``: the largest centripetal deceleration for ``|z| <= z_max``, ``|dtheta| <= W``, m/s^2."""
    return -float(dynamics.ball_acceleration(-z_max, 0.0, rate_max, p))


class Constants(NamedTuple):
    """Everything the barrier conditions need besides the state, computed once per filter."""

    z_max: float  # position wall, m
    l1: float  # rates of the position cascade, 1/s
    c1: float  # l1 + l2
    c0: float  # l1 l2
    l3: float
    l4: float
    D: float  # centripetal_bound, m/s^2
    c1D: float  # c1 D
    a: float  # 5 g r_g / (7 L), m/s^2
    K: float  # servo gain, rad/(s V)
    tau: float  # servo time constant, s
    k_tau: float  # K / tau
    rate_max: float  # W, rad/s
    rate_gain: float  # k of the servo-rate barrier, 1/s
    theta_max: float  # servo angle wall, rad
    m_sum: float  # m1 + m2 of the angle cascade, 1/s
    m_prod: float  # m1 m2, 1/s^2
    u_max: float  # input bound, V
    F: float = 0.0  # bound on a further ball acceleration of either sign (friction), m/s^2
    c1F: float = 0.0  # c1 F
    offset: float = 0.0  # the ball feels the beam at theta + offset (PlantParams.theta_offset), rad
    Fc: float = 0.0  # friction credited against a ball surely approaching a wall (<= F), m/s^2

    @classmethod
    def build(cls, p, cfg, u_max: float, F: float = 0.0, Fc: float = 0.0) -> Constants:
        """From the plant ``p`` (its ``theta_offset`` included), a config with ``z_max, rate_max,
        rates, theta_rates, rate_gain, theta_max`` (:class:`agents.safety.SafetyConfig`), the
        input bound, ``F`` and the credit ``Fc`` (module docstring, "Friction")."""
        if not 0.0 <= Fc <= F:
            raise ValueError(f"the friction credit Fc = {Fc} must lie in [0, F = {F}]")
        l1, l2, l3, l4 = cfg.rates
        m1, m2 = cfg.theta_rates
        c1 = l1 + l2
        D = centripetal_bound(p, cfg.z_max, cfg.rate_max)
        k_tau = p.K / p.tau
        return cls(
            cfg.z_max, l1, c1, l1 * l2, l3, l4, D, c1 * D, p.gain, p.K, p.tau, k_tau,
            cfg.rate_max, cfg.rate_gain, cfg.theta_max, m1 + m2, m1 * m2, float(u_max),
            float(F), c1 * float(F), float(getattr(p, "theta_offset", 0.0)), float(Fc),
        )  # fmt: skip


def barrier_terms(k: Constants, z, dz, th, w, ops, spread=0.0):
    """Every barrier quantity at the state ``(z, dz, th, w)``, elementwise: floats for one state
    (``ops`` = :data:`SCALAR`) or arrays (:data:`ARRAY`).

    Returns ``(h, psi1, psi2, psi3, A_u, B)`` of the upper wall (``s = +1``), the same of the lower
    wall (``s = -1``, with the margin ``D``), then ``(A_u, B)`` of the servo-rate rows and of the
    servo-angle rows (``s = +1`` then ``-1``): 20 values, each constraint being ``A_u u + B >= 0``
    (module docstring). The walls' expressions are the cascade with ``s`` written out.

    The friction margin ``F`` is charged to a wall only where the ball may be leaving it
    (``s dz - spread < 0``; ``spread`` >= 0 is the half-width of the ball speed's error set, so
    every speed the set allows is covered): friction opposes the motion, so a ball at rest or
    moving towards a wall is not pushed towards it; where every speed approaches the wall
    (``s dz - spread > 0``) the credit ``Fc`` is counted for it instead (module docstring,
    "Friction").
    """
    (z_max, l1, c1, c0, l3, l4, D, c1D, a, K, tau, k_tau, rate_max, rate_gain, theta_max, m_sum, m_prod, _, F, c1F, offset, Fc) = k  # fmt: skip
    F_u = F_l = F
    c1F_u = c1F_l = c1F
    if F:  # (a frictionless context keeps the exact expressions of the ideal plant)
        F_u = ops.where(dz - spread < 0.0, F, 0.0)
        F_l = ops.where(dz + spread > 0.0, F, 0.0)
        if Fc:  # a ball surely rolling towards a wall is slowed by at least Fc: credited
            F_u = ops.where(dz - spread > 0.0, -Fc, F_u)
            F_l = ops.where(dz + spread < 0.0, -Fc, F_l)
        c1F_u, c1F_l = c1 * F_u, c1 * F_l
    # The worse approximation's chain (worse_chain): z'' = zeta3 - d, d zeta4/dt = lf + lg u,
    # at the angle the ball feels (the servo's plus a beam offset).
    beam = th + offset if offset else th
    ac = a * ops.cos(beam)
    zeta3 = a * ops.sin(beam)
    zeta4 = ac * w
    lf = -zeta3 * w * w - zeta4 / tau
    lg = ac * K / tau
    # Upper wall, h = z_max - z, d at its worst (0), friction at +F where the ball may leave it.
    h_u = z_max - z
    h1_u = -dz
    psi2_u = -zeta3 + c1 * h1_u + c0 * h_u - F_u
    psi3_u = -zeta4 - c1 * zeta3 + c0 * h1_u - c1F_u + l3 * psi2_u
    h2_u = -zeta3 - F_u  # worst-case h''
    dpsi2_u = -zeta4 + c1 * h2_u + c0 * h1_u
    b_u = -lf - c1 * zeta4 + c0 * h2_u + l3 * dpsi2_u + l4 * psi3_u
    # Lower wall, h = z_max + z, d at its worst (D), friction at -F where the ball may leave it.
    h_l = z_max + z
    h1_l = dz
    psi2_l = zeta3 + c1 * h1_l + c0 * h_l - D - F_l
    psi3_l = zeta4 + c1 * zeta3 + c0 * h1_l - c1D - c1F_l + l3 * psi2_l
    h2_l = zeta3 - D - F_l
    dpsi2_l = zeta4 + c1 * h2_l + c0 * h1_l
    b_l = lf + c1 * zeta4 + c0 * h2_l + l3 * dpsi2_l + l4 * psi3_l
    # Servo rate |w| <= W: d/dt (W - s w) + k (W - s w) >= 0 with w' = (K u - w) / tau.
    wt = w / tau
    rate_u = wt + rate_gain * (rate_max - w)
    rate_l = -wt + rate_gain * (rate_max + w)
    # Servo angle |theta| <= theta_max (agents.common.angle_barrier_terms).
    ang_u, ang_l = angle_barrier_terms(th, w, tau, m_sum, m_prod, theta_max)
    return (
        h_u, h1_u + l1 * h_u, psi2_u, psi3_u, -lg, b_u,
        h_l, h1_l + l1 * h_l, psi2_l, psi3_l, lg, b_l,
        -k_tau, rate_u, k_tau, rate_l,
        -k_tau, ang_u, k_tau, ang_l,
    )  # fmt: skip


def _group_interval(rows, lo, hi, feasible, active, ops):
    """Narrow ``[lo, hi]`` by one group of two rows ``((a1, b1), (a2, b2))`` (``a u + b >= 0``).

    Returns the group's own interval ``(glo, ghi)`` and ``feasible`` with a zero-gain row that
    cannot be met (``a == 0``, ``b < 0``) of an ``active`` state cleared.
    """
    glo, ghi = lo, hi
    for a, b in rows:
        pos = a > 0.0
        neg = a < 0.0
        v = -b / ops.where(pos | neg, a, 1.0)  # (a zero gain bounds nothing)
        glo = ops.where(pos & (v > glo), v, glo)
        ghi = ops.where(neg & (v < ghi), v, ghi)
        feasible = feasible & ops.logical_not(active & ops.logical_not(pos | neg) & (b < 0.0))
    return glo, ghi, feasible


def safe_interval(t, u_max: float, ops):
    """The voltages ``[lo, hi]`` meeting the rows of :func:`barrier_terms` (``t``) within
    ``|u| <= u_max``, and whether all could be met; elementwise (floats or arrays).

    The groups are taken in priority order: position walls, servo rate, servo angle. A group that
    cannot be met inside the interval left by the earlier ones is met as nearly as that interval
    allows (its nearer end; the midpoint of its own bounds, clipped, when it conflicts within
    itself), and the later groups are dropped.
    """
    zero = 0.0 * t[4]  # (0.0, or zeros of the batch's shape: the input gain is finite)
    lo = zero - u_max
    hi = zero + u_max
    feasible = zero == 0.0  # True, in the batch's shape
    active = feasible  # states whose earlier groups were all met
    groups = (
        ((t[4], t[5]), (t[10], t[11])),
        ((t[12], t[13]), (t[14], t[15])),
        ((t[16], t[17]), (t[18], t[19])),
    )
    for rows in groups:
        glo, ghi, feasible = _group_interval(rows, lo, hi, feasible, active, ops)
        met = glo <= ghi
        bad = active & ops.logical_not(met)
        feasible = feasible & ops.logical_not(bad)
        mid = 0.5 * (glo + ghi)
        mid = ops.where(lo > mid, lo, mid)
        mid = ops.where(hi < mid, hi, mid)
        over = bad & (glo > hi)
        under = bad & ops.logical_not(over) & (ghi < lo)
        split = bad & ops.logical_not(over) & ops.logical_not(under)
        take = active & met
        lo, hi = (
            ops.where(take, glo, ops.where(over, hi, ops.where(split, mid, lo))),
            ops.where(take, ghi, ops.where(under, lo, ops.where(split, mid, hi))),
        )
        active = active & met
    return lo, hi, feasible


def clip_to(u_nom, lo, hi, ops):
    """``u_nom`` moved into ``[lo, hi]`` (the minimal change), elementwise."""
    u = ops.where(lo > u_nom, lo, u_nom)
    return ops.where(hi < u, hi, u)


def position_cascade(x: NDArray, p, cfg) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The cascade of both walls at ``x`` (shape (..., 4)): ``h, psi1, psi2, psi3`` (each shape
    (..., 2), for ``s = +1, -1``) and the constraint rows ``(A_u, B)`` stacked as shape
    (..., 2, 2), meaning ``A_u u + B >= 0``."""
    x = np.asarray(x, dtype=float)
    t = barrier_terms(Constants.build(p, cfg, 1.0), x[..., 0], x[..., 1], x[..., 2], x[..., 3], ARRAY)
    h, p1, p2, p3, a, b = (np.stack(np.broadcast_arrays(t[i], t[i + 6]), axis=-1) for i in range(6))
    return h, p1, p2, p3, np.stack([a, b], axis=-1)


def row_margins(k: Constants, x: NDArray, S: NDArray) -> NDArray:
    """Margins ``m`` such that ``A_u(x') u + B(x') >= A_u(x) u + B(x) - m`` for every ``x'`` in
    ``x + E(S)`` and ``|u| <= u_max``: shape (n, 6), for the rows upper wall, lower wall, servo
    rate (``s = +1, -1``), servo angle (``s = +1, -1``) of :func:`barrier_terms`.

    ``x`` has shape (n, 4), ``S`` (n, 4, 4) (the ellipsoid ``{d : d' S^-1 d <= 1}``). The wall
    rows are affine in ``z`` and ``dz`` and smooth in ``theta, dtheta``: ``B = -/+ (G(theta, dtheta)
    + g_v dz + g_z z) + const`` with ``G = a sin(theta)(q3 - dtheta^2) + a cos(theta) dtheta (q4 - 1/tau)``,
    ``q4 = l1 + l2 + l3 + l4``, ``q3 = l1 l2 + l3 (l1 + l2) + l4 (l1 + l2 + l3)``,
    ``g_v = l3 l1 l2 + l4 (l1 l2 + l3 (l1 + l2))``, ``g_z = l1 l2 l3 l4``. The margin is the exact
    support of the linear part, ``sqrt(g' S g)``, plus the second-order remainder of ``G`` over the
    box that holds the ellipsoid (half-widths ``sigma_i = sqrt(S_ii)``), plus
    ``u_max a K / tau sigma_theta`` for the input gain ``a K cos(theta) / tau``. The servo rows are
    affine in the state: their margin is the support alone.
    """
    x = np.asarray(x, dtype=float)
    S = np.asarray(S, dtype=float)
    rows = row_margins_components(
        k, [x[:, i] for i in range(4)], [[S[:, i, j] for j in range(4)] for i in range(4)], ARRAY
    )
    return np.stack(np.broadcast_arrays(*rows), axis=-1)


def row_margins_components(k: Constants, x, S, ops) -> list:
    """:func:`row_margins` on components: ``x`` 4 components, ``S`` 4x4 nested components, each
    a float (one state, ``ops`` = :data:`SCALAR`) or an array (:data:`ARRAY`); returns the 6
    margins as components."""
    (_, l1, c1, c0, l3, l4, _, _, a, K, tau, k_tau, _, rate_gain, _, m_sum, m_prod, u_max, _, _, offset, _) = k  # fmt: skip
    q4 = c1 + l3 + l4
    q3 = c0 + l3 * c1 + l4 * (c1 + l3)
    g_v = l3 * c0 + l4 * (c0 + l3 * c1)
    g_z = l3 * l4 * c0
    th, w = x[2], x[3]
    beam = th + offset if offset else th  # (the wall rows see the beam's angle)
    sn, cs = ops.sin(beam), ops.cos(beam)
    q = q4 - 1.0 / tau
    g = (g_z, g_v, a * cs * (q3 - w * w) - a * sn * w * q, -2.0 * a * sn * w + a * cs * q)
    s_t = ops.sqrt(ops.maximum(S[2][2], 0.0))
    s_w = ops.sqrt(ops.maximum(S[3][3], 0.0))
    w_b = abs(w) + s_w
    rem = (
        0.5
        * a
        * (
            (q3 + w_b * w_b + w_b * abs(q)) * s_t * s_t
            + 2.0 * (2.0 * w_b + abs(q)) * s_t * s_w
            + 2.0 * s_w * s_w
        )
    )
    gSg = 0.0
    for i in range(4):
        Si = S[i]
        gSg = gSg + g[i] * (Si[0] * g[0] + Si[1] * g[1] + Si[2] * g[2] + Si[3] * g[3])
    wall = ops.sqrt(ops.maximum(gSg, 0.0)) + rem + u_max * a * K / tau * s_t
    rate = abs(1.0 / tau - rate_gain) * s_w
    ga2, ga3 = -m_prod, 1.0 / tau - m_sum  # the angle rows' gradient (0, 0, ga2, ga3)
    angle = ops.sqrt(ops.maximum(ga2 * ga2 * S[2][2] + 2.0 * ga2 * ga3 * S[2][3] + ga3 * ga3 * S[3][3], 0.0))
    return [wall, wall, rate, rate, angle, angle]


def start_set_margin(k: Constants, x0, speed: float, rate: float) -> float:
    """How far the true start ``x0 = (z, dz, theta, dtheta)`` is inside the documented start set
    of the filter with the estimation bound (``>= 0``: inside).

    The set: ``h, psi_1, psi_2, psi_3 >= 0`` on both walls, ``|dtheta| <= W``, a non-negative
    angle cascade (``h_th' + m h_th >= 0`` with ``m = m1 m2 / (m1 + m2)``, both sides), and
    ``(dz / speed)^2 + (dtheta / rate)^2 <= 1`` (the speeds the filter's first estimate, which has
    zero rates, may miss). Returns the smallest of these values (the last as
    ``1 - (dz / speed)^2 - (dtheta / rate)^2``).
    """
    z, dz, th, w = (float(v) for v in x0)
    t = barrier_terms(k, z, dz, th, w, SCALAR)
    values = [t[i] for i in (0, 1, 2, 3, 6, 7, 8, 9)]  # h, psi1, psi2, psi3 of both walls
    values.append(k.rate_max - abs(w))
    m = k.m_prod / k.m_sum
    values += [m * (k.theta_max - s * th) - s * w for s in (1.0, -1.0)]
    values.append(1.0 - (dz / speed) ** 2 - (w / rate) ** 2)
    return min(values)
