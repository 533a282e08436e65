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


def chain_transform(l_prev: float, q: float) -> np.ndarray:
    """^{B_{i-1}}U_{B_i} = ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i} = transform(l_{i-1}, 0, q_i).

    {B_0} coincides with {T_0} at joint 1 (l_0 = 0): ^{B_0}U_{B_1} is a rotation by q_1.
    """
    return transform(l_prev, 0.0, q)


# The recursions apply ^{B_{i-1}}U_{B_i} = [[c, -s, 0], [s, c, 0], [l s, l c, 1]]
# (c, s = cos q_i, sin q_i; l = l_{i-1}) in closed form: on 3-vectors these are a
# handful of multiplications, much cheaper than 3x3 numpy products in the FMUs'
# right-hand sides. tests/test_vdc_model.py checks them against chain_transform().


def velocity_through(c: float, s: float, l: float, v) -> tuple[float, float, float]:
    """^{B_{i-1}}U_{B_i}^T v: a velocity of {B_{i-1}} seen at {B_i} ((8) without the joint rate)."""
    a, b, w = v
    return (c * a + s * b + l * s * w, -s * a + c * b + l * c * w, w)


def force_through(c: float, s: float, l: float, f) -> tuple[float, float, float]:
    """^{B_{i-1}}U_{B_i} f: a force/moment at {B_i} seen at {B_{i-1}} ((12)-(13), (33))."""
    fx, fy, mz = f
    x, y = c * fx - s * fy, s * fx + c * fy
    return (x, y, l * y + mz)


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


def _solve_spd(A: list, b: list) -> list:
    """Solve A x = b for a small symmetric positive definite A given by its lower triangle (Cholesky)."""
    n = len(b)
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        Li, Ai = L[i], A[i]
        for j in range(i + 1):
            Lj = L[j]
            acc = Ai[j]
            for k in range(j):
                acc -= Li[k] * Lj[k]
            if i == j:
                if not acc > 0.0:
                    raise ValueError("joint-space inertia matrix is not positive definite")
                Li[i] = math.sqrt(acc)
            else:
                Li[j] = acc / Lj[j]
    y = [0.0] * n
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i][k] * y[k]
        y[i] = acc / L[i][i]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= L[k][i] * x[k]
        x[i] = acc / L[i][i]
    return x


