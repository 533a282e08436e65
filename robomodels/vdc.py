"""Virtual decomposition control (VDC) algebra for a planar open chain of n revolute joints.

Humaloja, Koivumaeki, Paunonen & Mattila, "Decentralized observer design for
virtual decomposition control" (equation numbers below are the paper's), with
the VDC of W.-H. Zhu (Virtual Decomposition Control, Springer 2010) that the
paper summarises in sections 2-3.

Planar specialisation
---------------------
The paper writes everything in R^6. In the vertical plane only three
components are non-zero, so velocity and force/moment vectors are

    ^A V = [v_x, v_y, omega]^T        ^A F = [f_x, f_y, m]^T

(linear components in the x-y axes of frame {A}, angular/moment component
about the z axis, which is every joint axis), and z_tau = [0, 0, 1]^T in (8)
and (14). Every matrix is 3x3; (5a)-(5c) hold with "I_6x6" read as I_3x3.

Frames (Fig. 1 of the paper, Zhu section 3): {B_0} is the fixed base at joint
1 with x horizontal and y vertically up. {B_i} sits at joint i with its x axis
along link i; {T_i} sits at the distal end of link i (distance l_i along x)
with the orientation of {B_i}. Joint i+1 rotates {B_{i+1}} relative to {T_i}
by q_{i+1} about the common origin. So q_1 is measured from the horizontal and
q_i (i >= 2) relative to link i-1; the absolute orientation of link i is
theta_i = q_1 + ... + q_i (the paper's cos(q_i) gravity is written for link 1).

Modelling decisions (the paper is silent or the OCR is garbled)
---------------------------------------------------------------
* ^A U_B (3): not written out in the paper (it refers to Zhu sect. 2.5.3).
  For a frame {B} with origin r = (r_x, r_y) in {A} and rotated by phi we use
  ^A U_B = [[R, 0], [[-r_y, r_x] R, 1]] (R the 2x2 rotation), derived from
  ^A f = R ^B f, ^A m = ^B m + r x (R ^B f); then ^B V = ^A U_B^T ^A V is the
  rigid-body velocity transformation and power is frame invariant.
* (47): link i is a point mass m_i at the distal end (centre of mass at
  x = l_i in {B_i}) *plus* a rotational inertia I_i about that centre of mass,
  exactly as (47) is written: M_B[2, 2] = I_i + m_i l_i^2. For the paper's
  numbers (m = l = I = 1) this is 2, so the inertia about the joint is
  I + m l^2 = 2, although the text calls the links point masses (that would
  be I_i = 0). We keep (47) as printed.
* C_B(omega) of (47) is omega times a constant skew matrix, so (5a), (5b)
  hold exactly and (5c) holds with the tight constant M_c = m sqrt(1 + l^2)
  (the spectral norm of that matrix); it is the Newton-Euler velocity term
  of the planar rigid body in its own moving frame.
* Gravity: the paper's G_B = [0, 0, m g l cos(q_i)] keeps only the moment and
  uses the relative angle. We use the physically consistent gravity wrench of
  link i from its absolute orientation theta_i (world y up, g downwards):
  G_Bi = m_i g [sin theta_i, cos theta_i, l_i cos theta_i]^T (the negative of
  the gravity force R^T [0, -m g] and its moment about the origin of {B_i}).
  Its moment component equals the paper's for link 1.
* The force across joint i+1: ^{T_i}F = ^{T_i}U_{B_{i+1}} ^{B_{i+1}}F (both
  frames share the origin), the same rule as (13) and (38c); with (12) this
  gives ^{B_i}F = ^{B_i}F* + ^{B_i}U_{B_{i+1}} ^{B_{i+1}}F, ^{T_n}F = 0.
* Friction (15): f_c,i(qdot) = Fc_i tanh(qdot / dq_c,i); the paper's tanh(qdot)
  is Fc = 1 N.m, dq_c = 1 rad/s. Its Lipschitz constant is m_c = Fc / dq_c.
* Units: the paper's L_i = ell_i + 1/I_m,i (25) and s_i = e' + ell_i e mix a
  stiffness (ell in (25b)) with a rate (ell in s_i); this is consistent when
  the "1" in (26) is a unit damping of 1 N.m.s/rad. We evaluate
  L_i = ell_i + 1/I_m,i with SI numbers, as the paper does. Likewise the
  scalar gains L_B, K_B (Assumption 6.2: L_B I, K_B I) act in kg/s on the
  linear and in N.m.s/rad on the angular component, and ||^B V|| in (5c),
  (23), (44) adds m/s and rad/s (lengths in m).
* (17), (29)-(33), (38) are implemented as printed (modulo OCR, see the
  functions); which estimate stands in for which unmeasured signal is said
  where it happens (:func:`control`).

Everything here is plain numpy on small arrays: per-link vectors are arrays
of shape (n, 3), per-link matrices (n, 3, 3). It runs inside the FMUs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z_TAU = np.array([0.0, 0.0, 1.0])  # z_tau of (8), (14): the joint axis component

# ------------------------------------------------------------------ frames (3)


def rotation(phi: float) -> np.ndarray:
    """2x2 rotation matrix of angle phi."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s], [s, c]])


