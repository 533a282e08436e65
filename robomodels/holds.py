"""How an input is approximated over a communication step [t_k, t_k + H]: one definition for
the FMUs, the master and the theory.

**The FMI 2 input polynomial** (FMI 2.0 section 4.2.1, ``fmi2SetRealInputDerivatives``): an
FMU that can interpolate its inputs is given, before fmi2DoStep, the value u_k of an input at
t_k and its derivatives u'_k, u''_k; over the step it uses

    u(t_k + w) = u_k + w (u'_k + w u''_k / 2)                       (:func:`taylor`)

(written in this nested form everywhere, so that the FMUs and the study's own loop compute the
same bits). Without derivatives the input is held: u(t_k + w) = u_k.

**The master's holds** (:data:`HOLDS`): how the master turns the samples of a source output
y_j = y(t_j) into that polynomial. A hold seen by one connection is a :class:`Signal`: sample
*nodes* (in steps relative to t_k: 1 is y(t_k + H), available when the source has already
stepped, 0 is y_k, -1 is y_{k-1}, ...) and per derivative order d the *weights* w_d of

    u^(d)(t_k) = (sum_i w_d[i] y(t_k + nodes[i] H)) / H^d,

the derivatives of the polynomial through those samples at t_k. :func:`signal_of` names the
signal a connection sees under a hold:

* ``zero-order``: u = y held; ``start`` (y_k, the source had not stepped) or ``end`` (y_{k+1},
  gauss-seidel when the source stepped first);
* ``extrapolate`` (``extrapolate``): the line through y_k and y_{k-1}, what a digital controller
  can compute from its own past samples; ``extrapolate-2`` (``extrapolate-2``): the parabola
  through y_k, y_{k-1}, y_{k-2};
* ``interpolate`` (``interpolate``): the line through y_k and y_{k+1}, exact linear
  interpolation over the step; needs the source to have stepped first (gauss-seidel);
* ``output-derivatives`` (``taylor``): y_k and the source's own derivative y'(t_k)
  (fmi2GetRealOutputDerivatives, OMSimulator's approach); for a plant's q that derivative is
  the true velocity q', the very signal a velocity observer exists to estimate.

Before enough samples exist (the first steps of a run) the history holds the initial sample,
as if the signal had been constant before t0.

**The theory** (:func:`measurement_error`, :func:`step_integrals`, :func:`quasi_steady_bias`):
under the motion q(t_k + s) = q_k + v s + a s^2/2 the error e(s) = u(s) - q(t_k + s) of each
signal is a polynomial in s whose coefficients are linear in (v, a):

    start e = -v s - a s^2/2             end e = v (H - s) + a (H^2 - s^2)/2
    interpolate e = a s (H - s)/2        extrapolate e = -a s (H + s)/2
    taylor e = -a s^2/2                  extrapolate-2 e = 0 (its error is O(H^3 q'''))

An observer whose linear error E obeys E' = F E + K e(s) over the step (the measurement error
forcing it through the gain K) reaches, under exact integration, the quasi-steady bias
C E = beta_v q' + beta_a q'' at the communication points (:func:`quasi_steady_bias`). Every
first-order hold reproduces a linear motion exactly, so its beta_v is 0 and the bias is
second order in H (beta_a = O(H^2)); the zero-order holds leave beta_v = O(H).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HOLDS = ("zero-order", "extrapolate", "extrapolate-2", "interpolate", "output-derivatives")
DEFAULT_HOLD = "zero-order"
MAX_INPUT_ORDER = 2          # the input derivatives an FMU takes (orders 1 and 2)


@dataclass(frozen=True)
class Signal:
    """What one input sees over a step (module docstring): sample nodes and, per derivative
    order 0, 1, ..., the weights over those nodes; ``exact_orders`` derivatives taken from the
    source's own output derivatives instead (``taylor``)."""

    name: str
    nodes: tuple[int, ...]
    weights: tuple[tuple[float, ...], ...]
    exact_orders: int = 0

    @property
    def order(self) -> int:
        """The highest input derivative the signal sets (0: a zero-order hold)."""
        return max(len(self.weights) - 1, self.exact_orders)

    @property
    def needs_next_sample(self) -> bool:
        return 1 in self.nodes

    @property
    def depth(self) -> int:
        """How many past samples (y_k, y_{k-1}, ...) the signal reads."""
        past = [n for n in self.nodes if n <= 0]
        return 1 - min(past) if past else 0


