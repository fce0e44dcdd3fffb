"""SPH smoothing kernels with support radius 2h, in 2D and 3D.

Each kernel is given by its value W(r, h) and by F(r, h) = (1/r) dW/dr, so that
the gradient is grad_i W_ij = F(r_ij) (x_i - x_j) without a division by r.
``kernel`` selects the function: WENDLAND_C2 or CUBIC_SPLINE.
"""
from __future__ import annotations

import math

import numba as nb

WENDLAND_C2, CUBIC_SPLINE = 0, 1
KERNELS = {"wendland_c2": WENDLAND_C2, "cubic_spline": CUBIC_SPLINE}


def sigma(kernel: int, dim: int, h: float) -> float:
    """Normalisation constant of the kernel (its integral over the support is 1)."""
    if kernel == WENDLAND_C2:
        # Wendland (1995); Dehnen & Aly (2012) with support 2h
        return (7.0 / (4.0 * math.pi * h * h)) if dim == 2 else (21.0 / (16.0 * math.pi * h ** 3))
    if kernel == CUBIC_SPLINE:
        # Monaghan & Lattanzio (1985) M4 spline
        return (10.0 / (7.0 * math.pi * h * h)) if dim == 2 else (1.0 / (math.pi * h ** 3))
    raise ValueError(f"unknown kernel {kernel}")


@nb.njit(cache=True, inline="always")
def wendland_c2(q):
    """Wendland C2 shape (1 - q/2)^4 (2q + 1), 0 <= q < 2 (Wendland 1995)."""
    if q >= 2.0:
        return 0.0
    t = 1.0 - 0.5 * q
    t2 = t * t
    return t2 * t2 * (2.0 * q + 1.0)


@nb.njit(cache=True, inline="always")
def wendland_c2_f(q):
    """(1/q) d/dq of the Wendland C2 shape: -5 (1 - q/2)^3."""
    if q >= 2.0:
        return 0.0
    t = 1.0 - 0.5 * q
    return -5.0 * t * t * t


@nb.njit(cache=True, inline="always")
def cubic_spline(q):
    """M4 cubic spline shape: 1 - 3/2 q^2 + 3/4 q^3 (q < 1), 1/4 (2 - q)^3 (q < 2) (Monaghan & Lattanzio 1985)."""
    if q >= 2.0:
        return 0.0
    if q < 1.0:
        return 1.0 - 1.5 * q * q + 0.75 * q * q * q
    t = 2.0 - q
    return 0.25 * t * t * t


@nb.njit(cache=True, inline="always")
def cubic_spline_f(q):
    """(1/q) d/dq of the cubic spline shape: -3 + 9/4 q (q < 1), -3/4 (2 - q)^2 / q (q < 2)."""
    if q >= 2.0:
        return 0.0
    if q < 1.0:
        return -3.0 + 2.25 * q
    t = 2.0 - q
    return -0.75 * t * t / q


@nb.njit(cache=True, inline="always")
def kernel_w(kernel, r, inv_h, sig):
    """W(r, h) = sigma w(r/h)."""
    q = r * inv_h
    if kernel == 0:
        return sig * wendland_c2(q)
    return sig * cubic_spline(q)


@nb.njit(cache=True, inline="always")
def kernel_f(kernel, r, inv_h, sig):
    """F(r, h) = (1/r) dW/dr = sigma / h^2 (1/q) dw/dq, so grad_i W_ij = F (x_i - x_j)."""
    q = r * inv_h
    if kernel == 0:
        return sig * inv_h * inv_h * wendland_c2_f(q)
    return sig * inv_h * inv_h * cubic_spline_f(q)