def transform(r_x: float, r_y: float, phi: float) -> np.ndarray:
    """^A U_B of (3) for {B} at (r_x, r_y) in {A}, rotated by phi: ^A F = U ^B F, ^B V = U^T ^A V."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0],
                     [s, c, 0.0],
                     [r_x * s - r_y * c, r_x * c + r_y * s, 1.0]])


def link_transform(l: float) -> np.ndarray:
    """^{B_i}U_{T_i}: {T_i} at distance l_i along the x axis of {B_i}, same orientation."""
    return transform(l, 0.0, 0.0)


def joint_transform(q: float) -> np.ndarray:
    """^{T_{i-1}}U_{B_i}: joint i rotates {B_i} by q_i about the origin of {T_{i-1}}."""
    return transform(0.0, 0.0, q)


def chain_transforms(l: np.ndarray, q: np.ndarray) -> np.ndarray:
    """^{B_{i-1}}U_{B_i} = ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i} for i = 1..n, shape (n, 3, 3).

    {B_0} coincides with {T_0} at joint 1 (l_0 = 0), so ^{B_0}U_{B_1} is a pure rotation by q_1.
    """
    n = len(q)
    c, s = np.cos(q), np.sin(q)
    l_prev = np.concatenate(([0.0], l[:-1]))
    U = np.zeros((n, 3, 3))
    U[:, 0, 0] = c
    U[:, 0, 1] = -s
    U[:, 1, 0] = s
    U[:, 1, 1] = c
    U[:, 2, 0] = l_prev * s
    U[:, 2, 1] = l_prev * c
    U[:, 2, 2] = 1.0
    return U


def chain_transforms_dq(l: np.ndarray, q: np.ndarray) -> np.ndarray:
    """d/dq_i ^{B_{i-1}}U_{B_i}(q_i), shape (n, 3, 3)."""
    n = len(q)
    c, s = np.cos(q), np.sin(q)
    l_prev = np.concatenate(([0.0], l[:-1]))
    dU = np.zeros((n, 3, 3))
    dU[:, 0, 0] = -s
    dU[:, 0, 1] = -c
    dU[:, 1, 0] = c
    dU[:, 1, 1] = -s
    dU[:, 2, 0] = l_prev * c
    dU[:, 2, 1] = -l_prev * s
    return dU


# ------------------------------------------------------------- one link (47)


def mass_matrix(m: float, l: float, I: float) -> np.ndarray:
    """M_B of (47): point mass m at x = l in {B} plus rotational inertia I about it."""
    return np.array([[m, 0.0, 0.0], [0.0, m, m * l], [0.0, m * l, I + m * l * l]])


def coriolis_factor(m: float, l: float) -> np.ndarray:
    """The constant skew matrix S of (47) with C_B(omega) = omega S."""
    return np.array([[0.0, -m, -m * l], [m, 0.0, 0.0], [m * l, 0.0, 0.0]])


def coriolis_matrix(m: float, l: float, omega: float) -> np.ndarray:
    """C_B(omega) of (47); skew-symmetric (5a), linear in omega (5b)."""
    return omega * coriolis_factor(m, l)


def coriolis_bound(m, l):
    """M_c of (5c): ||C_B(omega)|| <= M_c |omega|, tight: M_c = ||S||_2 = m sqrt(1 + l^2)."""
    return np.asarray(m) * np.sqrt(1.0 + np.asarray(l) ** 2)


def gravity_vector(m: float, l: float, g: float, theta: float) -> np.ndarray:
    """G_B of link i at absolute orientation theta_i (physically consistent; see module docstring)."""
    return m * g * np.array([math.sin(theta), math.cos(theta), l * math.cos(theta)])


# ------------------------------------------------------------------ the chain


@dataclass(frozen=True)
class Chain:
    """The robot model: link and joint parameters, and the per-link constant matrices."""

    l: np.ndarray      # m, link lengths
    m: np.ndarray      # kg, link masses (at the distal ends)
    I: np.ndarray      # kg.m2, rotational inertia of link i about its centre of mass
    I_m: np.ndarray    # kg.m2, joint (actuator) inertia I_m,i of (15)
    Fc: np.ndarray     # N.m, friction level: f_c,i(qdot) = Fc_i tanh(qdot / dq_c,i)
    dq_c: np.ndarray   # rad/s, friction velocity scale
    g: float           # m/s2
    M: np.ndarray      # (n, 3, 3) M_B,i (47)
    M_inv: np.ndarray  # (n, 3, 3)
    S: np.ndarray      # (n, 3, 3) C_B,i(omega) = omega S_i

    @property
    def n(self) -> int:
        return len(self.l)

    @property
    def M_c(self) -> np.ndarray:
        return coriolis_bound(self.m, self.l)

    @property
    def m_c(self) -> np.ndarray:
        """Lipschitz constant of the friction model f_c,i."""
        return self.Fc / self.dq_c


def make_chain(l, m, I, I_m, Fc=1.0, dq_c=1.0, g=9.81) -> Chain:
    """A :class:`Chain`; raises ValueError naming a parameter that the model cannot use."""
    l, m, I, I_m = (np.array(x, dtype=float, ndmin=1) for x in (l, m, I, I_m))
    n = len(l)
    Fc, dq_c = (np.broadcast_to(np.array(x, dtype=float), (n,)).copy() for x in (Fc, dq_c))
    for name, values, strict in (("l", l, True), ("m", m, True), ("I", I, False),
                                 ("I_m", I_m, True), ("Fc", Fc, False), ("dq_c", dq_c, True)):
        if len(values) != n:
            raise ValueError(f"{name}: expected {n} values, got {len(values)}")
        for i, v in enumerate(values):
            if not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ValueError(f"{name}[{i + 1}] = {v}: must be {'> 0' if strict else '>= 0'}")
    if not (math.isfinite(g) and g >= 0):
        raise ValueError(f"g = {g}: must be >= 0")
    M = np.array([mass_matrix(m[i], l[i], I[i]) for i in range(n)])
    S = np.array([coriolis_factor(m[i], l[i]) for i in range(n)])
    return Chain(l, m, I, I_m, Fc, dq_c, float(g), M, np.linalg.inv(M), S)


def absolute_angles(q: np.ndarray) -> np.ndarray:
    """theta_i = q_1 + ... + q_i: orientation of link i from the horizontal."""
    return np.cumsum(q)


def gravity_vectors(chain: Chain, q: np.ndarray) -> np.ndarray:
    """G_B,i for all links, shape (n, 3)."""
    theta = np.cumsum(q)
    c = np.cos(theta)
    G = np.empty((len(q), 3))
    mg = chain.m * chain.g
    G[:, 0] = mg * np.sin(theta)
    G[:, 1] = mg * c
    G[:, 2] = mg * chain.l * c
    return G


def coriolis_times(chain: Chain, omega: np.ndarray, V: np.ndarray) -> np.ndarray:
    """C_B,i(omega_i) V_i for all links, shape (n, 3): (47) written out."""
    m, ml = chain.m, chain.m * chain.l
    out = np.empty_like(V)
    out[:, 0] = -omega * (m * V[:, 1] + ml * V[:, 2])
    out[:, 1] = omega * m * V[:, 0]
    out[:, 2] = omega * ml * V[:, 0]
    return out


def friction(chain: Chain, dq: np.ndarray) -> np.ndarray:
    """f_c,i(qdot_i) of (15)."""
    return chain.Fc * np.tanh(dq / chain.dq_c)


# ------------------------------------------------- recursions (8), (12), (30)-(33)


def outward(U: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """Velocities propagated outward: (8) for joint rates qdot, (30) for required rates qdot_r.

    ^{B_i}V = z_tau w_i + ^{B_{i-1}}U_{B_i}^T ^{B_{i-1}}V with ^{B_0}V = 0; (9)/(31) give
    ^{T_i}V = ^{B_i}U_{T_i}^T ^{B_i}V, which is what ^{B_{i-1}}U_{B_i} = ^{B_{i-1}}U_{T_{i-1}}
    ^{T_{i-1}}U_{B_i} folds in, so (10)/(37) are the same recursion. Returns (n, 3).
    """
    V = np.empty((len(rates), 3))
    prev = np.zeros(3)
    for i in range(len(rates)):
        prev = U[i].T @ prev
        prev[2] += rates[i]
        V[i] = prev
    return V


def outward_with_rate(U: np.ndarray, dU: np.ndarray, rates: np.ndarray, rates_dot: np.ndarray,
                      joint_rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, dV/dt) of the outward recursion (8)/(30) and its time derivative.

    d/dt ^{B_i}V = z_tau w_i' + U_i^T d/dt ^{B_{i-1}}V + (dU_i/dq_i)^T qdot_i ^{B_{i-1}}V,
    where ``joint_rates`` is the qdot_i that moves the transform ^{B_{i-1}}U_{B_i}(q_i).
    """
    n = len(rates)
    V, A = np.empty((n, 3)), np.empty((n, 3))
    v, a = np.zeros(3), np.zeros(3)
    for i in range(n):
        a = U[i].T @ a + joint_rates[i] * (dU[i].T @ v)
        v = U[i].T @ v
        v[2] += rates[i]
        a[2] += rates_dot[i]
        V[i], A[i] = v, a
    return V, A


