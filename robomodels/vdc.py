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

It runs inside the FMUs. The public API is numpy (per-link vectors of shape (n, 3),
per-link matrices (n, 3, 3)); the kernels the FMUs call are on Python floats, one link at
a time and O(n) in the number of links (see the comment above :class:`Chain`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import accumulate

import numpy as np

from .integrate import substeps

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


def chain_transform(l_prev: float, q: float) -> np.ndarray:
    """^{B_{i-1}}U_{B_i} = ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i} = transform(l_{i-1}, 0, q_i).

    {B_0} coincides with {T_0} at joint 1 (l_0 = 0): ^{B_0}U_{B_1} is a rotation by q_1.
    """
    return transform(l_prev, 0.0, q)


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
#
# The kernels below (plant: plant_step / plant_outputs(_at); observers:
# observer_advance / observer_outputs_of; controller: control_of) run inside the FMUs several
# times per communication step. They are written on Python floats in local variables, one
# link at a time, O(n), one code path for every n; the matrices U of (3) and M_B of (47)
# appear only as their closed forms (tests/test_vdc_model.py checks those against the 3x3
# matrices above). Why floats, measured on the project's machine (CPython 3.11):
# * a float operation on local variables costs 9-11 ns; one numpy operation on a 3- or
#   4-element array 280 ns (the per-call overhead), so a link step of ~100 operations is
#   ~1 us on floats and would be ~30 us on numpy arrays;
# * complex numbers for the planar (x, y) parts: rotating a 2-vector is 94 ns as one
#   complex product against 148 ns on floats, but every component read back (.real,
#   .imag) costs 31 ns, and the symmetric articulated inertias and the (y, omega) blocks of
#   M_B do not map onto complex products, so the recursions would gain little and read
#   far from the paper; not used;
# * tuples of floats carry what one pass of a recursion hands to the next (packing and
#   unpacking a tuple costs less than indexing lists); flat lists hold states and signals.


def _joint_failure(i: int) -> ValueError:
    # The pivot D_i of the articulated-body recursion is positive exactly when M(q) + I_m is
    # positive definite (it is a pivot of an LDL^T factorisation of it); with finite states it
    # always is, so a failure means the state left the finite range (nan, inf).
    return ValueError(f"joint-space inertia matrix is not positive definite (pivot of joint {i + 1})")


class Chain:
    """The robot model of an open planar chain and its link-level algebra.

    The public methods take and return numpy arrays (per-link vectors of shape (n, 3)) for
    the tests and the study; the ``*_of`` / kernel methods that the FMUs call take and
    return lists of floats (see the comment above this class for why).
    """

    def __init__(self, l, m, I, I_m, Fc, dq_c, g):
        self.l, self.m, self.I, self.I_m, self.Fc, self.dq_c = (
            np.array(x, dtype=float) for x in (l, m, I, I_m, Fc, dq_c))
        self.g = float(g)
        n = self.n = len(self.l)
        self.M = np.array([mass_matrix(self.m[i], self.l[i], self.I[i]) for i in range(n)])
        self.M_inv = np.linalg.inv(self.M)
        self.S = np.array([coriolis_factor(self.m[i], self.l[i]) for i in range(n)])
        # per-link constants of the float kernels
        l, m, I = self.l.tolist(), self.m.tolist(), self.I.tolist()
        J = [I[i] + m[i] * l[i] ** 2 for i in range(n)]            # M_B[3, 3] of (47)
        self._l_prev = tuple([0.0] + l[:-1])                       # l_{i-1}: ^{B_{i-1}}U_{B_i}
        # (m, m l, M_B[3,3], I_m, Fc, 1/dq_c) for the link (11) and joint (15) dynamics
        self._dynamics = tuple(zip(m, [m[i] * l[i] for i in range(n)], J, self.I_m.tolist(),
                                   self.Fc.tolist(), (1.0 / self.dq_c).tolist()))
        # the same and l_i, for the plant's recursion (_articulated)
        self._plant_links = tuple(d + (li,) for d, li in zip(self._dynamics, l))
        # (m, M_B[3,3], I_m) from the tip, for the inward passes
        self._inertias_tip_first = tuple((d[0], d[2], d[3]) for d in reversed(self._dynamics))
        # the factors of a stage with no acceleration (_stage): the first stage's 'previous'
        self._at_rest = ((0.0,) * 8,) * n
        self._memo = None   # the plant's last full recursion (comment above _articulated)
        self._last_substeps = (None, None, 1)   # (step, h_max, substeps(step, h_max)): _substeps
        # M_B^-1 of (47): block diagonal x | (y, omega), the 2x2 block's determinant is m I:
        # (1/m, J/(m I), -l/I, 1/I) = (M^-1[1,1], M^-1[2,2], M^-1[2,3], M^-1[3,3])
        self._mass_inverse = tuple((1.0 / m[i], J[i] / (m[i] * I[i]), -l[i] / I[i], 1.0 / I[i])
                                   for i in range(n))

    def _substeps(self, step: float, h_max: float) -> int:
        """substeps(step, h_max), kept for the last (step, h_max): the kernels ask every
        communication step, mostly the same (measured: 0.1 us against 0.36 for the call)."""
        last = self._last_substeps
        if last[0] != step or last[1] != h_max:
            last = self._last_substeps = (step, h_max, substeps(step, h_max))
        return last[2]

    @property
    def M_c(self) -> np.ndarray:
        """M_c,i of (5c)."""
        return coriolis_bound(self.m, self.l)

    @property
    def m_c(self) -> np.ndarray:
        """Lipschitz constant m_c,i of the friction model f_c,i (section 4.2)."""
        return self.Fc / self.dq_c

    # ----------------------------------------------------------- per link
    def friction(self, dq) -> np.ndarray:
        """f_c,i(qdot_i) of (15)."""
        return self.Fc * np.tanh(np.asarray(dq) / self.dq_c)

    def gravity(self, q) -> np.ndarray:
        """G_B,i for all links, shape (n, 3) (see module docstring)."""
        return np.array(self.gravity_of(np.asarray(q, dtype=float).tolist())).reshape(self.n, 3)

    def gravity_of(self, q) -> list:
        """G_B,i = m_i g [sin theta_i, cos theta_i, l_i cos theta_i], theta_i = q_1 + ... + q_i;
        flat list (x, y, m per link)."""
        G = []
        theta = 0.0
        g = self.g
        for qi, (m, ml, _, _, _, _) in zip(q, self._dynamics):
            theta += qi
            s, c = math.sin(theta), math.cos(theta)
            G += (m * g * s, m * g * c, ml * g * c)
        return G

    def coriolis_times(self, omega, V) -> np.ndarray:
        """C_B,i(omega_i) V_i for all links, shape (n, 3): (47) written out."""
        omega, V = np.asarray(omega), np.asarray(V)
        m, ml = self.m, self.m * self.l
        return np.stack([-omega * (m * V[:, 1] + ml * V[:, 2]), omega * m * V[:, 0],
                         omega * ml * V[:, 0]], axis=1)

    def mass_times(self, x) -> np.ndarray:
        """M_B,i x_i for all links, shape (n, 3)."""
        return np.einsum("iab,ib->ia", self.M, x)

    def minv_times(self, x) -> np.ndarray:
        """M_B,i^-1 x_i for all links, shape (n, 3)."""
        return np.einsum("iab,ib->ia", self.M_inv, x)

    # ------------------------------------------------------ recursions
    def _outward(self, cs, rates, rates_dot=None, joint_rates=None, base=(0.0, 0.0, 0.0)):
        """The outward recursion (8) / (30)-(31) on floats; ``cs`` = [(cos q_i, sin q_i)].

        ^{B_i}V = z_tau w_i + ^{B_{i-1}}U_{B_i}^T ^{B_{i-1}}V with ^{B_0}V = 0, and with
        ``rates_dot`` its time derivative d/dt ^{B_i}V = z_tau w_i' + U_i^T d/dt ^{B_{i-1}}V +
        (dU_i/dq_i)^T qdot_i ^{B_{i-1}}V, where ``joint_rates`` is the qdot_i that turns
        U_i (d/dq (U^T v) = (y, -x, 0) for U^T v = (x, y, w)); the derivative starts from
        ``base`` = d/dt ^{B_0}V. Returns V (and dV/dt) as lists of 3-tuples.
        """
        vx = vy = w = 0.0
        ax, ay, aw = base
        V, A = [], []
        for i, (c, s) in enumerate(cs):
            lp = self._l_prev[i]
            x = c * vx + s * vy + lp * s * w
            y = c * vy - s * vx + lp * c * w
            if rates_dot is not None:
                r = joint_rates[i]
                ax, ay = (c * ax + s * ay + lp * s * aw + r * y,
                          c * ay - s * ax + lp * c * aw - r * x)
                aw += rates_dot[i]
                A.append((ax, ay, aw))
            vx, vy, w = x, y, w + rates[i]
            V.append((vx, vy, w))
        return V, A

    def outward(self, q, rates, rates_dot=None, joint_rates=None):
        """The outward recursion (8) (joint rates qdot) or (30)-(31) (required rates qdot_r).

        ^{B_i}V = z_tau w_i + ^{B_{i-1}}U_{B_i}^T ^{B_{i-1}}V, ^{B_0}V = 0. (9)/(31),
        ^{T_i}V = ^{B_i}U_{T_i}^T ^{B_i}V, are folded into ^{B_{i-1}}U_{B_i} =
        ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i}, so (10)/(37) are the same recursion.
        With ``rates_dot`` also returns the time derivative (see :meth:`_outward`).
        Returns V, shape (n, 3) (and dV/dt).
        """
        floats = [np.asarray(x, dtype=float).tolist() if x is not None else None
                  for x in (rates, rates_dot, joint_rates)]
        V, A = self._outward(_cos_sin(np.asarray(q, dtype=float).tolist()), *floats)
        if rates_dot is None:
            return np.array(V)
        return np.array(V), np.array(A)

    def _backward(self, cs, F_star):
        """The backward recursion (12)-(13) on floats: ^{B_i}F = ^{B_i}F* + ^{B_i}U_{B_{i+1}}
        ^{B_{i+1}}F, ^{T_n}F = 0; ``F_star`` a list of 3-tuples, returns one."""
        n = self.n
        F = [None] * n
        fx = fy = mz = 0.0
        for i in range(n - 1, -1, -1):
            sx, sy, sz = F_star[i]
            fx, fy, mz = sx + fx, sy + fy, sz + mz
            F[i] = (fx, fy, mz)
            c, s = cs[i]
            fx, fy = c * fx - s * fy, s * fx + c * fy     # ^{B_{i-1}}U_{B_i} F_i ...
            mz += self._l_prev[i] * fy                   # ... with the moment about joint i-1
        return F

    def backward(self, q, F_star) -> np.ndarray:
        """The backward recursion (12)-(13) for net forces F*, (33) for required ones.

        ^{B_i}F = ^{B_i}F* + ^{B_i}U_{T_i} ^{T_i}F with ^{T_i}F = ^{T_i}U_{B_{i+1}} ^{B_{i+1}}F,
        i.e. ^{B_i}F = ^{B_i}F* + ^{B_i}U_{B_{i+1}} ^{B_{i+1}}F, and ^{T_n}F = 0.
        Returns ^{B_i}F, shape (n, 3); ^{B_0}F = ^{B_0}U_{B_1} ^{B_1}F (13), (38c).
        """
        F_star = [tuple(f) for f in np.asarray(F_star, dtype=float).tolist()]
        return np.array(self._backward(_cos_sin(np.asarray(q, dtype=float).tolist()), F_star))

    # ------------------------------------------------- the plant's model
    #
    # The plant's recursion (_articulated's docstring) is three passes over the links: outward
    # (kinematics), inward (articulated inertias and biases), outward (accelerations); a
    # communication step evaluates it for its outputs and for each of RK4's four stages.
    # Measured per link and pass at n = 2 and 16 (CPython 3.11, this project's machine):
    # outward 0.53 us, inward 0.58, accelerations 0.16, i.e. at ~10 ns a float operation,
    # the arithmetic itself; so the step is cut where work repeats or loops can be shared:
    # * the inward pass has a part that depends on q only (IA_i, D_i, h_i / D_i, Ia_i:
    #   ``inertia``) and a part affine in the velocity terms and tau (pA_i, u_i / D_i:
    #   _bias). The outputs after a step need the outward pass at (q, qdot) only (V; the
    #   torque the controller sets next is not known yet), and the next step's first RK4
    #   stage is a full recursion at the same (q, qdot) with that torque: the outputs run
    #   _kinematics (the outward pass and ``inertia``, kept in self._memo: plant_velocities)
    #   and that stage only _bias over them, which is also plant_outputs_at (a tau at the
    #   same state). Both are the same operations as a full recursion (_stage's inward pass
    #   is _inertia and _bias written as one loop, operation for operation), so a result
    #   does not depend on whether the memo was there, i.e. on whether a host read the
    #   outputs before stepping (tests/test_vdc_model.py checks the bits). Measured: _bias
    #   0.32 us a link, a full stage 1.26.
    # * each stage's last pass (the accelerations) goes base to tip, as does the next stage's
    #   first, and link i's stage state needs only link i's acceleration: _stage runs the
    #   two as one loop, and plant_step the fourth stage's with the RK4 combination (at
    #   n = 16: 8.0 us against 9.1 for that pass and four list comprehensions).
    # Together, the outputs and a step after them: 8.4 -> 7.0 us a link (n = 2 to 16); with
    # the outputs left without _bias and the accelerations pass at the old torque (which the
    # step after them never used: the controller sets a new torque in between), 7.0 -> 6.2 us
    # a link and 2.5 us less at n = 2.
    # A pass hands the next its per-link values as one tuple per link (packing and unpacking
    # costs less than a list per quantity; so do the stages their (qddot_i, V_x,i, V_y,i) for
    # the RK4 combination, which zips 13 lists instead of 25: the outputs and a step after
    # them 17.8 -> 16.9-17.7 us at n = 2, the fit's constant 6.1-6.9 -> 5.7-6.3 us, measured
    # interleaved; qdot_i stays a list: the next stage reads it as its kq); c_i and b_i travel
    # negated (ncx, ncy, nbx, nby):
    # the same bits (negation is exact) with three float operations less a link and pass.

    def _articulated(self, q, dq, tau):
        """Joint accelerations of the link-level model by the articulated-body recursion, O(n),
        with the plant's signals.

        The plant is the links (11) with (47), coupled by (8), (12)-(14), and the joints (15).
        Eliminating link by link from the tip is Featherstone's articulated-body algorithm;
        it runs in frames {W_i} at joint i (the origin of {B_i}) with the axes of the base
        {B_0}, where carrying a quantity from joint i to joint i-1 is a shift by
        r_i = l_{i-1} (cos theta_{i-1}, sin theta_{i-1}) and no rotation (measured: 11 % cheaper
        than the same recursion in the rotating {B_i}). In {W_i} link i has the inertia
        M_W,i = M_B,i turned by theta_i: m I_2, coupling m l (-sin theta, cos theta), M_B[3,3]
        (47), and C_B,i(omega) V_i becomes the centripetal force -m l omega_i^2 (cos, sin)
        with no moment. Outward: the joint velocities v_i = v_{i-1} + omega_{i-1} z x r_i (8)
        and c_i = -omega_{i-1}^2 r_i, the velocity part of the acceleration of joint i;
        inward: the articulated inertia IA_i and bias pA_i, ^{W_i}F = IA_i a_i + pA_i for link
        i and all beyond it (a_i = (acceleration of joint i, alpha_i)):
        IA_i = M_W,i + S_{i+1} Ia_{i+1} S_{i+1}^T, pA_i = b_i + S_{i+1} pa_{i+1}
        (S the shift, m' = m + r x f (12)-(13)), where with h = IA_i z_tau,
        D_i = z_tau^T h + I_m,i and u_i = tau_i - f_c,i - z_tau^T pA_i (joint (15), tau_a =
        z_tau^T F (14)): Ia_i = IA_i - h h^T / D_i, pa_i = pA_i + Ia_i c_i + h u_i / D_i;
        outward again: w_i = S_i^T a_{i-1} + c_i, qddot_i = (u_i - h^T w_i) / D_i,
        a_i = w_i + z_tau qddot_i.
        Gravity enters as an upward acceleration g of the base: M_B,i times it, seen in {B_i},
        is G_B,i (module docstring), so the recursion carries a_i + (0, g, 0).
        Returns (qddot, ^{B_i}V, ^{B_i}F*, tau_a, per link a_i + gravity), V and F* as three
        lists each (x, y, omega / x, y, m), and keeps the q, qdot-dependent part in self._memo
        (comment above).
        """
        return self._signals(self._kinematics(q, dq), tau)

    def _kinematics(self, q, dq):
        """The q, qdot-dependent part of _articulated: its outward pass and _inertia, kept in
        self._memo (q, qdot, the per-link kinematics, _inertia's result, ^{B_i}V as three
        lists) and returned."""
        cos, sin, tanh = math.cos, math.sin, math.tanh
        kin, Vx, Vy, Vw = [], [], [], []
        vx = vy = w = theta = rx = ry = 0.0
        for (m, ml, J, Im, Fc, idqc, l), qi, d in zip(self._plant_links, q, dq):
            vx, vy = vx - w * ry, vy + w * rx
            w2 = w * w
            w += d
            theta += qi
            c, s = cos(theta), sin(theta)
            Vx.append(c * vx + s * vy)                                 # ^{B_i}V (8)
            Vy.append(c * vy - s * vx)
            Vw.append(w)
            b = ml * w * w
            kin.append((rx, ry, w2 * rx, w2 * ry, ml * s, ml * c, b * c, b * s,
                        Fc * tanh(d * idqc), c, s))                    # f_c,i (15)
            rx, ry = l * c, l * s
        memo = self._memo = (q[:], dq[:], kin, self._inertia(kin), (Vx, Vy, Vw))
        return memo

    def _inertia(self, kin):
        """The part of the inward pass that depends on q only, per link tip first:
        (D, h / D, the entries of IA that pA needs, Ia's upper block, Ia's last column)."""
        t11 = t12 = t13 = t22 = t23 = t33 = 0.0
        inertia = []
        for (rx, ry, _, _, mls, mlc, _, _, _, _, _), (m, J, Im) in zip(reversed(kin), self._inertias_tip_first):
            A11 = m + t11
            A13 = t13 - mls
            A22 = m + t22
            A23 = mlc + t23
            A33 = J + t33
            D = A33 + Im
            if not D > 0.0:
                raise _joint_failure(self.n - 1 - len(inertia))
            k1, k2, k3 = A13 / D, A23 / D, A33 / D              # h / D_i
            # Ia = IA - h h^T / D (its last column is h (1 - A33 / D) = h I_m / D; the upper
            # 2x2 block is the shifted t11, t12, t22 as it stands), then shifted to joint i-1,
            # S = [[1, 0, 0], [0, 1, 0], [-r_y, r_x, 1]] (for link 1 this is not used)
            t11 = A11 - k1 * A13
            t12 = t12 - k1 * A23
            t22 = A22 - k2 * A23
            r = Im / D
            e13, e23, f = A13 * r, A23 * r, A33 * r
            inertia.append((D, k1, k2, k3, A13, A23, A33, t11, t12, t22, e13, e23))
            t13 = e13 - ry * t11 + rx * t12
            t23 = e23 - ry * t12 + rx * t22
            t33 = f - ry * (e13 + t13) + rx * (e23 + t23)
        return inertia

    @staticmethod
    def _bias(kin, inertia, tau):
        """The rest of the inward pass over _inertia's result: pa = pA + Ia c + h u / D,
        shifted to joint i-1. Returns the factors the accelerations pass needs, per link tip
        first: (r_x, r_y, c_x, c_y, h / D, u / D)."""
        px = py = pz = 0.0
        factors = []
        for (rx, ry, ncx, ncy, _, _, nbx, nby, friction, _, _), (D, k1, k2, k3, A13, A23, A33, t11, t12, t22, e13, e23), \
                ti in zip(reversed(kin), inertia, reversed(tau)):
            ud = (ti - friction - pz) / D                       # u_i / D_i
            factors.append((rx, ry, ncx, ncy, k1, k2, k3, ud))
            px = px - nbx - t11 * ncx - t12 * ncy + A13 * ud
            py = py - nby - t12 * ncx - t22 * ncy + A23 * ud
            pz = pz - e13 * ncx - e23 * ncy + A33 * ud + rx * py - ry * px
        return factors

    def _signals(self, memo, tau):
        """The accelerations pass with the virtual sensors, at the torque tau over a memo of
        _kinematics: (qddot, V, F*, tau_a, per link a_i + gravity)."""
        _, _, kin, inertia, V = memo
        factors = self._bias(kin, inertia, tau)
        # F*_i = M_B,i d/dt V_i + C_B,i V_i + G_B,i (11), i.e. M_W,i a_i + b_i (gravity
        # carried in a_i) turned into {B_i}; tau_a,i from the joint (15): tau_i - I_m,i
        # qddot_i - f_c,i(qdot_i), which is z_tau^T ^{B_i}F (14)
        ddq, Fx, Fy, Fm, tau_a, accelerations = [], [], [], [], [], []
        ax, ay, aw = 0.0, self.g, 0.0
        for (_, _, _, _, mls, mlc, nbx, nby, friction, c, s), (rx, ry, ncx, ncy, k1, k2, k3, ud), \
                (m, _, J, Im, _, _, _), t in zip(kin, reversed(factors), self._plant_links, tau):
            ax, ay = ax - aw * ry - ncx, ay + aw * rx - ncy
            dd = ud - (k1 * ax + k2 * ay + k3 * aw)
            aw += dd
            ddq.append(dd)
            accelerations.append((ax, ay, aw))
            fx = m * ax - mls * aw - nbx
            fy = m * ay + mlc * aw - nby
            Fx.append(c * fx + s * fy)
            Fy.append(c * fy - s * fx)
            Fm.append(mlc * ay - mls * ax + J * aw)
            tau_a.append(t - Im * dd - friction)
        return ddq, V, (Fx, Fy, Fm), tau_a, accelerations

    def _stage(self, q, dq, tau, step, kq, previous):
        """One RK4 stage's outward and inward passes at (q + step kq, qdot + step a), where a,
        the previous stage's qddot, comes from ``previous``, that stage's factors (_bias), by
        its accelerations pass run in this stage's outward loop (comment above). A given
        acceleration a_i is the factors (0, ..., 0, a_i). Returns (the factors, the previous
        stage's qdot, and per link (qddot_i of the previous stage, V_x,i, V_y,i))."""
        cos, sin, tanh = math.cos, math.sin, math.tanh
        kin, v, rates = [], [], []
        vx = vy = w = theta = rx = ry = 0.0
        ax, ay, aw = 0.0, self.g, 0.0
        for (m, ml, J, Im, Fc, idqc, l), qi, d, vi, ti, (prx, pry, pncx, pncy, k1, k2, k3, ud) in zip(
                self._plant_links, q, dq, kq, tau, reversed(previous)):
            ax, ay = ax - aw * pry - pncx, ay + aw * prx - pncy        # the previous stage's a_i
            dd = ud - (k1 * ax + k2 * ay + k3 * aw)
            aw += dd
            qi, d = qi + step * vi, d + step * dd                      # this stage's state
            v.append(d)
            vx, vy = vx - w * ry, vy + w * rx
            w2 = w * w
            w += d
            theta += qi
            c, s = cos(theta), sin(theta)
            rates.append((dd, c * vx + s * vy, c * vy - s * vx))       # ^{B_i}V (8)
            b = ml * w * w
            kin.append((rx, ry, w2 * rx, w2 * ry, ml * s, ml * c, b * c, b * s, ti - Fc * tanh(d * idqc)))
            rx, ry = l * c, l * s
        # inward: _inertia and _bias in one loop, operation for operation
        t11 = t12 = t13 = t22 = t23 = t33 = px = py = pz = 0.0
        factors = []
        for (rx, ry, ncx, ncy, mls, mlc, nbx, nby, u0), (m, J, Im) in zip(reversed(kin), self._inertias_tip_first):
            A11 = m + t11
            A13 = t13 - mls
            A22 = m + t22
            A23 = mlc + t23
            A33 = J + t33
            D = A33 + Im
            if not D > 0.0:
                raise _joint_failure(self.n - 1 - len(factors))
            k1, k2, k3 = A13 / D, A23 / D, A33 / D
            ud = (u0 - pz) / D
            factors.append((rx, ry, ncx, ncy, k1, k2, k3, ud))
            t11 = A11 - k1 * A13
            t12 = t12 - k1 * A23
            t22 = A22 - k2 * A23
            r = Im / D
            e13, e23, f = A13 * r, A23 * r, A33 * r
            px = px - nbx - t11 * ncx - t12 * ncy + A13 * ud
            py = py - nby - t12 * ncx - t22 * ncy + A23 * ud
            pz = pz - e13 * ncx - e23 * ncy + A33 * ud + rx * py - ry * px
            t13 = e13 - ry * t11 + rx * t12
            t23 = e23 - ry * t12 + rx * t22
            t33 = f - ry * (e13 + t13) + rx * (e23 + t23)
        return factors, v, rates

    @staticmethod
    def _given(ddq) -> list:
        """Given joint accelerations as the factors of a stage (_stage): (0, ..., 0, qddot_i)."""
        return [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, a) for a in reversed(ddq)]

    def plant_rates(self, q, dq, tau, stage=None):
        """(qddot, V_x, V_y, qdot) of the plant: the right-hand side of its RK4 (see
        _articulated), d/dt (q, qdot, ^{B_i}P_x, ^{B_i}P_y) = (qdot, qddot, V_x, V_y), at (q,
        qdot) or at the RK4 ``stage`` = (kq, ka, c): (q + c kq, qdot + c ka)."""
        kq, ka, step = stage if stage is not None else (dq, None, 0.0)   # x + 0.0 y = x for finite y
        factors, v, rates = self._stage(q, dq, tau, step, kq, self._at_rest if ka is None else self._given(ka))
        _, Vx, Vy = (list(x) for x in zip(*rates))
        return self._accelerations(factors), Vx, Vy, v

    def _accelerations(self, factors) -> list:
        """The accelerations pass alone (as _stage runs it): qddot from a stage's factors."""
        ddq = []
        ax, ay, aw = 0.0, self.g, 0.0
        for rx, ry, ncx, ncy, k1, k2, k3, ud in reversed(factors):
            ax, ay = ax - aw * ry - ncx, ay + aw * rx - ncy
            dd = ud - (k1 * ax + k2 * ay + k3 * aw)
            aw += dd
            ddq.append(dd)
        return ddq

    def plant_step(self, q, dq, P, tau, step, h_max, rates=None, torque=None, t=0.0):
        """The plant's state (q, qdot, ^{B_i}P as three lists) after ``step`` with tau held, or
        with ``torque(s)`` the torque at time s in [t, t + step] (the input derivatives a master
        gave; torque(t) is tau): classical RK4 in ceil(step/h_max) substeps on
        :meth:`plant_rates` (stage times as :func:`robomodels.integrate.rk4`'s); ``rates`` are the
        rates at (q, qdot, tau) if known (the first stage; else the first stage reuses what
        :meth:`plant_outputs` computed at this (q, qdot), if that was the last evaluation).
        The same arithmetic as :func:`robomodels.integrate.rk4` on the flat state (q, qdot,
        P_x, P_y), written out here because P is needed by no stage, only its rate V is
        summed, and the stages hand their factors from one recursion to the next (comment
        above _articulated). The angular component P_phi integrates omega_i = qdot_1 + ... +
        qdot_i from theta_i(0), so it is theta_i = q_1 + ... + q_i (RK4 is linear in the
        rates): the running sum of q, not a fifth RK4 sum."""
        Px, Py, _ = P
        n_sub = self._substeps(step, h_max)
        h = step / n_sub
        half, sixth = 0.5 * h, h / 6.0
        stage, g, memo = self._stage, self.g, self._memo
        tau_1 = tau_2 = tau_4 = tau
        for k in range(n_sub):
            if torque is not None:
                tk = t + k * h
                tau_1, tau_2, tau_4 = torque(tk), torque(tk + half), torque(tk + h)
            if k == 0 and rates is not None:
                f1, (_, X1, Y1) = self._given(rates[0]), rates[:3]
            elif k == 0 and memo is not None and memo[0] == q and memo[1] == dq:
                f1, X1, Y1 = self._bias(memo[2], memo[3], tau_1), memo[4][0], memo[4][1]
            else:
                f1, _, r1 = stage(q, dq, tau_1, 0.0, dq, self._at_rest)
                _, X1, Y1 = zip(*r1)
            f2, v2, r2 = stage(q, dq, tau_2, half, dq, f1)
            f3, v3, r3 = stage(q, dq, tau_2, half, v2, f2)
            f4, v4, r4 = stage(q, dq, tau_4, h, v3, f3)
            # the fourth stage's accelerations pass with the RK4 combination
            q_new, dq_new, Px_new, Py_new = [], [], [], []
            ax, ay, aw = 0.0, g, 0.0
            for ((rx, ry, ncx, ncy, k1, k2, k3, ud), x, b1, b2, b3, b4, px, x1, py, y1, (c1, x2, y2), (c2, x3, y3),
                 (c3, x4, y4)) in zip(reversed(f4), q, dq, v2, v3, v4, Px, X1, Py, Y1, r2, r3, r4):
                ax, ay = ax - aw * ry - ncx, ay + aw * rx - ncy
                c4 = ud - (k1 * ax + k2 * ay + k3 * aw)
                aw += c4
                q_new.append(x + sixth * (b1 + 2.0 * (b2 + b3) + b4))
                dq_new.append(b1 + sixth * (c1 + 2.0 * (c2 + c3) + c4))
                Px_new.append(px + sixth * (x1 + 2.0 * (x2 + x3) + x4))
                Py_new.append(py + sixth * (y1 + 2.0 * (y2 + y3) + y4))
            q, dq, Px, Py = q_new, dq_new, Px_new, Py_new
        return q, dq, (Px, Py, list(accumulate(q)))

    def plant_outputs(self, q, dq, tau):
        """(qddot, V, F*, tau_a, state) of the plant on floats (V, F* as three lists each:
        x, y, omega / x, y, m); ``state`` serves :meth:`plant_outputs_at` for another tau at
        the same (q, dq)."""
        ddq, V, F_star, tau_a, _ = self._articulated(q, dq, tau)
        return ddq, V, F_star, tau_a, self._memo

    def plant_velocities(self, q, dq):
        """(^{B_i}V as three lists x, y, omega; state) at (q, qdot) without the torque: the
        outward pass and the q-dependent part of the inward one (_kinematics). ``state``
        serves :meth:`plant_outputs_at`, and the first RK4 stage of :meth:`plant_step` from
        this (q, qdot) runs only the torque-dependent rest of the recursion over it."""
        memo = self._kinematics(q, dq)
        return memo[4], memo

    def plant_outputs_at(self, state, tau):
        """:meth:`plant_outputs` for a tau at the (q, dq) of ``state`` (of an earlier
        plant_outputs or plant_velocities): only the part of the recursion that depends on
        tau (_bias, and the accelerations pass) is run, over the q, qdot-dependent part
        ``state`` kept; the same operations as a new recursion, at about a third of its cost."""
        ddq, V, F_star, tau_a, _ = self._signals(state, tau)
        return ddq, V, F_star, tau_a, state

    def plant_signals(self, q, dq, tau) -> dict:
        """Everything the plant outputs at one instant, as numpy arrays.

        ``ddq``; link velocities ``V`` and their time derivatives ``dV`` (of the {B_i}
        components, as in (11)); the virtual sensors: net force/moment ``F_star`` (11) and
        joint actuation torques ``tau_a`` (14).
        """
        q, dq, tau = (np.asarray(x, dtype=float).tolist() for x in (q, dq, tau))
        ddq, V, F_star, tau_a, accelerations = self._articulated(q, dq, tau)
        # d/dt of the {B_i} components: R^T (a_i - (0, g)) + omega_i (v_y, -v_x)
        dV = []
        for (*_, c, s), (ax, ay, aw), vx, vy, w in zip(self._memo[2], accelerations, *V):
            ay -= self.g
            dV.append((c * ax + s * ay + w * vy, c * ay - s * ax - w * vx, aw))
        return {"ddq": np.array(ddq), "V": np.array(V).T, "dV": np.array(dV),
                "F_star": np.array(F_star).T, "tau_a": np.array(tau_a)}

    def joint_space_model(self, q, dq):
        """(M(q), c(q, qdot), g(q)) of the link-level model, by inverse dynamics through the
        recursions (8), (11), (12)-(14): tau_a(qddot) = M(q) qddot + c(q, qdot) + g(q)."""
        q = np.asarray(q, dtype=float)
        n = self.n

        def tau_a(dq, ddq, gravity):
            V, dV = self.outward(q, dq, ddq, dq)
            F_star = self.mass_times(dV) + self.coriolis_times(V[:, 2], V) + gravity * self.gravity(q)
            return self.backward(q, F_star)[:, 2]

        zero = np.zeros(n)
        g = tau_a(zero, zero, 1.0)
        c = tau_a(np.asarray(dq, dtype=float), zero, 0.0)
        M = np.stack([tau_a(zero, e, 0.0) for e in np.eye(n)], axis=1)
        return M, c, g

    # ------------------------------------------------------ observers
    def joint_observer_gain(self, ell) -> np.ndarray:
        """L_i = ell_i + I_m,i^-1, set before (26)."""
        return np.asarray(ell, dtype=float) + 1.0 / self.I_m

    def observer_gains(self, ell, L_B):
        """The observers' constants for the float kernels: per joint (L_i, ell_i / I_m,i,
        Fc_i / I_m,i, 1/dq_c,i, 1/I_m,i) of (25); per link K = M_B^-1 L_B (x | (y, omega)
        blocks: K_x, K_yy, K_yw, K_ww), the entries of M_B^-1 (1/m, M^-1[2,2], M^-1[2,3],
        M^-1[3,3]) and l of (17), (47)."""
        ell, L_B = np.asarray(ell, dtype=float).tolist(), np.asarray(L_B, dtype=float).tolist()
        L = self.joint_observer_gain(ell).tolist()
        joints = tuple((L[i], ell[i] / Im, Fc / Im, idqc, 1.0 / Im)
                       for i, (_, _, _, Im, Fc, idqc) in enumerate(self._dynamics))
        links = tuple((L_B[i] * ix, L_B[i] * iy, L_B[i] * iyw, L_B[i] * iw, ix, iy, iyw, iw, l)
                      for i, ((ix, iy, iyw, iw), l) in enumerate(zip(self._mass_inverse, self.l.tolist())))
        return joints, links

    def observer_advance(self, x, method, step, h_max, q, q_rate, P, P_end, tau, tau_a, F_star, gains):
        """Integrate the joint observers (25) and the link observers (17) over one step.

        State x = (q_hat, z, P_hat_x, P_hat_y, P_hat_phi, Z_x, Z_y, Z_omega), eight lists of
        n; ``method`` "rk4" (ceil(step/h_max) substeps) or "euler" (one step). The
        measurements q and P = (P_x, P_y, P_phi) are linear in time over the step: at time
        t + s they are q + s q_rate and P + s (P_end - P) / step (P_end, three lists, the P at
        the step's end; zero q_rate and P_end = P hold them, e.g. the first-order hold a
        master gives as input derivatives). tau, tau_a, F* = (x, y, m lists) are held; G_B of
        (17b) is taken from the measured q at the step's mid-point.
        Returns (the new state, the outputs (qdot_hat, V_hat) at the step's end for the
        measurements q + step q_rate and P_end): :meth:`observer_outputs_of` at the end, the
        same operations in the same loop (measured at n = 2 to 16: 0.9 us + 0.12 us a link
        less than a second pass over the links after the step).

        The observers are decentralized (section 4): given the measurements each joint's and
        each link's observer is an ODE of its own, so the method runs over one joint or link
        at a time with its state in local floats. It integrates them in the coordinates of
        their estimates, (q_hat - q, qdot_hat) for (25) and (P_hat, V_hat) for (17):
          (q_hat - q)' = qdot_hat - qdot_m,
          qdot_hat' = z' - L (qdot_hat - qdot_m)   (from (25a), z' of (25b)),
          P_hat' = V_hat,
          V_hat' = Z' - K (V_hat - P')            (from (17a), K = M_B^-1 L_B),
                 = M_B^-1 (F* - G_B) + K P' - M_B^-1 C_B(omega_hat) V_hat - K V_hat  (17b),
        where M_B^-1 C_B(omega) V = omega (-(v_y + l omega), v_x, 0) and M_B^-1 G_B =
        g (sin theta, cos theta, 0) for (47). The change of coordinates is affine with a shift
        linear in time (the measurement), under which RK4 and Euler give the same steps (in
        exact arithmetic) as on (q_hat, z, P_hat, Z); the right-hand side then needs neither
        P_hat nor the measurements at the stages.

        RK4 is written out stage by stage, each stage's rate in place (measured on a link:
        2.4 us a step of two substeps, against 3.3 us for a loop over a table of stage
        coefficients and 3.5 us with the rate as a local function), the same method as
        :func:`robomodels.integrate.rk4` (tests/test_vdc_model.py compares them).
        """
        mid = 0.5 * step
        tanh, sin, cos, g = math.tanh, math.sin, math.cos, self.g
        rk4 = method == "rk4"
        n_sub = self._substeps(step, h_max) if rk4 else 1
        h = step / n_sub
        half, sixth = 0.5 * h, h / 6.0
        q_hat, z, Phx, Phy, Phw, Zx, Zy, Zw = [], [], [], [], [], [], [], []
        dq_hat, Vx, Vy, Vw = [], [], [], []
        theta = 0.0
        # joint i's observer (25) and link i's (17) in one loop (two loops, one over the
        # joints and one over the links, cost 0.15 us a link more: loop and zip overhead)
        for ((L, ell, fc, idqc, iIm), (Kx, Kyy, Kyw, Kww, ix, iy, iyw, iw, l), qh, zi, qm, vm, ti, tai,
             px, py, pw, zx, zy, zw, Px, Py, Pw, Ex, Ey, Ew, Fx, Fy, Fw) in zip(
                *gains, *x[:2], q, q_rate, tau, tau_a, *x[2:], *P, *P_end, *F_star):
            ux, uy, uw = (Ex - Px) / step, (Ey - Py) / step, (Ew - Pw) / step   # u.: P' of the measurement
            e = qh - qm                                     # vm: qdot of the measurement
            v = zi - L * e                                  # (25a)
            c0 = (ti - tai) * iIm + L * vm                  # (25b) with (25a): v' = c0 - fc tanh(v/dq_c) - ell e - L v
            theta += qm + mid * vm
            ex, ey, ew = px - Px, py - Py, pw - Pw
            vx = zx - Kx * ex                               # (17a)
            vy = zy - (Kyy * ey + Kyw * ew)
            vw = zw - (Kyw * ey + Kww * ew)
            cx = ix * Fx - g * sin(theta) + Kx * ux         # M_B^-1 (F* - G_B) + K P'
            cy = iy * Fy + iyw * Fw - g * cos(theta) + (Kyy * uy + Kyw * uw)
            cw = iyw * Fy + iw * Fw + (Kyw * uy + Kww * uw)
            if rk4:
                for _ in range(n_sub):
                    a1 = c0 - fc * tanh(v * idqc) - ell * e - L * v
                    e2, v2 = e + half * (v - vm), v + half * a1
                    a2 = c0 - fc * tanh(v2 * idqc) - ell * e2 - L * v2
                    e3, v3 = e + half * (v2 - vm), v + half * a2
                    a3 = c0 - fc * tanh(v3 * idqc) - ell * e3 - L * v3
                    e4, v4 = e + h * (v3 - vm), v + h * a3
                    a4 = c0 - fc * tanh(v4 * idqc) - ell * e4 - L * v4
                    e += sixth * (v + 2.0 * (v2 + v3) + v4 - 6.0 * vm)
                    v += sixth * (a1 + 2.0 * (a2 + a3) + a4)
                    # V_hat' = c + omega (v_y + l omega, -v_x, 0) - K V_hat
                    ax1 = cx + vw * (vy + l * vw) - Kx * vx
                    ay1 = cy - vw * vx - (Kyy * vy + Kyw * vw)
                    aw1 = cw - (Kyw * vy + Kww * vw)
                    x2, y2, w2 = vx + half * ax1, vy + half * ay1, vw + half * aw1
                    ax2 = cx + w2 * (y2 + l * w2) - Kx * x2
                    ay2 = cy - w2 * x2 - (Kyy * y2 + Kyw * w2)
                    aw2 = cw - (Kyw * y2 + Kww * w2)
                    x3, y3, w3 = vx + half * ax2, vy + half * ay2, vw + half * aw2
                    ax3 = cx + w3 * (y3 + l * w3) - Kx * x3
                    ay3 = cy - w3 * x3 - (Kyy * y3 + Kyw * w3)
                    aw3 = cw - (Kyw * y3 + Kww * w3)
                    x4, y4, w4 = vx + h * ax3, vy + h * ay3, vw + h * aw3
                    ax4 = cx + w4 * (y4 + l * w4) - Kx * x4
                    ay4 = cy - w4 * x4 - (Kyy * y4 + Kyw * w4)
                    aw4 = cw - (Kyw * y4 + Kww * w4)
                    px += sixth * (vx + 2.0 * (x2 + x3) + x4)
                    py += sixth * (vy + 2.0 * (y2 + y3) + y4)
                    pw += sixth * (vw + 2.0 * (w2 + w3) + w4)
                    vx += sixth * (ax1 + 2.0 * (ax2 + ax3) + ax4)
                    vy += sixth * (ay1 + 2.0 * (ay2 + ay3) + ay4)
                    vw += sixth * (aw1 + 2.0 * (aw2 + aw3) + aw4)
            else:
                e, v = e + h * (v - vm), v + h * (c0 - fc * tanh(v * idqc) - ell * e - L * v)
                px, py, pw, vx, vy, vw = (px + h * vx, py + h * vy, pw + h * vw,
                                          vx + h * (cx + vw * (vy + l * vw) - Kx * vx),
                                          vy + h * (cy - vw * vx - (Kyy * vy + Kyw * vw)),
                                          vw + h * (cw - (Kyw * vy + Kww * vw)))
            qm += step * vm                                 # the measurement at the step's end
            qh, zi = e + qm, v + L * e
            q_hat.append(qh)
            z.append(zi)
            dq_hat.append(zi - L * (qh - qm))               # the outputs (observer_outputs_of)
            ex, ey, ew = px - (Px + step * ux), py - (Py + step * uy), pw - (Pw + step * uw)
            Phx.append(px)
            Phy.append(py)
            Phw.append(pw)
            zx, zy, zw = vx + Kx * ex, vy + (Kyy * ey + Kyw * ew), vw + (Kyw * ey + Kww * ew)
            Zx.append(zx)
            Zy.append(zy)
            Zw.append(zw)
            ex, ey, ew = px - Ex, py - Ey, pw - Ew
            Vx.append(zx - Kx * ex)
            Vy.append(zy - (Kyy * ey + Kyw * ew))
            Vw.append(zw - (Kyw * ey + Kww * ew))
        return (q_hat, z, Phx, Phy, Phw, Zx, Zy, Zw), (dq_hat, (Vx, Vy, Vw))

    def observer_outputs_of(self, x, q, P, gains):
        """(qdot_hat (25a), V_hat (17a) as three lists) from the observer state and the
        measured q, P (three lists)."""
        dq_hat, Vx, Vy, Vw = [], [], [], []
        for (L, _, _, _, _), (Kx, Kyy, Kyw, Kww, _, _, _, _, _), qh, zi, px, py, pw, zx, zy, zw, qm, Px, Py, Pw in zip(
                *gains, *x, q, *P):
            dq_hat.append(zi - L * (qh - qm))
            ex, ey, ew = px - Px, py - Py, pw - Pw
            Vx.append(zx - Kx * ex)
            Vy.append(zy - (Kyy * ey + Kyw * ew))
            Vw.append(zw - (Kyw * ey + Kww * ew))
        return dq_hat, (Vx, Vy, Vw)

    def observer_rates(self, x, q, tau, tau_a, F_star, P, ell, L_B) -> np.ndarray:
        """The observers' right-hand side (25), (17) at state x for held measurements q, P
        (G_B from q), as one forward-Euler step of unit length through
        :meth:`observer_advance` minus x. Arrays in, array out: the flat state
        (q_hat, z, P_hat, Z), P_hat and Z, F* and P per link (x, y, phi/m)."""
        x = np.asarray(x, dtype=float)
        q, tau, tau_a = (np.asarray(v, dtype=float).tolist() for v in (q, tau, tau_a))
        P, F_star = (_link_lists(v) for v in (P, F_star))
        zero = [0.0] * self.n
        new, _ = self.observer_advance(observer_state(x, self.n), "euler", 1.0, 1.0, q, zero, P, P,
                                       tau, tau_a, F_star, self.observer_gains(ell, L_B))
        return flat_observer_state(new) - x

    def observer_outputs(self, x, q, P, ell, L_B):
        """(q_hat, qdot_hat (25a), V_hat (17a), shape (n, 3)) as numpy arrays from the flat
        observer state (see :meth:`observer_rates`)."""
        state = observer_state(x, self.n)
        dq_hat, V_hat = self.observer_outputs_of(state, np.asarray(q, dtype=float).tolist(), _link_lists(P),
                                                 self.observer_gains(ell, L_B))
        return np.array(state[0]), np.array(dq_hat), np.array(V_hat).T

    # ------------------------------------------------------ controller
    def control_of(self, lam, K_B, k, q, q_hat, dq_hat, V_hat, q_d, dq_d, ddq_d):
        """The control law (29)-(33), (37)-(38) on floats (V_hat as three lists x, y, omega):
        what the controller FMU outputs; :func:`control` adds the intermediate quantities.

        Returns (tau (38b), qdot_r (29), V_r (30) as three lists x, y, omega, tau_a_r (38a),
        F_ff as three lists x, y, m, tau_a_cmd): F_ff is (32) without its feedback term
        K_B (V_r - V_hat) and tau_a_cmd = tau - I_m qddot_r - f_c(qdot_r), the observers'
        stand-ins for F* and tau_a (see :func:`control`). Gravity: d/dt ^{B_0}V_r starts from
        the base's upward acceleration g (see _articulated), so M_B times the carried
        acceleration is M_B d/dt V_r + G_B of (32).

        Two loops over the links: base to tip (29), the outward recursion (30), (31) as
        :meth:`_outward` and (32) link by link; tip to base the backward recursion (33) as
        :meth:`_backward` and the joint law (38) joint by joint (the same operations as those
        methods, to the bit; measured from n = 2 to 16: 1.41 us a link as seven passes, one per
        quantity, 1.22 as two, and 2 us less for every n). Only the FMU's outputs are kept, each
        quantity as one list per component, which the FMU assigns as they are: qddot_r,
        d/dt V_r, F_r* and F_r as well, and V_r, F_ff as 3-tuples per link that the FMU then
        regrouped (zip), cost 1.0 us more at n = 2 and 0.3 us a link (in process, the
        controller's compute_outputs: 5.7 -> 4.7 us at n = 2, 24.5 -> 19.5 at n = 16).
        """
        cos, sin, tanh = math.cos, math.sin, math.tanh
        dq_r, Vx, Vy, Vw, Ffx, Ffy, Ffm, joints = [], [], [], [], [], [], [], []
        vx = vy = w = 0.0
        ax, ay, aw = 0.0, self.g, 0.0          # d/dt ^{B_0}V_r: the base's upward g
        for (m, ml, J, Im, Fc, idqc), lp, la, K, kk, qi, qh, dh, hx, hy, hw, qd, dqd, ddqd in zip(
                self._dynamics, self._l_prev, lam, K_B, k, q, q_hat, dq_hat, *V_hat, q_d, dq_d, ddq_d):
            dr = dqd + la * (qd - qh)                                   # (29)
            ddr = ddqd + la * (dqd - dh)
            dq_r.append(dr)
            c, s = cos(qi), sin(qi)
            lps, lpc = lp * s, lp * c
            x = c * vx + s * vy + lps * w                               # (30), (31)
            y = c * vy - s * vx + lpc * w
            ax, ay = (c * ax + s * ay + lps * aw + dh * y,               # d/dt, qdot_hat for qdot
                      c * ay - s * ax + lpc * aw - dh * x)
            aw += ddr
            vx, vy, w = x, y, w + dr
            Vx.append(vx)
            Vy.append(vy)
            Vw.append(w)
            hwvx = hw * vx                                              # C_B(omega_hat) V_r
            fx, fy, fm = (m * ax - hw * (m * vy + ml * w), m * ay + ml * aw + m * hwvx, ml * ay + J * aw + ml * hwvx)
            Ffx.append(fx)
            Ffy.append(fy)
            Ffm.append(fm)
            joints.append((fx + K * (vx - hx), fy + K * (vy - hy), fm + K * (w - hw),   # (32)
                           c, s, lp, Im * ddr + Fc * tanh(dr * idqc), kk * (dr - dh)))
        tau, tau_a_r, tau_a_cmd = [], [], []
        fx = fy = mz = 0.0
        for sx, sy, sz, c, s, lp, joint, feedback in reversed(joints):
            fx, fy, mz = sx + fx, sy + fy, sz + mz                      # (33)
            tau_a_r.append(mz)                                          # (38a)
            tau.append(joint + mz + feedback)                           # (38b)
            tau_a_cmd.append(mz + feedback)                             # (15) at qddot_r, qdot_r
            fx, fy = c * fx - s * fy, s * fx + c * fy                   # ^{B_{i-1}}U_{B_i} F_i ...
            mz += lp * fy                                               # ... with the moment about joint i-1
        for tip_first in (tau, tau_a_r, tau_a_cmd):
            tip_first.reverse()
        return tau, dq_r, (Vx, Vy, Vw), tau_a_r, (Ffx, Ffy, Ffm), tau_a_cmd


