"""What the VDC observers can compute from the measured joint angles (Assumption 4.1 grants q
and tau only): the link "positions" ^{B_i}P that the link observer (17a) compares with.

(17a) needs ^{B_i}P with d/dt ^{B_i}P = ^{B_i}V (section 2.1). Its angular component is a
function of q: the absolute link angle theta_i = q_1 + ... + q_i. Its linear components are
not: the body-frame velocity of joint i, v_i = R(theta_i)^T d/dt p_i (p_i the position of joint
i, the origin of {B_i}, in the base frame {B_0}), is not the derivative of any function of q
(d(R^T dp) != 0). What is a function of the measured *path* is the line integral

    ^{B_i}P_lin(t) = integral_0^t R(theta_i)^T dp_i,

so the observer accumulates it from the joint angles it is given, chord by chord: between two
evaluations q_a -> q_b, R(theta_bar_i)^T (p_i(q_b) - p_i(q_a)) with theta_bar_i the mean of the
two absolute angles (the midpoint rule along the chord: third order in |q_b - q_a| per chord,
so second order in the step over a run; :class:`LinkPositions`). The angular component is
exact. The plant's ^{B_i}P output (the integral of the true V) is the limit as the step goes
to zero; it stays an evaluation-only output.

The authors' Simulink model (lassipau/VDC-observer-simulation, ``LinksVDCR1.slx``) uses a
function of q instead: P_2 = (sin q_1, cos q_1, q_1 + q_2) for link 2 (l_1 = 1) and only the
angle q_1 for link 1 (:func:`authors_link_positions`, generalized to n links). Its linear
derivative is l_1 q_1' (cos q_1, -sin q_1), the true one l_1 q_1' (sin q_2, cos q_2): the right
length, the wrong direction. The authors' link-2 observer then recomputes its linear outputs
from q and the link-1 observer's angular rate; fed to (17) and to the controller as they
stand, these positions leave the tracking error at 5e-2 rad (measured on a continuous-time
closed loop of section 7's models, t >= 1 s, with the plant's true F* and tau_a), against
1.3e-4 with the exact integral (README.md, "What the VDC observers are given").

Lists of floats, standard library only: this runs inside the observer FMU.
"""
from __future__ import annotations

import math


def joint_positions(l, q) -> tuple[list, list, list]:
    """(x_i, y_i, theta_i): the origin of {B_i} (joint i) in {B_0}, and the absolute angle of link i."""
    x, y, th = 0.0, 0.0, 0.0
    xs, ys, ths = [], [], []
    for li, qi in zip(l, q):
        th += qi
        xs.append(x)
        ys.append(y)
        ths.append(th)
        x += li * math.cos(th)
        y += li * math.sin(th)
    return xs, ys, ths


def _moved(l, start, P, q) -> tuple[tuple, tuple]:
    """(joint_positions(l, q), ^{B_i}P moved from P along the chord from the joint positions
    ``start`` to those of q): R(theta_bar)^T (p_b - p_a) for the linear components, with
    theta_bar the mean of the two absolute angles. One loop over the links (measured: a third
    cheaper than the positions, the chord and the sums as five passes)."""
    cos, sin = math.cos, math.sin
    x = y = th = 0.0
    xs, ys, ths, Px, Py, Pphi = [], [], [], [], [], []
    for li, qi, xa, ya, ta, px, py, pphi in zip(l, q, *start, *P):
        th += qi
        xs.append(x)
        ys.append(y)
        ths.append(th)
        mid = 0.5 * (ta + th)
        c, s = cos(mid), sin(mid)
        ex, ey = x - xa, y - ya
        Px.append(px + (c * ex + s * ey))           # R(theta_bar)^T (p_b - p_a)
        Py.append(py + (-s * ex + c * ey))
        Pphi.append(pphi + (th - ta))
        x += li * cos(th)
        y += li * sin(th)
    return (xs, ys, ths), (Px, Py, Pphi)


def position_change(l, q_a, q_b) -> tuple[list, list, list]:
    """The change of ^{B_i}P (x, y, angle per link) along the chord q_a -> q_b (module docstring)."""
    zero = [0.0] * len(l)
    return _moved(l, joint_positions(l, q_a), (zero, zero, zero), q_b)[1]


class LinkPositions:
    """^{B_i}P accumulated from the measured joint angles (module docstring).

    ``at(q)`` is P at joint angles q reached from the last committed point along the chord;
    ``commit(q)`` makes q the new starting point. The FMU evaluates ``at`` for the ends of each
    step and commits the step's end point, so P is continuous in time whatever the master's
    hold does with q (a zero-order hold's jump is one chord). The last point asked for is
    remembered: committing it, or asking for the committed point, computes nothing.
    """

    def __init__(self, l, q0):
        self.l = list(l)
        n = len(self.l)
        self.q = list(q0)
        self._joints = joint_positions(self.l, self.q)
        self.P = ([0.0] * n, [0.0] * n, list(self._joints[2]))   # ^{B_i}P(0) = (0, 0, theta_i)
        self._asked = None   # (q, joint_positions(q), P(q)) of the last at()

    def at(self, q) -> tuple[list, list, list]:
        if q == self.q:
            return self.P
        asked = self._asked
        if asked is not None and asked[0] == q:
            return asked[2]
        joints, P = _moved(self.l, self._joints, self.P, q)
        self._asked = (list(q), joints, P)
        return P

    def commit(self, q) -> None:
        if q != self.q:
            self.at(q)                    # leaves (q, its joint positions, P(q)) in _asked
            self.q, self._joints, self.P = self._asked

    def step(self, q, end) -> tuple[tuple, tuple]:
        """(P at q, P at end) for a step from q to end, end committed: ``commit(q)``,
        ``at(end)``, ``commit(end)`` in one call, the same chords (measured in the observer's
        step: 0.7 us less than the three calls at n = 2)."""
        if q != self.q:
            self.commit(q)                # a zero-order hold's jump: one chord
        P = self.P
        if end == q:
            return P, P
        joints, P_end = _moved(self.l, self._joints, P, end)
        self.q, self._joints, self.P = list(end), joints, P_end
        self._asked = None                # (at()'s memo was from the old starting point)
        return P, P_end


def authors_link_positions(l, q) -> tuple[list, list, list]:
    """The authors' stand-in for ^{B_i}P (module docstring): (sum_{k<i} l_k sin theta_k,
    sum_{k<i} l_k cos theta_k, theta_i); for 2 links with l_1 = 1, P_2 = (sin q_1, cos q_1, q_1 + q_2)."""
    _, _, th = joint_positions(l, q)
    xs, ys = [], []
    sx = sy = 0.0
    for li, t in zip(l, th):
        xs.append(sx)
        ys.append(sy)
        sx += li * math.sin(t)
        sy += li * math.cos(t)
    return xs, ys, th