def backward(U: np.ndarray, F_star: np.ndarray) -> np.ndarray:
    """Forces propagated backward: (12)-(13) for net forces F*, (33), (38c) for required ones.

    ^{B_i}F = ^{B_i}F* + ^{B_i}U_{T_i} ^{T_i}F with ^{T_i}F = ^{T_i}U_{B_{i+1}} ^{B_{i+1}}F,
    i.e. ^{B_i}F = ^{B_i}F* + ^{B_i}U_{B_{i+1}} ^{B_{i+1}}F, and ^{T_n}F = 0. Returns (n, 3);
    ^{B_0}F = ^{B_0}U_{B_1} ^{B_1}F (13) is U[0] @ F[0].
    """
    n = len(F_star)
    F = np.empty((n, 3))
    nxt = np.zeros(3)
    for i in range(n - 1, -1, -1):
        nxt = F_star[i] + (U[i + 1] @ nxt if i + 1 < n else 0.0)
        F[i] = nxt
    return F


def joint_torques(F: np.ndarray) -> np.ndarray:
    """tau_a,i = z_tau^T ^{B_i}F (14), (38a)."""
    return F[:, 2].copy()


def net_forces(chain: Chain, V: np.ndarray, dV: np.ndarray, G: np.ndarray) -> np.ndarray:
    """^{B_i}F* = M_B dV/dt + C_B(omega) V + G_B (11), for all links, shape (n, 3)."""
    return np.einsum("iab,ib->ia", chain.M, dV) + coriolis_times(chain, V[:, 2], V) + G