def _cos_sin(q) -> list:
    return [(math.cos(qi), math.sin(qi)) for qi in q]


def _link_lists(values) -> tuple:
    """Per-link 3-vectors (shape (n, 3) or flat x_1, y_1, z_1, x_2, ...) as three lists."""
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    return tuple(values[:, k].tolist() for k in range(3))


def observer_state(x, n: int) -> tuple:
    """The flat observer state [q_hat, z, P_hat (per link x, y, phi), Z (per link)] as the
    kernels' eight lists (q_hat, z, P_hat_x, P_hat_y, P_hat_phi, Z_x, Z_y, Z_omega)."""
    x = np.asarray(x, dtype=float)
    return (x[:n].tolist(), x[n:2 * n].tolist(), *_link_lists(x[2 * n:5 * n]), *_link_lists(x[5 * n:]))


def flat_observer_state(state) -> np.ndarray:
    """The kernels' eight lists as the flat observer state (the inverse of observer_state)."""
    q_hat, z, *links = state
    P_hat, Z = np.array(links[:3]).T.ravel(), np.array(links[3:]).T.ravel()
    return np.concatenate([q_hat, z, P_hat, Z])


def make_chain(l, m, I, I_m, Fc=1.0, dq_c=1.0, g=9.81) -> Chain:
    """A :class:`Chain`; raises ValueError naming a parameter that the model cannot use."""
    l, m, I, I_m = (np.array(x, dtype=float, ndmin=1) for x in (l, m, I, I_m))
    n = len(l)
    Fc, dq_c = (np.broadcast_to(np.array(x, dtype=float), (n,)).copy() for x in (Fc, dq_c))
    for name, values, lower in (("l", l, "> 0"), ("m", m, "> 0"), ("I", I, "> 0"),
                                ("I_m", I_m, "> 0"), ("Fc", Fc, ">= 0"), ("dq_c", dq_c, "> 0")):
        if len(values) != n:
            raise ValueError(f"{name}: expected {n} values, got {len(values)}")
        for i, v in enumerate(values):
            if not math.isfinite(v) or v < 0 or (lower == "> 0" and v == 0):
                raise ValueError(f"{name}[{i + 1}] = {v}: must be {lower}"
                                 + (" (M_B of (47) must be invertible for (17))" if name == "I" else ""))
    if not (math.isfinite(g) and g >= 0):
        raise ValueError(f"g = {g}: must be >= 0")
    return Chain(l, m, I, I_m, Fc, dq_c, g)


