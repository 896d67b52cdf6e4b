"""Products and inverses of stacks of small per-landmark blocks, written so that worker
threads run them in parallel.

numpy's ``np.linalg`` gufuncs (``inv`` on a stack of 2x2 matrices) hold the GIL, and a stacked
``matmul`` of tiny matrices is a loop of BLAS calls; on this project's 2-core machine two
threads running ``np.linalg.inv`` on (128, 2, 2) stacks were slower than one (0.5-0.9x). The
forms here use elementwise ufuncs and one BLAS GEMM per stack instead, both of which release
the GIL. Every result row depends only on its own landmark's rows (and on shared matrices), so
how the landmarks are split between threads never changes a bit of it.
This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np


def inv2(H: np.ndarray) -> np.ndarray:
    """Inverses of a stack (L, 2, 2) of invertible matrices, in closed form."""
    a, b, c, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1]
    det = a * d - b * c
    out = np.empty_like(H)
    out[:, 0, 0], out[:, 0, 1] = d / det, -b / det
    out[:, 1, 0], out[:, 1, 1] = -c / det, a / det
    return out


def inv2_lu(H: np.ndarray) -> np.ndarray:
    """Inverses of a stack (L, 2, 2), the same bit for bit as ``np.linalg.inv`` with the
    pinned numpy's LAPACK (``dgesv`` on the identity: LU with partial pivoting, then each
    pivot applied as a multiplication by its reciprocal; tested), ~6x faster on 1,000 blocks.
    Raises ``np.linalg.LinAlgError`` where a pivot is exactly zero, as LAPACK does."""
    H = np.asarray(H, dtype=float)
    a, b, c, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1]
    swap = np.abs(c) > np.abs(a)                  # the first of equal maxima is the pivot
    p, q = np.where(swap, c, a), np.where(swap, d, b)       # pivot row
    s, t = np.where(swap, a, c), np.where(swap, b, d)       # the other row
    if np.any(p == 0.0):
        raise np.linalg.LinAlgError("Singular matrix")
    l = s * (1.0 / p)
    u = t - l * q
    if np.any(u == 0.0):
        raise np.linalg.LinAlgError("Singular matrix")
    # L U X = P I column by column: y = L^-1 P e (with 1 - l 0 = 1 and 0 - l 1 = -l, the
    # latter as a subtraction for the sign of a zero), then back substitution
    rp, ru, minus_l = 1.0 / p, 1.0 / u, 0.0 - l
    one = swap.astype(float)                      # y1 of column 1, 1 - that of column 0
    out = np.empty(H.shape)
    for col, y1, y2 in ((0, 1.0 - one, np.where(swap, 1.0, minus_l)),
                        (1, one, np.where(swap, minus_l, 1.0))):
        x2 = y2 * ru
        out[:, 1, col] = x2
        out[:, 0, col] = (y1 - q * x2) * rp
    return out


def left2(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """M_l X_l for M (L, 2, 2) and X (L, 2, k)."""
    out = np.empty(X.shape, dtype=np.result_type(M, X))
    out[:, 0] = M[:, 0, 0, None] * X[:, 0] + M[:, 0, 1, None] * X[:, 1]
    out[:, 1] = M[:, 1, 0, None] * X[:, 0] + M[:, 1, 1, None] * X[:, 1]
    return out


def outer2(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X_l Y_l^T for X, Y (L, 2, n): (L, 2, 2)."""
    return (X[:, :, None, :] * Y[:, None, :, :]).sum(axis=-1)


def right(X: np.ndarray, P: np.ndarray) -> np.ndarray:
    """X_l P for X (L, r, n) and one matrix P (n, k): a single GEMM, (L, r, k)."""
    L, r, n = X.shape
    return (np.ascontiguousarray(X).reshape(L * r, n) @ P).reshape(L, r, P.shape[1])


def sym_positive_part2(M: np.ndarray) -> tuple:
    """For a stack (L, 2, 2) of symmetric matrices: their positive parts V max(w, 0) V^T and
    their largest eigenvalues (L,), in closed form (w = m +- r, m = tr / 2,
    r = hypot((a - d) / 2, b); with one eigenvalue of each sign the part is
    l1 (M - l2 I) / (l1 - l2), l1 times the projector onto its eigenvector)."""
    a, b, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    m = 0.5 * (a + d)
    r = np.hypot(0.5 * (a - d), b)
    l1, l2 = m + r, m - r
    out = np.zeros_like(M)
    both = l2 >= 0.0
    out[both] = M[both]
    one = (l1 > 0.0) & ~both
    if np.any(one):
        P = M[one].copy()
        P[:, 0, 0] -= l2[one]
        P[:, 1, 1] -= l2[one]
        out[one] = P * (l1[one] / (l1[one] - l2[one]))[:, None, None]
    return out, l1


def sqrtm_psd2(M: np.ndarray) -> np.ndarray:
    """Square roots of a stack (L, 2, 2) of symmetric positive semidefinite matrices, in closed
    form: (M + s I) / t with s = sqrt(det M), t = sqrt(tr M + 2 s) (0 for M = 0)."""
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    s = np.sqrt(np.maximum(det, 0.0))
    t = np.sqrt(np.maximum(M[:, 0, 0] + M[:, 1, 1] + 2.0 * s, 0.0))
    out = M.copy()
    out[:, 0, 0] += s
    out[:, 1, 1] += s
    safe = np.where(t > 0.0, t, 1.0)
    return out / safe[:, None, None] * (t > 0.0)[:, None, None]