def link_jacobians(U: np.ndarray) -> np.ndarray:
    """J with ^{B_i}V = J_i qdot, shape (n, 3, n): the outward recursion (8) for unit joint rates."""
    n = len(U)
    J = np.zeros((n, 3, n))
    prev = np.zeros((3, n))
    for i in range(n):
        prev = U[i].T @ prev
        prev[2, i] += 1.0
        J[i] = prev
    return J


# --------------------------------------------------------------- the plant


@dataclass
class LinkState:
    """Link-level quantities at one instant (plant side)."""

    U: np.ndarray       # (n, 3, 3) ^{B_{i-1}}U_{B_i}
    J: np.ndarray       # (n, 3, n) link Jacobians
    V: np.ndarray       # (n, 3) ^{B_i}V
    A0: np.ndarray      # (n, 3) d/dt ^{B_i}V at qddot = 0
    G: np.ndarray       # (n, 3) G_B,i
    MJ: np.ndarray      # (n, 3, n) M_B,i J_i
    b: np.ndarray       # (n, 3) M_B A0 + C_B(omega) V + G_B: net force at qddot = 0


def link_state(chain: Chain, q: np.ndarray, dq: np.ndarray) -> LinkState:
    U = chain_transforms(chain.l, q)
    dU = chain_transforms_dq(chain.l, q)
    J = link_jacobians(U)
    V, A0 = outward_with_rate(U, dU, dq, np.zeros_like(dq), dq)
    G = gravity_vectors(chain, q)
    MJ = chain.M @ J
    b = np.einsum("iab,ib->ia", chain.M, A0) + coriolis_times(chain, V[:, 2], V) + G
    return LinkState(U, J, V, A0, G, MJ, b)


