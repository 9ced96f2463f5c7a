"""Discrete LQR gain in 60-digit decimal arithmetic, so its bits do not depend on the machine.

numpy's and scipy's matrix routines call the machine's BLAS and LAPACK, whose kernels (chosen per CPU
at run time) sum in different orders: the acrobot's gain computed with them differed in its last 17 bits
between OpenBLAS's SkylakeX (AVX-512) and Haswell or Zen (AVX2) kernels, and so did at least one of 300
paper-scale acrobot histories between an AVX-512 and an AVX2 machine. Here every
operation is Python's software :mod:`decimal` on the exact values of the float64 inputs, and the result
is rounded to float64 once, so any machine gives the same bits (tested under several OpenBLAS core types).
The matrices are small (the acrobot: 4 states, 1 input); the gain takes about 12 ms (scipy: 0.6 ms), so
the default acrobot policy computes it once per process.
"""

import math
from decimal import Decimal, DecimalException, localcontext

import numpy as np

_DIGITS = 60
_TOLERANCE = Decimal(10) ** -45    # the Riccati doubling stops when an iteration changes P by less (relative)
_MAX_DOUBLINGS = 200


def _mat(x):
    return [[Decimal(float(v)) for v in row] for row in np.atleast_2d(np.asarray(x, dtype=np.float64))]


def _zeros(n, m):
    return [[Decimal(0)] * m for _ in range(n)]


def _eye(n):
    return [[Decimal(int(i == j)) for j in range(n)] for i in range(n)]


def _add(x, y, sign=1):
    return [[a + sign * b for a, b in zip(rx, ry)] for rx, ry in zip(x, y)]


def _mul(x, y):
    cols = list(zip(*y))
    return [[sum((a * b for a, b in zip(row, col)), Decimal(0)) for col in cols] for row in x]


def _t(x):
    return [list(col) for col in zip(*x)]


def _scale(x, c):
    return [[a * c for a in row] for row in x]


def _solve(x, y):
    """x^-1 y by Gauss-Jordan elimination with partial pivoting."""
    n = len(x)
    aug = [list(rx) + list(ry) for rx, ry in zip(x, y)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(aug[r][c]))
        if aug[p][c] == 0:
            raise ValueError("lqrd_gain: singular matrix (is the plant stabilisable and R positive definite?)")
        aug[c], aug[p] = aug[p], aug[c]
        pivot = aug[c][c]
        aug[c] = [v / pivot for v in aug[c]]
        for r in range(n):
            if r != c and aug[r][c] != 0:
                f = aug[r][c]
                aug[r] = [v - f * w for v, w in zip(aug[r], aug[c])]
    return [row[n:] for row in aug]


def _norm(x):
    return max(sum(abs(a) for a in row) for row in x)


def _expm(x):
    """exp(x): scaling and squaring with the Taylor series, to far below float64's precision."""
    n = len(x)
    squarings = 0
    norm = _norm(x)
    while norm > Decimal("0.5"):
        norm /= 2
        squarings += 1
    x = _scale(x, Decimal(1) / Decimal(2) ** squarings)
    result, term, k = _eye(n), _eye(n), 1
    while True:
        term = _scale(_mul(term, x), Decimal(1) / k)
        if _norm(term) < Decimal(10) ** -(_DIGITS - 2):
            break
        result = _add(result, term)
        k += 1
    for _ in range(squarings):
        result = _mul(result, result)
    return result