# --------------------------------------------------------------- controller


@dataclass
class ControlOutput:
    tau: np.ndarray      # (38b)
    dq_r: np.ndarray     # (29)
    ddq_r: np.ndarray    # d/dt (29)
    V_r: np.ndarray      # (30), (n, 3)
    dV_r: np.ndarray     # d/dt (30), (n, 3)
    F_r_star: np.ndarray  # (32), (n, 3)
    F_r: np.ndarray      # (33), (n, 3)
    tau_a_r: np.ndarray  # (38a)
    F_ff: np.ndarray     # (32) without K_B (V_r - V_hat), (n, 3): the link observers' stand-in for F*
    tau_a_cmd: np.ndarray  # tau - I_m qddot_r - f_c(qdot_r): the joint observers' stand-in for tau_a


def control(chain: Chain, lam, K_B, k, q, q_hat, dq_hat, V_hat, q_d, dq_d, ddq_d) -> ControlOutput:
    """The control law (29)-(33), (37)-(38) from the measured q and the observers' estimates.

    Which signal stands in for which unmeasured one:
    * (29) qdot_r = qdot_d + lambda (q_d - q_hat) uses the observed q_hat (the paper's
      redefinition), so qddot_r = qddot_d + lambda (qdot_d - qdot_hat) is exact: qdot_hat
      (25a) is the time derivative of the observer state q_hat, not an estimate of it.
    * (30) uses the measured joint angles q in ^{B_{i-1}}U_{B_i}(q_i), as the kinematics (8)
      that the VPF cancellation (Appendix B) relies on. d/dt ^{B_i}V_r needs d/dt U(q_i),
      i.e. the unmeasured qdot_i: the joint observer's qdot_hat_i stands in for it.
    * (32): C_B(omega_hat) and K_B (V_r - V_hat) use the link observer's V_hat (17), as the
      paper says; G_B uses the measured q.
    * (38b): k (qdot_r - qdot_hat) uses the joint observer's qdot_hat.
    Arrays in and out; the FMU calls :meth:`Chain.control_of` on floats.
    """
    floats = [np.asarray(x, dtype=float).ravel().tolist()
              for x in (lam, K_B, k, q, q_hat, dq_hat, V_hat, q_d, dq_d, ddq_d)]
    floats[6] = _link_lists(floats[6])
    tau, dq_r, V_r, tau_a_r, F_ff, tau_a_cmd = chain.control_of(*floats)
    lam, K_B, _, q, _, dq_hat, V_hat, _, dq_d, ddq_d = floats
    # what the kernel computes on the way and does not keep, by its operations (the same bits):
    # qddot_r, d/dt V_r by Chain._outward from the base's g, F_r* (32) and F_r (33) by _backward
    cs = _cos_sin(q)
    ddq_r = [ddqd + la * (dqd - dh) for ddqd, la, dqd, dh in zip(ddq_d, lam, dq_d, dq_hat)]
    _, A_r = chain._outward(cs, dq_r, ddq_r, dq_hat, base=(0.0, chain.g, 0.0))
    V_r, F_ff = list(zip(*V_r)), list(zip(*F_ff))
    F_r_star = [(fx + K * (vx - hx), fy + K * (vy - hy), fm + K * (w - hw))
                for (fx, fy, fm), (vx, vy, w), hx, hy, hw, K in zip(F_ff, V_r, *V_hat, K_B)]
    F_r = chain._backward(cs, F_r_star)
    a_g = chain.gravity(floats[3]) / chain.m[:, None]      # the base's gravity acceleration in {B_i}
    a_g[:, 2] = 0.0
    return ControlOutput(*(np.array(x) for x in (tau, dq_r, ddq_r, V_r)), np.array(A_r) - a_g,
                         *(np.array(x) for x in (F_r_star, F_r, tau_a_r, F_ff, tau_a_cmd)))