def joint_space_model(chain: Chain, q: np.ndarray, dq: np.ndarray):
    """(M(q), c(q, qdot), g(q)) of the link-level model mapped to joint space.

    From (8), (11), (12), (14): tau_a = sum_i J_i^T F*_i (the backward recursion of the F*_i),
    F*_i = M_B,i (J_i qddot + A0_i) + C_B,i V_i + G_B,i, so
    M(q) = sum J_i^T M_B,i J_i, c = sum J_i^T (M_B,i A0_i + C_B,i V_i), g = sum J_i^T G_B,i.
    """
    s = link_state(chain, q, dq)
    Mq = np.einsum("ian,iam->nm", s.J, s.MJ)
    g = np.einsum("ian,ia->n", s.J, s.G)
    c = np.einsum("ian,ia->n", s.J, s.b) - g
    return Mq, c, g


def acceleration(chain: Chain, s: LinkState, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """qddot from (15) with (14): (M(q) + I_m) qddot = tau - f_c(qdot) - c - g."""
    Mq = np.einsum("ian,iam->nm", s.J, s.MJ)
    Mq[np.diag_indices_from(Mq)] += chain.I_m
    rhs = tau - friction(chain, dq) - np.einsum("ian,ia->n", s.J, s.b)
    return np.linalg.solve(Mq, rhs)


def sensors(chain: Chain, s: LinkState, ddq: np.ndarray):
    """Virtual sensors at one instant: (dV/dt, F*, tau_a) with F* from (11), tau_a from (12)-(14)."""
    dV = s.A0 + np.einsum("ian,n->ia", s.J, ddq)
    F_star = s.MJ @ ddq + s.b
    tau_a = joint_torques(backward(s.U, F_star))
    return dV, F_star, tau_a


# ---------------------------------------------------------------- observers


def link_observer_velocity(chain: Chain, L_B: np.ndarray, P_hat: np.ndarray, Z: np.ndarray,
                           P: np.ndarray) -> np.ndarray:
    """^{B_i}V_hat = d/dt ^{B_i}P_hat = Z_i - M_B^-1 L_B (P_hat_i - P_i), the right side of (17a)."""
    return Z - L_B[:, None] * np.einsum("iab,ib->ia", chain.M_inv, P_hat - P)


def link_observer_Z_rate(chain: Chain, F_star: np.ndarray, V_hat: np.ndarray, G: np.ndarray) -> np.ndarray:
    """dZ/dt of (17b): M_B Z' = ^{B_i}F* - C_B(omega_hat) V_hat - G_B (the link dynamics (11) copied)."""
    return np.einsum("iab,ib->ia", chain.M_inv, F_star - coriolis_times(chain, V_hat[:, 2], V_hat) - G)


def joint_observer_gain(chain: Chain, ell: np.ndarray) -> np.ndarray:
    """L_i = ell_i + I_m,i^-1, set before (26)."""
    return ell + 1.0 / chain.I_m


def joint_observer_velocity(L: np.ndarray, q_hat: np.ndarray, z: np.ndarray, q: np.ndarray) -> np.ndarray:
    """qdot_hat_i = z_i - L_i (q_hat_i - q_i) (25a)."""
    return z - L * (q_hat - q)


def joint_observer_z_rate(chain: Chain, ell: np.ndarray, q_hat: np.ndarray, dq_hat: np.ndarray,
                          q: np.ndarray, tau: np.ndarray, tau_a: np.ndarray) -> np.ndarray:
    """dz/dt of (25b): I_m z' = tau - tau_a - f_c(qdot_hat) - ell (q_hat - q)."""
    return (tau - tau_a - friction(chain, dq_hat) - ell * (q_hat - q)) / chain.I_m


# --------------------------------------------------------------- controller


@dataclass
class ControlOutput:
    tau: np.ndarray     # (38b)
    dq_r: np.ndarray    # (29)
    ddq_r: np.ndarray
    V_r: np.ndarray     # (30), (n, 3)
    dV_r: np.ndarray    # d/dt of (30), (n, 3)
    F_r: np.ndarray     # (33), (n, 3)
    tau_a_r: np.ndarray  # (38a)


def control(chain: Chain, lam: np.ndarray, K_B: np.ndarray, k: np.ndarray, q: np.ndarray,
            q_hat: np.ndarray, dq_hat: np.ndarray, V_hat: np.ndarray, q_d: np.ndarray,
            dq_d: np.ndarray, ddq_d: np.ndarray) -> ControlOutput:
    """The control law (29)-(33), (37)-(38) from measured q and the observers' estimates.

    Signals used in place of the unmeasured ones:
    * (29) qdot_r = qdot_d + lambda (q_d - q_hat) uses the observed q_hat (as the paper
      redefines it), so qddot_r = qddot_d + lambda (qdot_d - qdot_hat) is exact: qdot_hat is
      the time derivative of the observer state q_hat (25a).
    * (30) uses the measured joint angles q in ^{B_{i-1}}U_{B_i}(q_i) (as the kinematics (8)
      that the VPF cancellation of Lemma 5.2 relies on). Its time derivative needs the
      unmeasured qdot_i; the joint observer's qdot_hat_i stands in for it:
      d/dt ^{B_i}V_r = z_tau qddot_ir + U_i^T d/dt ^{B_{i-1}}V_r + (dU_i/dq_i)^T qdot_hat_i ^{B_{i-1}}V_r.
    * (32): C_B(omega_hat) and K_B (V_r - V_hat) use the link observer's V_hat (17),
      as the paper says; G_B uses the measured q.
    * (38b): k (qdot_r - qdot_hat) uses the joint observer's qdot_hat.
    """
    dq_r = dq_d + lam * (q_d - q_hat)                     # (29)
    ddq_r = ddq_d + lam * (dq_d - dq_hat)
    U = chain_transforms(chain.l, q)
    dU = chain_transforms_dq(chain.l, q)
    V_r, dV_r = outward_with_rate(U, dU, dq_r, ddq_r, dq_hat)   # (30), (31) and d/dt
    G = gravity_vectors(chain, q)
    F_r_star = (np.einsum("iab,ib->ia", chain.M, dV_r) + coriolis_times(chain, V_hat[:, 2], V_r)
                + G + K_B[:, None] * (V_r - V_hat))           # (32)
    F_r = backward(U, F_r_star)                            # (33)
    tau_a_r = joint_torques(F_r)                           # (38a)
    tau = chain.I_m * ddq_r + friction(chain, dq_r) + tau_a_r + k * (dq_r - dq_hat)   # (38b)
    return ControlOutput(tau, dq_r, ddq_r, V_r, dV_r, F_r, tau_a_r)


# ------------------------------------------------------------ gain conditions


def velocity_limit(L_B, K_B, M_c):
    """The largest ||^{B_i}V|| for which (44) holds: (sqrt(1 + 2 L_B - K_B) - 1) / M_c.

    (44) L_B > M_c |V| (1 + M_c |V| / 2) + K_B / 2 is a quadratic in x = M_c |V|; nan when
    no velocity satisfies it (2 L_B <= K_B).
    """
    L_B, K_B, M_c = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (L_B, K_B, M_c)))
    root = 1.0 + 2.0 * L_B - K_B
    with np.errstate(invalid="ignore"):
        limit = (np.sqrt(root) - 1.0) / M_c
    return np.where(2.0 * L_B > K_B, limit, np.nan)


