"""Branch-free exp, sin, cos and tanh that LLVM vectorises (the ``vector`` maths of the kernels).

The pip llvmlite has no SVML, so ``math.exp`` in a numba loop is a scalar libm
call and the loop stays scalar. These functions use only IEEE +, -, *, min,
max, integer +, -, shifts and bit casts between float64 and int64, so a loop
over episodes that calls them compiles to SIMD code; the same function
called on one number (a batch of 1, the ROS simulator and controller, or its
``.py_func`` in plain Python) performs the same IEEE operations in the same
order and gives the same bits (numba emits no fused multiply-adds without
``fastmath``).

Accuracy against glibc's libm, measured by ``tests/test_vector_kernels.py``
over millions of arguments in the ranges the plants and policies use:
:func:`vexp` within 1 ulp on [-745, 709.78] (exactly 1 at 0, 0 below about
-745.13), :func:`vsin` and :func:`vcos` within 2 ulp for |x| <= 2**19 pi/2
(Cody-Waite reduction by pi/2 in three parts, fdlibm's kernel polynomials
on [-pi/4, pi/4]); larger arguments lose accuracy (the plants never use
them); :func:`vtanh` within 4 ulp from 1e-300 to 800 in magnitude (x
itself below 1e-9, +-1 beyond about 19.1). They are a different, equally valid definition of the maths from
libm: results of the ``vector`` kernels are not the bits of the ``libm``
ones (see ``docs/kernels.md``).
"""

# numba caches each kernel by its own file: the kernels that inline these (rollout.py, plants.py,
# policies.py) keep their old cached code after an edit here. Delete core/__pycache__/*.nbi, *.nbc.
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

_INV_LN2 = 1.4426950408889634                # 1 / ln 2
_LN2_HI = 6.93147180369123816490e-01         # ln 2, upper 32 bits: k * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10
_SHIFT = 6755399441055744.0                  # 1.5 * 2**52: x + _SHIFT - _SHIFT rounds x to an integer
_EXP_MIN = -746.0                            # below: exp underflows to 0
_EXP_MAX = 709.78                            # above: overflow (clamped; the kernels never get there)
_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00         # pi/2 in three 33-bit parts (fdlibm)
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624871116645580e-21
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@intrinsic
def bits_as_float(typingctx, bits):
    """The float64 whose IEEE bit pattern is the int64 ``bits`` (an LLVM bitcast: free, vectorisable)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@intrinsic
def float_as_bits(typingctx, x):
    """The int64 whose bits are the IEEE pattern of the float64 ``x`` (an LLVM bitcast)."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


_SHIFT_BITS = int(np.float64(_SHIFT).view(np.int64))


@njit(cache=True, inline="always")
def whole_to_int(kf):
    """``np.int64(kf)`` for a whole float64 |kf| < 2**51, without a float-to-int conversion.

    kf + 1.5 * 2**52 is exact (the ulp there is 1), and its bits are those of 1.5 * 2**52 plus kf.
    x86 has packed float64-to-int64 conversions only with AVX-512DQ; on AVX2 LLVM converts lane by
    lane, which a bit cast and an integer subtraction avoid (the same integer, so the same results).
    """
    return float_as_bits(kf + _SHIFT) - _SHIFT_BITS


@njit(cache=True, inline="always")
def pow2(k):
    """2**k as a float64 for an integer -1022 <= k <= 1023 (exact)."""
    return bits_as_float((np.int64(k) + 1023) << 52)


@njit(cache=True, error_model="numpy", inline="always")
def _reduce_ln2(x):
    """Cody-Waite: ``(k, r)`` with x = k ln 2 + r, |r| <= ln 2 / 2, k a whole float."""
    kf = (x * _INV_LN2 + _SHIFT) - _SHIFT
    return kf, (x - kf * _LN2_HI) - kf * _LN2_LO