SIGNALS = {s.name: s for s in (
    Signal("start", (0,), ((1.0,),)),
    Signal("end", (1,), ((1.0,),)),
    Signal("extrapolate", (0, -1), ((1.0, 0.0), (1.0, -1.0))),
    # the parabola through y_k, y_{k-1}, y_{k-2}: u' = (3 y_k - 4 y_{k-1} + y_{k-2}) / 2H,
    # u'' = (y_k - 2 y_{k-1} + y_{k-2}) / H^2
    Signal("extrapolate-2", (0, -1, -2), ((1.0, 0.0, 0.0), (1.5, -2.0, 0.5), (1.0, -2.0, 1.0))),
    Signal("interpolate", (1, 0), ((0.0, 1.0), (1.0, -1.0))),
    Signal("taylor", (0,), ((1.0,),), exact_orders=1),
)}


def check_signal(signal: str, integrator: str) -> None:
    """A signal of :data:`SIGNALS` and an integrator of :data:`robomodels.integrate.METHODS`
    (raises ModelError): the arguments of the observers' hold-bias functions."""
    from .errors import require
    from .integrate import check_method

    require(signal in SIGNALS, f"hold signal = {signal!r}: expected one of {', '.join(SIGNALS)}")
    check_method(integrator)


def check_hold(hold: str) -> str:
    if hold not in HOLDS:
        raise ValueError(f"hold {hold!r}: expected one of {', '.join(HOLDS)}")
    return hold


def signal_of(hold: str, source_stepped: bool) -> Signal:
    """The signal a connection sees under ``hold`` when its source has (``source_stepped``) or
    has not yet stepped to t_k + H before the target steps. ``interpolate`` without the new
    sample is a ValueError (the coupling algorithm decides what to do about it)."""
    check_hold(hold)
    if hold == "zero-order":
        return SIGNALS["end" if source_stepped else "start"]
    if hold == "interpolate":
        if not source_stepped:
            raise ValueError("interpolate needs the source's sample at t_k + H")
        return SIGNALS["interpolate"]
    return SIGNALS[{"output-derivatives": "taylor"}.get(hold, hold)]


def taylor(u: float, d1: float, d2: float, w: float) -> float:
    """u(t_k + w) = u + w (d1 + w d2 / 2): the FMI 2 input polynomial (module docstring)."""
    return u + w * (d1 + w * (0.5 * d2))


def taylor_of(u: list[float], d1: list[float], half_d2: list[float], w: float) -> list[float]:
    """:func:`taylor` of every element, with the halved second derivatives 0.5 d2 given (the
    same operations, hence the same bits)."""
    return [a + w * (b + w * c) for a, b, c in zip(u, d1, half_d2)]


# ------------------------------------------------------------------------ theory
def measurement_error(signal: Signal | str, H: float) -> np.ndarray:
    """e(s) = u(s) - q(t_k + s) for q = q_k + v s + a s^2/2 (+ j s^3/6): the matrix E with
    e(s) = sum_m s^m (E[m] . (v, a, j)), m = 0..3, computed from the signal's own weights."""
    signal = SIGNALS[signal] if isinstance(signal, str) else signal
    E = np.zeros((4, 3))
    # the true motion's Taylor coefficients: q(s) - q_k = v s + a s^2/2 + j s^3/6
    E[1, 0], E[2, 1], E[3, 2] = -1.0, -0.5, -1.0 / 6.0
    samples = np.array([[n * H, (n * H) ** 2 / 2, (n * H) ** 3 / 6] for n in signal.nodes])  # y_n - q_k
    for d, weights in enumerate(signal.weights):
        derivative = np.asarray(weights) @ samples / H ** d          # u^(d)(t_k) - (q_k if d = 0)
        E[d] += derivative / math.factorial(d)
    for d in range(1, signal.exact_orders + 1):                      # exact derivatives of q
        E[d, d - 1] += 1.0 / math.factorial(d)
    return E