def observer_condition_violations(chain: Chain, L_B, ell, V_bound) -> list[str]:
    """The observers' own conditions: (24) L_B > M_c M_v and (28) L > m_c^2 / (2 I_m)."""
    problems = []
    L = joint_observer_gain(chain, np.asarray(ell))
    for i in range(chain.n):
        bound = chain.M_c[i] * V_bound[i]
        if not L_B[i] > bound:
            problems.append(f"link observer (24), link {i + 1}: L_B[{i + 1}] = {L_B[i]:g} <= "
                            f"M_c M_v = {bound:.6g} (M_c = {chain.M_c[i]:.6g}, "
                            f"V_bound[{i + 1}] = {V_bound[i]:g})")
        need = chain.m_c[i] ** 2 / (2.0 * chain.I_m[i])
        if not L[i] > need:
            problems.append(f"joint observer (28), joint {i + 1}: L = ell[{i + 1}] + 1/I_m[{i + 1}] = "
                            f"{L[i]:g} <= m_c^2 / (2 I_m) = {need:.6g}")
    return problems


def gain_condition_violations(chain: Chain, L_B, K_B, ell, k, lam, V_bound) -> list[str]:
    """Lemma 5.1, Lemma 5.2 and the lambda condition of Theorem 6.3, for velocity bounds M_v,i.

    Lemma 5.1 (Assumption 6.2): K_B > 1 and L_B > M_c M_v (1 + M_c M_v / 2) + K_B / 2.
    Lemma 5.2: 2 I_m L > max{2, m_c^2 + k} with L = ell + 1/I_m, ell > 0.
    Theorem 6.3: 4 lambda_i > 1/alpha_M, alpha_M = max_i {max eig M_B,i, I_m,i + 1/ell_i}.
    Returns one message per violated condition (empty when all hold).
    """
    L_B, K_B, ell, k, lam, V_bound = (np.asarray(x, dtype=float) for x in (L_B, K_B, ell, k, lam, V_bound))
    problems = []
    M_c, m_c = chain.M_c, chain.m_c
    L = joint_observer_gain(chain, ell)
    for i in range(chain.n):
        j = i + 1
        if not K_B[i] > 1.0:
            problems.append(f"Lemma 5.1, link {j}: K_B[{j}] = {K_B[i]:g} must be > 1 (K_B > I)")
        x = M_c[i] * V_bound[i]
        need = x * (1.0 + 0.5 * x) + 0.5 * K_B[i]
        if not L_B[i] > need:
            problems.append(
                f"Lemma 5.1, link {j}: L_B[{j}] = {L_B[i]:g} <= M_c M_v (1 + M_c M_v / 2) + K_B / 2 "
                f"= {need:.6g} (M_c = {M_c[i]:.6g}, V_bound[{j}] = {V_bound[i]:g}; the gains allow "
                f"||V|| < {float(velocity_limit(L_B[i], K_B[i], M_c[i])):.6g})")
        need = max(2.0, m_c[i] ** 2 + k[i])
        if not 2.0 * chain.I_m[i] * L[i] > need:
            problems.append(f"Lemma 5.2, joint {j}: 2 I_m L = {2.0 * chain.I_m[i] * L[i]:.6g} <= "
                            f"max(2, m_c^2 + k[{j}]) = {need:.6g} (L = ell + 1/I_m = {L[i]:.6g})")
    alpha_M = max(max(float(np.linalg.eigvalsh(chain.M[i]).max()), chain.I_m[i] + 1.0 / ell[i])
                  for i in range(chain.n))
    for i in range(chain.n):
        if not 4.0 * lam[i] > 1.0 / alpha_M:
            problems.append(f"Theorem 6.3, joint {i + 1}: 4 lambda[{i + 1}] = {4 * lam[i]:g} <= "
                            f"1/alpha_M = {1 / alpha_M:.6g}")
    return problems


