"""The law's arithmetic beyond + - * / and sqrt, built from those operations only.

numpy evaluates powers and arctan2 of arrays with its own SIMD kernels (SVML on AVX-512 machines,
like this one) and of a lone float with the C library; measured here, the two differ in the last
bit for about one value in twenty (``x ** 3``) and one in thirteen (``arctan2``). The law must give
bitwise the same command in the batch engine and in one robot's own process, on any machine, so
its powers are products of the value and its square root (multiples of 1/2) and its atan2 is
fdlibm's (``e_atan2.c``, ``s_atan.c``), evaluated in IEEE operations, which every engine and every
machine rounds the same way. Each function comes twice, side by side: for a float (the robot's
own process, no numpy) and for numpy arrays (the batch engine); tests/test_lean.py holds them
bitwise equal.
"""

from __future__ import annotations

import math
from typing import Any

#: |power| at most this, in steps of 1/2 (a controller's transform).
MAX_POWER = 16


def power_steps(p: float) -> tuple[int, bool, bool] | None:
    """p as (whole part k >= 0, a half on top, negative), or None if p is not a non-zero multiple
    of 1/2 with |p| <= MAX_POWER."""
    twice = abs(p) * 2.0
    if not (math.isfinite(p) and p != 0.0 and twice == round(twice) and abs(p) <= MAX_POWER):
        return None
    k, half = divmod(int(twice), 2)
    return k, bool(half), p < 0


def _ipow(x: Any, k: int) -> Any:
    """x ** k (k >= 1) by repeated squaring: the same products for a float and an array."""
    result = None
    while True:
        if k & 1:
            result = x if result is None else result * x
        k >>= 1
        if not k:
            return result
        x = x * x


def sqrt_float(x: float) -> float:
    """math.sqrt, but NaN for a negative value (as numpy's sqrt) instead of an exception."""
    return math.sqrt(x) if x >= 0.0 else math.nan


def power(x: Any, p: float, sqrt=sqrt_float) -> Any:
    """x ** p for p a non-zero multiple of 1/2 (see power_steps), x a float or (with np.sqrt as
    ``sqrt``) an array. A negative power of 0 is inf for arrays and raises for a float: callers
    clamp the base first."""
    steps = power_steps(p)
    if steps is None:
        raise ValueError(f"power {p}: must be a non-zero multiple of 1/2, at most {MAX_POWER} in size")
    k, half, negative = steps
    r = _ipow(x, k) if k else None
    if half:
        s = sqrt(x)
        r = s if r is None else r * s
    assert r is not None  # p != 0: a whole part or a half
    return 1.0 / r if negative else r


# --- atan2: fdlibm's, in IEEE operations only ------------------------------------------------------
_ATAN_HI = (
    4.63647609000806093515e-01,
    7.85398163397448278999e-01,
    9.82793723247329054082e-01,
    1.57079632679489655800e00,
)
_ATAN_LO = (
    2.26987774529616870924e-17,
    3.06161699786838301793e-17,
    1.39033110312309984516e-17,
    6.12323399573676603587e-17,
)
_AT = (
    3.33333333333329318027e-01,
    -1.99999999998764832476e-01,
    1.42857142725034663711e-01,
    -1.11111104054623557880e-01,
    9.09088713343650656196e-02,
    -7.69187620504482999495e-02,
    6.66107313738753120669e-02,
    -5.83357013379057348645e-02,
    4.97687799461593236017e-02,
    -3.65315727442169155270e-02,
    1.62858201153657823623e-02,
)
PI = 3.1415926535897931160e00
_PI_LO = 1.2246467991473531772e-16
_PI_2 = 1.5707963267948965580e00
_PI_4 = 7.8539816339744827900e-01
_PI3_4 = 2.3561944901923448370e00
_HUGE = 2.0**66  # beyond it, atan(t) is pi/2 to the last bit
_TINY = 2.0**-29  # below it, atan(t) is t to the last bit


def _poly(x):
    """fdlibm's odd polynomial: atan(x) ~ x - x * _poly(x) for |x| < 7/16."""
    z = x * x
    w = z * z
    s1 = z * (_AT[0] + w * (_AT[2] + w * (_AT[4] + w * (_AT[6] + w * (_AT[8] + w * _AT[10])))))
    s2 = w * (_AT[1] + w * (_AT[3] + w * (_AT[5] + w * (_AT[7] + w * _AT[9]))))
    return s1 + s2