@njit(cache=True, error_model="numpy", inline="always")
def _taylor_tail(r):
    """1/2 + r/6 + ... + r**11/13!, by Horner: e**r = 1 + r (1 + r tail(r)) to degree 13."""
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    return p


@njit(cache=True, error_model="numpy", inline="always")
def vexp(x):
    """e**x within 1 ulp of libm; branch-free.

    x = k ln 2 + r, |r| <= ln 2 / 2 (Cody-Waite), e**r by its Taylor
    polynomial of degree 13 (truncation below 1e-17 relative), scaled by
    2**k as two exact powers of two so that results down to the subnormals
    round once.
    """
    x = min(max(x, _EXP_MIN), _EXP_MAX)
    kf, r = _reduce_ln2(x)
    p = _taylor_tail(r)
    p = p * r + 1.0
    p = p * r + 1.0
    k = whole_to_int(kf)
    half = k >> 1
    return p * pow2(half) * pow2(k - half)


@njit(cache=True, error_model="numpy", inline="always")
def _reduce(x):
    """(r, quadrant) with x = quadrant pi/2 + r, |r| <= about pi/4, quadrant in 0..3."""
    kf = (x * _TWO_OVER_PI + _SHIFT) - _SHIFT
    r = ((x - kf * _PIO2_1) - kf * _PIO2_2) - kf * _PIO2_3
    return r, whole_to_int(kf) & 3


@njit(cache=True, error_model="numpy", inline="always")
def _sin_kernel(r):
    z = r * r
    return r + z * r * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))


@njit(cache=True, error_model="numpy", inline="always")
def _cos_kernel(r):
    z = r * r
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * (z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))))


@njit(cache=True, error_model="numpy", inline="always")
def vsin(x):
    """sin x (x in rad) within 2 ulp of libm for |x| <= 2**19 pi/2; branch-free."""
    r, q = _reduce(x)
    s = _sin_kernel(r)
    c = _cos_kernel(r)
    v = c if (q & 1) == 1 else s
    return -v if q >= 2 else v


@njit(cache=True, error_model="numpy", inline="always")
def vcos(x):
    """cos x (x in rad) within 2 ulp of libm for |x| <= 2**19 pi/2; branch-free."""
    r, q = _reduce(x)
    s = _sin_kernel(r)
    c = _cos_kernel(r)
    v = s if (q & 1) == 1 else c
    return -v if (q == 1 or q == 2) else v


_TANH_MAX = 22.0                             # tanh(22) is 1.0 in float64; clamping keeps e**(2x) finite
_TANH_TINY = 1e-9                            # below: tanh x = x to within 1e-18 relative (and keeps -0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _expm1_nonneg(x):
    """e**x - 1 for 0 <= x <= 44, without the cancellation of vexp(x) - 1 near 0.

    The range reduction of :func:`vexp` (x = k ln 2 + r), e**r - 1 = r + r**2 (1/2 + r/6 + ...)
    to degree 13, then 2**k (e**r - 1) + (2**k - 1): both terms exact but the last sum, so
    one rounding; for x <= ln 2 / 2 (k = 0) the result is the polynomial itself.
    """
    kf, r = _reduce_ln2(x)
    q = r + r * r * _taylor_tail(r)
    scale = pow2(whole_to_int(kf))
    return scale * q + (scale - 1.0)


@njit(cache=True, error_model="numpy", inline="always")
def vtanh(x):
    """tanh x within 4 ulp of libm (measured: see the module docstring); branch-free.

    tanh |x| = m / (m + 2) with m = e**(2|x|) - 1 from :func:`_expm1_nonneg`: no cancellation
    near 0 (m ~ 2|x|) and an error that the quotient does not amplify. |x| is clamped to 22
    (tanh is 1.0 there); below 1e-9, tanh x = x (which also keeps the sign of -0.0).
    """
    ax = min(abs(x), _TANH_MAX)
    m = _expm1_nonneg(2.0 * ax)
    t = m / (m + 2.0)
    t = -t if x < 0.0 else t
    return x if ax < _TANH_TINY else t
