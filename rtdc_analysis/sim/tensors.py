"""Small tensor helpers on arrays of shape (d, d, ...) or (d, ...), leading indices first.

Fields at quadrature points are stored with the tensor indices first and the
(element, point) indices last, as scikit-fem does; these helpers contract the
leading indices. The loops over the (2 or 3) components are written out:
several times faster than ``einsum`` on the (elements, points) arrays a form
sees once per pair of basis functions.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "matmul", "trace", "ddot", "transpose", "inv3", "det3", "eye3", "full_gradient",
    "sym", "sym_inner", "full_inner", "dot", "grad_dot", "inverse_and_det",
]


def matmul(a, b):
    """(a b)_ij = Σ_k a_ik b_kj."""
    return np.einsum("ik...,kj...->ij...", a, b)


def trace(a):
    """Σ_i a_ii."""
    out = a[0, 0]
    for i in range(1, a.shape[0]):
        out = out + a[i, i]
    return out


def ddot(a, b):
    """a : b = Σ_ij a_ij b_ij."""
    return np.einsum("ij...,ij...->...", a, b)


def transpose(a):
    return np.swapaxes(a, 0, 1)


def inv3(a):
    """Inverse of (3, 3, ...) matrices."""
    moved = np.moveaxis(a, (0, 1), (-2, -1))
    return np.moveaxis(np.linalg.inv(moved), (-2, -1), (0, 1))


def det3(a):
    """Determinant of (3, 3, ...) matrices."""
    return np.linalg.det(np.moveaxis(a, (0, 1), (-2, -1)))


def eye3(shape):
    """The identity as a (3, 3, *shape) array."""
    out = np.zeros((3, 3) + tuple(shape))
    for i in range(3):
        out[i, i] = 1.0
    return out


def full_gradient(value, grad, x, geometry: str):
    """3×3 gradient of a displacement-like field at quadrature points.

    ``value`` (d, ...), ``grad`` (d, d, ...) with ``grad[i, j] = ∂w_i/∂X_j``,
    ``x`` the coordinates (d, ...). ``"axisymmetric"``: entry (2, 2) is the
    hoop stretch w_r/R (R = x[1] > 0 at quadrature points); ``"plane"``: plane
    strain; ``"cartesian"``: the 3D gradient itself.
    """
    grad = np.asarray(grad)
    d = grad.shape[0]
    if geometry == "cartesian" and d == 3:
        return grad
    if d != 2:
        raise ValueError(f"{geometry} geometry needs a 2D mesh, got dimension {d}")
    out = np.zeros((3, 3) + grad.shape[2:], dtype=grad.dtype)
    out[:2, :2] = grad
    if geometry == "axisymmetric":
        out[2, 2] = np.asarray(value)[1] / np.asarray(x)[1]
    elif geometry != "plane":
        raise ValueError(f"geometry must be 'axisymmetric', 'plane' or 'cartesian', got {geometry!r}")
    return out


def sym(grad):
    """S = ½(∇u + ∇uᵀ)."""
    return 0.5 * (grad + np.swapaxes(grad, 0, 1))


def sym_inner(ga, gb):
    """S(a):S(b) from the gradients ga, gb (d, d, ...)."""
    d = ga.shape[0]
    out = ga[0, 0] * gb[0, 0]
    for i in range(1, d):
        out = out + ga[i, i] * gb[i, i]
    for i in range(d):
        for j in range(i + 1, d):
            out = out + 0.5 * (ga[i, j] + ga[j, i]) * (gb[i, j] + gb[j, i])
    return out


def full_inner(S, gb):
    """S:∇b = S:S(b) for a symmetric S (d, d, ...)."""
    d = S.shape[0]
    out = S[0, 0] * gb[0, 0]
    for i in range(d):
        for j in range(d):
            if i or j:
                out = out + S[i, j] * gb[i, j]
    return out


def dot(a, b):
    out = a[0] * b[0]
    for i in range(1, a.shape[0]):
        out = out + a[i] * b[i]
    return out


def grad_dot(g, c, v):
    """((c·∇)a)·v = Σ_ij v_i ∂_j a_i c_j for the gradient g of a."""
    d = g.shape[0]
    out = 0.0
    for i in range(d):
        gi = g[i, 0] * c[0]
        for j in range(1, d):
            gi = gi + g[i, j] * c[j]
        out = out + gi * v[i]
    return out


def inverse_and_det(Jm):
    """Inverse and determinant of (d, d, ...) matrices, d = 2 or 3, written out (complex-safe)."""
    d = Jm.shape[0]
    if d == 2:
        det = Jm[0, 0] * Jm[1, 1] - Jm[0, 1] * Jm[1, 0]
        inv = np.empty_like(Jm)
        inv[0, 0], inv[1, 1] = Jm[1, 1] / det, Jm[0, 0] / det
        inv[0, 1], inv[1, 0] = -Jm[0, 1] / det, -Jm[1, 0] / det
        return inv, det
    a, b, c = Jm[0, 0], Jm[0, 1], Jm[0, 2]
    dd, e, f = Jm[1, 0], Jm[1, 1], Jm[1, 2]
    g, h, i = Jm[2, 0], Jm[2, 1], Jm[2, 2]
    A, B, C = e * i - f * h, -(dd * i - f * g), dd * h - e * g
    det = a * A + b * B + c * C
    inv = np.empty_like(Jm)
    inv[0, 0], inv[1, 0], inv[2, 0] = A / det, B / det, C / det
    inv[0, 1], inv[1, 1], inv[2, 1] = -(b * i - c * h) / det, (a * i - c * g) / det, -(a * h - b * g) / det
    inv[0, 2], inv[1, 2], inv[2, 2] = (b * f - c * e) / det, -(a * f - c * dd) / det, (a * e - b * dd) / det
    return inv, det