def _atan_float(t: float) -> float:
    """atan(t) for t >= 0 (or NaN)."""
    if t != t:
        return t
    if t >= _HUGE:
        return _ATAN_HI[3] + _ATAN_LO[3]
    if t < 0.4375:
        return t if t < _TINY else t - t * _poly(t)
    if t < 0.6875:
        i, x = 0, (2.0 * t - 1.0) / (2.0 + t)
    elif t < 1.1875:
        i, x = 1, (t - 1.0) / (t + 1.0)
    elif t < 2.4375:
        i, x = 2, (t - 1.5) / (1.0 + 1.5 * t)
    else:
        i, x = 3, -1.0 / t
    return _ATAN_HI[i] - ((x * _poly(x) - _ATAN_LO[i]) - x)


def atan2_float(y: float, x: float) -> float:
    """The angle of (x, y) [rad, (-pi, pi]], fdlibm's atan2 (its special cases included)."""
    if x != x or y != y:
        return x + y
    if y == 0.0:
        return math.copysign(PI, y) if math.copysign(1.0, x) < 0.0 else y
    if x == 0.0:
        return math.copysign(_PI_2, y)
    if math.isinf(x):
        if math.isinf(y):
            return math.copysign(_PI_4 if x > 0.0 else _PI3_4, y)
        return math.copysign(0.0 if x > 0.0 else PI, y)
    if math.isinf(y):
        return math.copysign(_PI_2, y)
    z = _atan_float(abs(y / x))
    if x > 0.0:
        return z if y > 0.0 else -z
    return PI - (z - _PI_LO) if y > 0.0 else (z - _PI_LO) - PI


def _atan_array(t):
    """atan(t) for arrays t >= 0 (or NaN): _atan_float's branches, element by element (np.choose
    and np.where pick each element's branch: the same bits as the float version; with atan2_array,
    1.5 times as fast as np.select on 600 elements)."""
    import numpy as np

    i = (t >= 0.6875).astype(np.intp) + (t >= 1.1875) + (t >= 2.4375)  # the branch, where t is reduced
    x = np.choose(i, [(2.0 * t - 1.0) / (2.0 + t), (t - 1.0) / (t + 1.0), (t - 1.5) / (1.0 + 1.5 * t), -1.0 / t])
    reduced = np.asarray(_ATAN_HI)[i] - ((x * _poly(x) - np.asarray(_ATAN_LO)[i]) - x)
    small = np.where(t < _TINY, t, t - t * _poly(t))
    out = np.where((t >= 0.4375) & (t < _HUGE), reduced, small)
    return np.where(t >= _HUGE, _ATAN_HI[3] + _ATAN_LO[3], out)


#: up to this many elements, atan2_array calls atan2_float per element: the same bits, and faster
#: than some forty numpy calls (on 12 elements, 26 us against 260; the same at about 130)
FLOATS_UP_TO = 96


def atan2_array(y, x):
    """atan2_float for arrays (broadcasting): the same operations, element by element."""
    import numpy as np

    y, x = np.broadcast_arrays(np.asarray(y, dtype=float), np.asarray(x, dtype=float))
    if y.size <= FLOATS_UP_TO:
        return np.array(
            [atan2_float(a, b) for a, b in zip(y.ravel().tolist(), x.ravel().tolist())], dtype=float
        ).reshape(y.shape)
    with np.errstate(all="ignore"):
        z = _atan_array(np.abs(y / x))
        general = np.where(x > 0.0, np.where(y > 0.0, z, -z), np.where(y > 0.0, PI - (z - _PI_LO), (z - _PI_LO) - PI))
        half_pi = np.copysign(_PI_2, y)
        x_inf = np.where(
            np.isinf(y), np.copysign(np.where(x > 0.0, _PI_4, _PI3_4), y), np.copysign(np.where(x > 0.0, 0.0, PI), y)
        )
        # atan2_float's special cases, first match wins (a chain of np.where, as np.select would)
        out = np.where(np.isinf(y), half_pi, general)
        out = np.where(np.isinf(x), x_inf, out)
        out = np.where(x == 0.0, half_pi, out)
        out = np.where(y == 0.0, np.where(np.signbit(x), np.copysign(PI, y), y), out)
        return np.where(np.isnan(x) | np.isnan(y), x + y, out)