class Chain:
    """The robot model of an open planar chain and its link-level algebra.

    Per-link vectors are numpy arrays of shape (n, 3) at the public methods; the
    right-hand-side kernels (``plant_rates``, ``observer_rates``) work on Python
    floats because that is several times faster for n of a few links.
    """

    def __init__(self, l, m, I, I_m, Fc, dq_c, g):
        self.l, self.m, self.I, self.I_m, self.Fc, self.dq_c = (
            np.array(x, dtype=float) for x in (l, m, I, I_m, Fc, dq_c))
        self.g = float(g)
        n = self.n = len(self.l)
        self.M = np.array([mass_matrix(self.m[i], self.l[i], self.I[i]) for i in range(n)])
        self.M_inv = np.linalg.inv(self.M)
        self.S = np.array([coriolis_factor(self.m[i], self.l[i]) for i in range(n)])
        # floats for the scalar kernels
        l, m, I = self.l.tolist(), self.m.tolist(), self.I.tolist()
        self._l_prev = [0.0] + l[:-1]
        self._m = m
        self._ml = [m[i] * l[i] for i in range(n)]
        self._J = [I[i] + m[i] * l[i] ** 2 for i in range(n)]      # M_B[2, 2]
        self._mI = [m[i] * I[i] for i in range(n)]                 # det of the (y, omega) block
        self._mg = [m[i] * self.g for i in range(n)]
        self._mgl = [m[i] * self.g * l[i] for i in range(n)]
        self._I_m = self.I_m.tolist()
        self._Fc = self.Fc.tolist()
        self._dq_c = self.dq_c.tolist()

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
        theta = np.cumsum(q)
        mg = self.m * self.g
        return np.stack([mg * np.sin(theta), mg * np.cos(theta), mg * self.l * np.cos(theta)], axis=1)

    def coriolis_times(self, omega, V) -> np.ndarray:
        """C_B,i(omega_i) V_i for all links, shape (n, 3): (47) written out."""
        omega, V = np.asarray(omega), np.asarray(V)
        m, ml = self.m, self.m * self.l
        return np.stack([-omega * (m * V[:, 1] + ml * V[:, 2]), omega * m * V[:, 0],
                         omega * ml * V[:, 0]], axis=1)

    def mass_times(self, x) -> np.ndarray:
        """M_B,i x_i for all links, shape (n, 3)."""
        return np.einsum("iab,ib->ia", self.M, x)

    # ------------------------------------------------------ recursions
    def _cs(self, q):
        return [(math.cos(qi), math.sin(qi)) for qi in q]

    def outward(self, q, rates, rates_dot=None, joint_rates=None):
        """The outward recursion (8) (joint rates qdot) or (30)-(31) (required rates qdot_r).

        ^{B_i}V = z_tau w_i + ^{B_{i-1}}U_{B_i}^T ^{B_{i-1}}V, ^{B_0}V = 0. (9)/(31),
        ^{T_i}V = ^{B_i}U_{T_i}^T ^{B_i}V, are folded into ^{B_{i-1}}U_{B_i} =
        ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i}, so (10)/(37) are the same recursion.
        With ``rates_dot`` also returns the time derivative
        d/dt ^{B_i}V = z_tau w_i' + U_i^T d/dt ^{B_{i-1}}V + (dU_i/dq_i)^T qdot_i ^{B_{i-1}}V,
        where ``joint_rates`` is the qdot_i that turns ^{B_{i-1}}U_{B_i}(q_i)
        (d/dq (U^T v) = (y, -x, 0) for U^T v = (x, y, w)).
        Returns V, shape (n, 3) (and dV/dt).
        """
        lp = self._l_prev
        v = (0.0, 0.0, 0.0)
        a = (0.0, 0.0, 0.0)
        V, A = [], []
        for i, (c, s) in enumerate(self._cs(q)):
            x, y, w = velocity_through(c, s, lp[i], v)
            if rates_dot is not None:
                ax, ay, aw = velocity_through(c, s, lp[i], a)
                r = joint_rates[i]
                a = (ax + r * y, ay - r * x, aw + rates_dot[i])
                A.append(a)
            v = (x, y, w + rates[i])
            V.append(v)
        if rates_dot is None:
            return np.array(V)
        return np.array(V), np.array(A)

    def backward(self, q, F_star) -> np.ndarray:
        """The backward recursion (12)-(13) for net forces F*, (33) for required ones.

        ^{B_i}F = ^{B_i}F* + ^{B_i}U_{T_i} ^{T_i}F with ^{T_i}F = ^{T_i}U_{B_{i+1}} ^{B_{i+1}}F,
        i.e. ^{B_i}F = ^{B_i}F* + ^{B_i}U_{B_{i+1}} ^{B_{i+1}}F, and ^{T_n}F = 0.
        Returns ^{B_i}F, shape (n, 3); ^{B_0}F = ^{B_0}U_{B_1} ^{B_1}F (13), (38c).
        """
        return np.array(self._backward(self._cs(q), np.asarray(F_star, dtype=float).tolist()))

    def _backward(self, cs, F_star):
        lp = self._l_prev
        n = self.n
        F = [None] * n
        nxt = None
        for i in range(n - 1, -1, -1):
            fx, fy, mz = F_star[i]
            if nxt is not None:
                c, s = cs[i + 1]
                tx, ty, tz = force_through(c, s, lp[i + 1], nxt)
                fx, fy, mz = fx + tx, fy + ty, mz + tz
            nxt = F[i] = (fx, fy, mz)
        return F

    # ------------------------------------------------- the plant's model
    def _dynamics(self, q, dq):
        """Outward pass for the plant: per link the Jacobian columns, V, d/dt V at qddot = 0 and
        the net force at qddot = 0; accumulates M(q) (lower triangle) and c(q, qdot) + g(q).

        With ^{B_i}V = J_i qdot (8), d/dt ^{B_i}V = J_i qddot + A0_i and (11),
        ^{B_i}F* = M_B,i J_i qddot + b_i with b_i = M_B,i A0_i + C_B,i(omega_i) V_i + G_B,i, and
        tau_a = sum_i J_i^T F*_i (the backward recursion (12)-(14) in closed form), so
        M(q) = sum_i J_i^T M_B,i J_i and c + g = sum_i J_i^T b_i. The angular components of
        the Jacobian columns are 1 (k <= i), of A0 zero.
        """
        n = self.n
        lp, m, ml, J, mg, mgl = self._l_prev, self._m, self._ml, self._J, self._mg, self._mgl
        Mq = [[0.0] * n for _ in range(n)]
        bias = [0.0] * n
        cols = []
        vx = vy = w = 0.0
        ax = ay = 0.0
        th = 0.0
        V, links = [], []
        for i in range(n):
            qi = q[i]
            c, s = math.cos(qi), math.sin(qi)
            ls, lc = lp[i] * s, lp[i] * c
            cols = [(c * jx + s * jy + ls, -s * jx + c * jy + lc) for jx, jy in cols]
            cols.append((0.0, 0.0))
            x = c * vx + s * vy + ls * w
            y = -s * vx + c * vy + lc * w
            d = dq[i]
            ax, ay = c * ax + s * ay + d * y, -s * ax + c * ay - d * x
            vx, vy, w = x, y, w + d
            th += qi
            ct, st = math.cos(th), math.sin(th)
            mi, mli, Ji = m[i], ml[i], J[i]
            bx = mi * ax - w * (mi * vy + mli * w) + mg[i] * st
            by = mi * ay + w * mi * vx + mg[i] * ct
            bz = mli * ay + w * mli * vx + mgl[i] * ct
            MJ = [(mi * jx, mi * jy + mli, mli * jy + Ji) for jx, jy in cols]
            for j in range(i + 1):
                jx, jy = cols[j]
                bias[j] += jx * bx + jy * by + bz
                row = Mq[j]
                for k in range(j + 1):
                    px, py, pz = MJ[k]
                    row[k] += jx * px + jy * py + pz
            V.append((vx, vy, w))
            links.append((cols, MJ, (ax, ay), (bx, by, bz)))
        return Mq, bias, V, links

    def joint_space_model(self, q, dq):
        """(M(q), c(q, qdot), g(q)) of the link-level model, as numpy arrays (see _dynamics)."""
        q, dq = np.asarray(q, dtype=float).tolist(), np.asarray(dq, dtype=float).tolist()
        Mq, bias, _, _ = self._dynamics(q, dq)
        _, g, _, _ = self._dynamics(q, [0.0] * self.n)
        Mq = np.array(Mq)
        Mq = np.tril(Mq) + np.tril(Mq, -1).T
        return Mq, np.array(bias) - np.array(g), np.array(g)

    def _acceleration(self, q, dq, tau, Mq, bias):
        """qddot from (15) with (14): (M(q) + I_m) qddot = tau - f_c(qdot) - c - g."""
        Im, Fc, dqc = self._I_m, self._Fc, self._dq_c
        for j in range(self.n):
            Mq[j][j] += Im[j]
        rhs = [tau[j] - Fc[j] * math.tanh(dq[j] / dqc[j]) - bias[j] for j in range(self.n)]
        return _solve_spd(Mq, rhs)

    def plant_rates(self, q, dq, tau):
        """(qddot, ^{B_i}V) for the plant's right-hand side; lists of floats."""
        Mq, bias, V, _ = self._dynamics(q, dq)
        return self._acceleration(q, dq, tau, Mq, bias), V

    def plant_signals(self, q, dq, tau) -> dict:
        """Everything the plant outputs at one instant, as numpy arrays.

        ``ddq``; link velocities ``V`` and accelerations ``dV``; the virtual sensors: net
        force/moment ``F_star`` (11) and joint actuation torques ``tau_a`` (12)-(14)
        (by the backward recursion, not the closed form used for qddot).
        """
        q, dq, tau = (np.asarray(x, dtype=float).tolist() for x in (q, dq, tau))
        Mq, bias, V, links = self._dynamics(q, dq)
        ddq = self._acceleration(q, dq, tau, Mq, bias)
        dV, F_star = [], []
        total = 0.0
        for i, (cols, MJ, (ax, ay), (bx, by, bz)) in enumerate(links):
            total += ddq[i]
            dx, dy = ax, ay
            fx, fy, fz = bx, by, bz
            for k in range(i + 1):
                jx, jy = cols[k]
                px, py, pz = MJ[k]
                a = ddq[k]
                dx += jx * a
                dy += jy * a
                fx += px * a
                fy += py * a
                fz += pz * a
            dV.append((dx, dy, total))
            F_star.append((fx, fy, fz))
        F = self._backward(self._cs(q), F_star)
        return {"ddq": np.array(ddq), "V": np.array(V), "dV": np.array(dV),
                "F_star": np.array(F_star), "tau_a": np.array([f[2] for f in F])}

    # ------------------------------------------------------ observers
    def joint_observer_gain(self, ell) -> np.ndarray:
        """L_i = ell_i + I_m,i^-1, set before (26)."""
        return np.asarray(ell, dtype=float) + 1.0 / self.I_m

    def minv_times(self, x) -> np.ndarray:
        """M_B,i^-1 x_i for all links, shape (n, 3)."""
        return np.einsum("iab,ib->ia", self.M_inv, x)

    def observer_rates(self, x, q, tau, tau_a, F_star, P, G, L, ell, L_B):
        """Right-hand side of the joint observers (25) and the link observers (17), lists of floats.

        State x = [q_hat (n), z (n), P_hat (3n), Z (3n)], per link (x, y, phi) / (x, y, omega);
        inputs held over the step: q, tau, tau_a (n), F_star, P, G (3n; G_B from the measured q).
        Returns (dx/dt, qdot_hat, V_hat).
        """
        n = self.n
        Im, Fc, dqc = self._I_m, self._Fc, self._dq_c
        out = [0.0] * (8 * n)
        dq_hat = [0.0] * n
        for i in range(n):
            e = x[i] - q[i]
            v = x[n + i] - L[i] * e                                            # (25a)
            dq_hat[i] = v
            out[i] = v
            out[n + i] = (tau[i] - tau_a[i] - Fc[i] * math.tanh(v / dqc[i]) - ell[i] * e) / Im[i]  # (25b)
        V_hat = self._link_observer_velocity(x, P, L_B)
        m, ml, J, mI = self._m, self._ml, self._J, self._mI
        p, zo = 2 * n, 5 * n
        for i in range(n):
            vx, vy, w = V_hat[i]
            k = 3 * i
            out[p + k], out[p + k + 1], out[p + k + 2] = vx, vy, w                    # (17a)
            mi, mli = m[i], ml[i]
            # F* - C_B(omega_hat) V_hat - G_B, then M_B^-1 (17b)
            rx = F_star[k] + w * (mi * vy + mli * w) - G[k]
            ry = F_star[k + 1] - w * mi * vx - G[k + 1]
            rz = F_star[k + 2] - w * mli * vx - G[k + 2]
            out[zo + k] = rx / mi
            out[zo + k + 1] = (J[i] * ry - mli * rz) / mI[i]
            out[zo + k + 2] = (mi * rz - mli * ry) / mI[i]
        return out, dq_hat, V_hat

    def _link_observer_velocity(self, x, P, L_B):
        """^{B_i}V_hat = Z_i - M_B^-1 L_B (P_hat_i - P_i), the right side of (17a); list of 3-tuples.

        M_B of (47) is block diagonal: x | (y, omega) with det m I of the 2x2 block.
        """
        n = self.n
        m, ml, J, mI = self._m, self._ml, self._J, self._mI
        p, zo = 2 * n, 5 * n
        V_hat = []
        for i in range(n):
            k = 3 * i
            ex = L_B[i] * (x[p + k] - P[k])
            ey = L_B[i] * (x[p + k + 1] - P[k + 1])
            ez = L_B[i] * (x[p + k + 2] - P[k + 2])
            V_hat.append((x[zo + k] - ex / m[i],
                          x[zo + k + 1] - (J[i] * ey - ml[i] * ez) / mI[i],
                          x[zo + k + 2] - (m[i] * ez - ml[i] * ey) / mI[i]))
        return V_hat

    def observer_outputs(self, x, q, P, L, L_B):
        """(q_hat, qdot_hat (25a), V_hat (17a)) as numpy arrays from the observer state."""
        n = self.n
        x = np.asarray(x, dtype=float).tolist()
        q = np.asarray(q, dtype=float).tolist()
        q_hat = x[:n]
        dq_hat = [x[n + i] - L[i] * (x[i] - q[i]) for i in range(n)]
        V_hat = self._link_observer_velocity(x, np.asarray(P, dtype=float).ravel().tolist(), L_B)
        return np.array(q_hat), np.array(dq_hat), np.array(V_hat)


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
    """
    q, q_hat, dq_hat, q_d, dq_d, ddq_d = (np.asarray(x, dtype=float)
                                          for x in (q, q_hat, dq_hat, q_d, dq_d, ddq_d))
    V_hat = np.asarray(V_hat, dtype=float)
    lam, K_B, k = (np.asarray(x, dtype=float) for x in (lam, K_B, k))
    dq_r = dq_d + lam * (q_d - q_hat)                                          # (29)
    ddq_r = ddq_d + lam * (dq_d - dq_hat)
    V_r, dV_r = chain.outward(q, dq_r, ddq_r, dq_hat)                            # (30), (31)
    F_r_star = (chain.mass_times(dV_r) + chain.coriolis_times(V_hat[:, 2], V_r)
                + chain.gravity(q) + K_B[:, None] * (V_r - V_hat))                # (32)
    F_r = chain.backward(q, F_r_star)                                          # (33)
    tau_a_r = F_r[:, 2].copy()                                                 # (38a)
    tau = chain.I_m * ddq_r + chain.friction(dq_r) + tau_a_r + k * (dq_r - dq_hat)  # (38b)
    return ControlOutput(tau, dq_r, ddq_r, V_r, dV_r, F_r_star, F_r, tau_a_r)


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