def step_integrals(F: np.ndarray, H: float, count: int) -> list[np.ndarray]:
    """[e^{FH}, J_0, ..., J_{count-2}] with J_m = int_0^H e^{F(H-s)} s^m / m! ds, from one
    exponential of a block matrix (d/ds of the blocks of [[F, I, 0..], [0, 0, I, ..], ...] gives
    the iterated integrals)."""
    from scipy.linalg import expm   # never runs inside an FMU

    F = np.atleast_2d(np.asarray(F, dtype=float))
    n = len(F)
    M = np.zeros((count * n, count * n))
    M[:n, :n] = F
    for b in range(count - 1):
        M[b * n:(b + 1) * n, (b + 1) * n:(b + 2) * n] = np.eye(n)
    E = expm(M * H)
    return [E[:n, b * n:(b + 1) * n] for b in range(count)]


def quasi_steady_bias(F, K, C, H: float, signal: Signal | str, integrator: str = "rk4",
                      image=None) -> tuple[float, float]:
    """(beta_v, beta_a) of the bias C E = beta_v q' + beta_a q'' at the communication points of
    E' = F E + K e(s) (module docstring), E = x_hat - T x the observer's error.

    Exact integration (``rk4``): per step E_{k+1} = Phi E_k + g_v v_k + g_a a with Phi = e^{FH}
    and g = sum_m m! J_m K E[m] (:func:`step_integrals`, :func:`measurement_error`).
    Forward Euler (one step reads the input at t_k only): Phi = I + H F, g = H K e(0), and the
    step's own truncation of the true motion adds -(H^2/2) image a to g_a, where ``image`` is
    the derivative of T x per unit q' (so that (T x)'' = image q'' + ...: (1, 0) for an error in
    (q, q'), N for the reduced-order observer's w = N q + q'; the jerk is left out).
    With v_{k+1} = v_k + a H the quasi-steady E_k = B_v v_k + B_a a solves (I - Phi) B_v = g_v,
    (I - Phi) B_a = g_a - H B_v.
    """
    F = np.atleast_2d(np.asarray(F, dtype=float))
    K = np.asarray(K, dtype=float).reshape(len(F))
    C = np.asarray(C, dtype=float).reshape(len(F))
    E = measurement_error(signal, H)
    if integrator == "euler":
        Phi = np.eye(len(F)) + H * F
        g = [H * K * E[0, d] for d in range(2)]
        g[1] = g[1] - 0.5 * H * H * np.asarray(image, dtype=float).reshape(len(F))
    else:
        Phi, *J = step_integrals(F, H, 5)
        g = [sum(math.factorial(m) * (J[m] @ K) * E[m, d] for m in range(4)) for d in range(2)]
    A = np.eye(len(F)) - Phi
    B_v = np.linalg.solve(A, g[0])
    B_a = np.linalg.solve(A, g[1] - H * B_v)
    return float(C @ B_v), float(C @ B_a)


def euler_view(signal: Signal | str) -> str:
    """What a forward-Euler observer sees of a signal: one step evaluates the input at t_k
    only, so every signal whose value at t_k is y_k acts as ``start`` and only ``end`` differs."""
    signal = SIGNALS[signal] if isinstance(signal, str) else signal
    return "end" if signal.name == "end" else "start"