# ------------------------------------------------------------- Lyapunov (42)


def lyapunov(chain: Chain, ell, V_r, V, V_hat, dq_r, dq, dq_hat, q_hat, q) -> np.ndarray:
    """v of (42) = sum_i (v_B,i + v_a,i), (35) with (19), (34), and (39).

    Works on time series: V_r, V, V_hat of shape (T, n, 3), joint signals (T, n); returns (T,).
    s_i = (qdot_hat_i - qdot_i) + ell_i (q_hat_i - q_i) as defined in section 4.2 (the OCR of
    (39) reads "(q_hat + qdot)"; the definition before (27) is the one the proof uses).
    """
    ell = np.asarray(ell, dtype=float)
    e_r, e_o = V_r - V, V_hat - V
    v_link = 0.5 * (np.einsum("tia,iab,tib->t", e_r, chain.M, e_r)
                    + np.einsum("tia,iab,tib->t", e_o, chain.M, e_o))
    e_q, e_dq = q_hat - q, dq_hat - dq
    s = e_dq + ell * e_q
    v_joint = (0.5 * chain.I_m * (dq_r - dq) ** 2 + 0.5 * chain.I_m * e_dq ** 2
               + 0.5 * ell * e_q ** 2 + 0.5 * chain.I_m * s ** 2)
    return v_link + v_joint.sum(axis=-1)