# ------------------------------------------------------------ gain conditions


def velocity_limit(L_B, K_B, M_c):
    """The largest ||^{B_i}V|| for which (44) holds: (sqrt(1 + 2 L_B - K_B) - 1) / M_c.

    (44) L_B > M_c |V| (1 + M_c |V| / 2) + K_B / 2 is a quadratic in x = M_c |V|;
    nan when no velocity satisfies it (2 L_B <= K_B).
    """
    L_B, K_B, M_c = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (L_B, K_B, M_c)))
    root = 1.0 + 2.0 * L_B - K_B
    with np.errstate(invalid="ignore"):
        limit = (np.sqrt(np.where(root > 0, root, np.nan)) - 1.0) / M_c
    return np.where(2.0 * L_B > K_B, limit, np.nan)


def condition_44(chain: Chain, L_B, K_B, V) -> np.ndarray:
    """(44) along a run: L_B,i - [M_c,i ||V_i|| (1 + M_c,i ||V_i|| / 2) + K_B,i / 2] for link
    velocities V of shape (T, n, 3); positive where (44) (Lemma 5.1 under Assumption 6.2) holds."""
    L_B, K_B = (np.asarray(x, dtype=float) for x in (L_B, K_B))
    x = chain.M_c * np.linalg.norm(np.asarray(V, dtype=float), axis=-1)
    return L_B - (x * (1.0 + 0.5 * x) + 0.5 * K_B)