def _dare(a, b, q, r, n_cross):
    """Stabilising P of the discrete Riccati equation with cross term N, by the doubling algorithm.

    P = A'PA - (A'PB + N)(R + B'PB)^-1 (B'PA + N') + Q. The cross term is removed first
    (A <- A - B R^-1 N', Q <- Q - N R^-1 N'); then with G = B R^-1 B' and H = Q, each doubling
    (W = I + G H) takes A <- A W^-1 A, G <- G + A W^-1 G A', H <- H + A' H W^-1 A, and H converges
    quadratically to P.
    """
    n = len(a)
    r_inv_nt = _solve(r, _t(n_cross))
    a = _add(a, _mul(b, r_inv_nt), -1)
    h = _add(q, _mul(n_cross, r_inv_nt), -1)
    g = _mul(b, _solve(r, _t(b)))
    for _ in range(_MAX_DOUBLINGS):
        w = _add(_eye(n), _mul(g, h))
        w_inv_a = _solve(w, a)                     # W^-1 A
        w_inv_g = _solve(w, g)                     # W^-1 G
        h_next = _add(h, _mul(_mul(_t(a), h), w_inv_a))
        g = _add(g, _mul(_mul(a, w_inv_g), _t(a)))
        a = _mul(a, w_inv_a)
        change = _norm(_add(h_next, h, -1))
        h = h_next
        if change <= _TOLERANCE * _norm(h):
            return h
    raise ValueError("lqrd_gain: the Riccati iteration did not converge (is the plant stabilisable?)")


def lqrd_gain(a, b, q, r, dt):
    """Discrete LQR gain K (u = -K x) for a continuous plant sampled with zero-order hold every ``dt`` s.

    As MATLAB's ``lqrd``: the discrete plant is the ZOH map and the discrete cost is the continuous
    cost integrated over one sample, which adds a state-input cross term N. Van Loan's block
    exponential of [[-Az', C], [0, Az]] dt (Az = [[A, B], [0, 0]], C = blockdiag(Q, R)) gives the ZOH
    map Phi and [[Qd, N], [N', Rd]] = Phi' E12; then the discrete Riccati equation (:func:`_dare`) and
    K = (Rd + Bd' P Bd)^-1 (Bd' P Ad + N'). Returns a float64 ``(m, n)`` array.
    """
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    n, m = b.shape
    if a.shape != (n, n) or np.shape(q) != (n, n) or np.atleast_2d(r).shape != (m, m):
        raise ValueError(f"lqrd_gain: A {a.shape}, B {b.shape}, Q {np.shape(q)} and R {np.shape(r)} do not fit "
                         f"{n} states and {m} inputs")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"lqrd_gain: the sample time must be a positive number of seconds, got {dt!r}")
    if not all(np.isfinite(x).all() for x in (a, b, q, r)):
        raise ValueError("lqrd_gain: A, B, Q and R must be finite")
    with localcontext() as ctx:
        ctx.prec = _DIGITS
        az = _zeros(n + m, n + m)
        for i, row in enumerate(_mat(a)):
            az[i][:n] = row
        for i, row in enumerate(_mat(b)):
            az[i][n:] = row
        cost = _zeros(n + m, n + m)
        for i, row in enumerate(_mat(q)):
            cost[i][:n] = row
        for i, row in enumerate(_mat(r)):
            cost[n + i][n:] = row
        step = Decimal(float(dt))
        top = [[-v * step for v in row] + [c * step for c in crow] for row, crow in zip(_t(az), cost)]
        bottom = [[Decimal(0)] * (n + m) + [v * step for v in row] for row in az]
        e = _expm(top + bottom)
        phi = [row[n + m:] for row in e[n + m:]]
        w = _mul(_t(phi), [row[n + m:] for row in e[:n + m]])
        ad, bd = [row[:n] for row in phi[:n]], [row[n:] for row in phi[:n]]
        qd, nd, rd = [row[:n] for row in w[:n]], [row[n:] for row in w[:n]], [row[n:] for row in w[n:]]
        try:
            p = _dare(ad, bd, qd, rd, nd)
            bt_p = _mul(_t(bd), p)
            k = _solve(_add(rd, _mul(bt_p, bd)), _add(_mul(bt_p, ad), _t(nd)))
        except DecimalException as exc:  # the doubling diverges when no gain stabilises the plant
            raise ValueError(f"lqrd_gain: the Riccati iteration diverged ({type(exc).__name__}); "
                             "is the plant stabilisable?") from exc
        return np.array([[float(v) for v in row] for row in k])