# ---------------------------------------------------------- FMU parameter glue

MODEL_PARAMETERS = (
    # name, default, unit, description
    ("l", 1.0, "m", "Robot model: link length l_i (centre of mass at the distal end, (47))"),
    ("m", 1.0, "kg", "Robot model: link mass m_i, a point mass at the distal end (47)"),
    ("I", 1.0, "kg.m2", "Robot model: rotational inertia I_i of link i about its centre of mass "
                        "(M_B[3,3] = I_i + m_i l_i^2, (47))"),
    ("I_m", 0.1, "kg.m2", "Robot model: joint (actuator) inertia I_m,i of (15)"),
    ("Fc", 1.0, "N.m", "Robot model: friction level, f_c,i = Fc_i tanh(qdot_i / dq_c,i) (15)"),
    ("dq_c", 1.0, "rad/s", "Robot model: friction velocity scale dq_c,i of f_c,i"),
)


def declare_model_parameters(fmu, n: int) -> None:
    """Declare the robot-model parameters (vectors of n) and g on an FMU (robomodels.fmi)."""
    for name, default, unit, description in MODEL_PARAMETERS:
        fmu.parameter(name, default, unit, description, size=n)
    fmu.parameter("g", 9.81, "m/s2", "Robot model: gravity acceleration (vertical plane, y up)")


def chain_of(fmu) -> Chain:
    """The robot model an FMU carries, checked (raises robomodels.fmi.ModelError)."""
    from .fmi import ModelError  # the FMU authoring layer; imported only by FMU code

    try:
        return make_chain(fmu.l, fmu.m, fmu.I, fmu.I_m, fmu.Fc, fmu.dq_c, fmu.g)
    except ValueError as error:
        raise ModelError(str(error)) from None


def check_gains(**gains) -> None:
    """Raise ModelError for a gain vector with an element that is not finite and > 0."""
    from .fmi import ModelError

    for name, values in gains.items():
        for i, v in enumerate(np.atleast_1d(values)):
            if not (math.isfinite(v) and v > 0):
                raise ModelError(f"{name}[{i + 1}] = {v}: must be > 0")