RK4_REAL_AXIS_LIMIT = 2.785293563405282   # |1 + z + z^2/2 + z^3/6 + z^4/24| = 1 at z = -2.785...


def rk4_growth(z) -> np.ndarray:
    """|R(z)| of classical RK4, R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24: one step multiplies the
    mode of an eigenvalue lambda of a linear ODE by R(h lambda)."""
    z = np.asarray(z, dtype=complex)
    return np.abs(1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0))))


def observer_integration_violations(chain: Chain, L_B, ell, h) -> list[str]:
    """RK4 steps h (the observer's h_int, an upper bound on its substep) under which the
    linear part of an observer's error dynamics grows: the link observer (17), (18) decays
    with the eigenvalues of -M_B^-1 L_B, the joint observer (25), (26) with those of
    [[0, 1], [-ell / I_m, -L]]; stable needs |R(h lambda)| <= 1 for each (the quadratic
    C_B term and the friction are left out)."""
    L_B, ell = np.asarray(L_B, dtype=float), np.asarray(ell, dtype=float)
    L = chain.joint_observer_gain(ell)
    problems = []
    for i in range(chain.n):
        j = i + 1
        lam = -L_B[i] * np.linalg.eigvalsh(chain.M_inv[i])
        fastest = float(lam.min())
        if not rk4_growth(h * lam).max() <= 1.0:
            problems.append(
                f"link observer (17), link {j}: RK4 with h_int = {h:g} s is unstable for L_B[{j}] = "
                f"{L_B[i]:g}: the fastest mode of -M_B^-1 L_B is {fastest:.5g} 1/s, stable needs "
                f"h_int < {RK4_REAL_AXIS_LIMIT / -fastest:.4g} s")
        lam = np.linalg.eigvals([[0.0, 1.0], [-ell[i] / chain.I_m[i], -L[i]]])
        if not rk4_growth(h * lam).max() <= 1.0:
            problems.append(f"joint observer (25), joint {j}: RK4 with h_int = {h:g} s is unstable for "
                            f"ell[{j}] = {ell[i]:g} (modes {', '.join(f'{v:.5g}' for v in lam)} 1/s)")
    return problems


def observer_condition_violations(chain: Chain, L_B, ell, V_bound) -> list[str]:
    """The observers' own conditions: (24) L_B > M_c M_v and (28) L > m_c^2 / (2 I_m)."""
    L_B, ell, V_bound = (np.asarray(x, dtype=float) for x in (L_B, ell, V_bound))
    problems = []
    L = chain.joint_observer_gain(ell)
    M_c, m_c = chain.M_c, chain.m_c
    for i in range(chain.n):
        j = i + 1
        bound = M_c[i] * V_bound[i]
        if not L_B[i] > bound:
            problems.append(f"link observer (24), link {j}: L_B[{j}] = {L_B[i]:g} <= M_c M_v = "
                            f"{bound:.6g} (M_c = {M_c[i]:.6g}, V_bound[{j}] = {V_bound[i]:g})")
        need = m_c[i] ** 2 / (2.0 * chain.I_m[i])
        if not L[i] > need:
            problems.append(f"joint observer (28), joint {j}: L = ell[{j}] + 1/I_m[{j}] = {L[i]:g} "
                            f"<= m_c^2 / (2 I_m) = {need:.6g}")
    return problems


def gain_condition_violations(chain: Chain, L_B, K_B, ell, k, lam, V_bound) -> list[str]:
    """Lemma 5.1, Lemma 5.2 and the lambda condition of Theorem 6.3, for velocity bounds M_v,i.

    Lemma 5.1 (with Assumption 6.2): K_B > 1 and L_B > M_c M_v (1 + M_c M_v / 2) + K_B / 2.
    Lemma 5.2: 2 I_m L > max{2, m_c^2 + k} with L = ell + 1/I_m (ell > 0 is a parameter check).
    Theorem 6.3: 4 lambda_i > 1/alpha_M, alpha_M = max_i {max eig M_B,i, I_m,i + 1/ell_i}.
    Returns one message per violated condition (empty when all hold).
    """
    L_B, K_B, ell, k, lam, V_bound = (np.asarray(x, dtype=float)
                                      for x in (L_B, K_B, ell, k, lam, V_bound))
    problems = []
    M_c, m_c = chain.M_c, chain.m_c
    L = chain.joint_observer_gain(ell)
    for i in range(chain.n):
        j = i + 1
        if not K_B[i] > 1.0:
            problems.append(f"Lemma 5.1, link {j}: K_B[{j}] = {K_B[i]:g} <= 1 (K_B > I required)")
        x = M_c[i] * V_bound[i]
        need = x * (1.0 + 0.5 * x) + 0.5 * K_B[i]
        if not L_B[i] > need:
            problems.append(
                f"Lemma 5.1, link {j}: L_B[{j}] = {L_B[i]:g} <= M_c M_v (1 + M_c M_v / 2) + K_B / 2 "
                f"= {need:.6g} (M_c = {M_c[i]:.6g}, V_bound[{j}] = {V_bound[i]:g}; these gains "
                f"allow ||V|| < {float(velocity_limit(L_B[i], K_B[i], M_c[i])):.6g})")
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
    """v of (42) = sum_i (v_B,i + v_a,i), with (35) = (34) + (19), and (39).

    For time series: V_r, V, V_hat of shape (T, n, 3), joint signals (T, n); returns (T,).
    s_i = (qdot_hat_i - qdot_i) + ell_i (q_hat_i - q_i) as defined before (27) (the OCR of
    (39) reads "(q_hat + qdot)"; the definition of section 4.2 is the one the proof uses).
    """
    ell = np.asarray(ell, dtype=float)
    e_r, e_o = np.asarray(V_r) - V, np.asarray(V_hat) - V
    v_link = 0.5 * (np.einsum("tia,iab,tib->t", e_r, chain.M, e_r)
                    + np.einsum("tia,iab,tib->t", e_o, chain.M, e_o))
    e_q, e_dq = np.asarray(q_hat) - q, np.asarray(dq_hat) - dq
    s = e_dq + ell * e_q
    v_joint = (0.5 * chain.I_m * (np.asarray(dq_r) - dq) ** 2 + 0.5 * chain.I_m * e_dq ** 2
               + 0.5 * ell * e_q ** 2 + 0.5 * chain.I_m * s ** 2)
    return v_link + v_joint.sum(axis=-1)
