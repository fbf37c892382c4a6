"""Weighted similarity and rigid alignment (Umeyama / Kabsch), vectorised over frames, and a compiled
robust single-frame fit for the live path."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from .tolerances import LENGTH_EPS_CM


def weighted_similarity(src: NDArray[np.floating], dst: NDArray[np.floating], weights: NDArray[np.floating],
                        scale: bool = True) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Best ``dst ~ s * R @ src + t`` in the weighted least-squares sense.

    Parameters
    ----------
    src, dst
        ``(n, 3)`` or stacked ``(T, n, 3)`` point sets, same units.
    weights
        ``(n,)`` or ``(T, n)`` non-negative weights; at least three non-collinear points need weight.
    scale
        Solve the scale (similarity) or fix it to 1 (rigid).

    Returns
    -------
    s : () or (T,) scale, R : (3, 3) or (T, 3, 3) proper rotation (det +1), t : (3,) or (T, 3).
    """
    if np.ndim(dst) == 2 and np.ndim(src) == 2 and np.ndim(weights) == 1:
        return _similarity_one(np.asarray(src, np.float64), np.asarray(dst, np.float64),
                               np.asarray(weights, np.float64), scale)
    single = np.ndim(dst) == 2
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.asarray(weights, np.float64)
    if single:
        src, dst, w = src[None], dst[None], w[None]
    if src.ndim == 2:
        src = np.broadcast_to(src, dst.shape)
    if w.ndim == 1:
        w = np.broadcast_to(w, dst.shape[:2])
    wsum = w.sum(axis=1, keepdims=True)
    wn = (w / np.maximum(wsum, LENGTH_EPS_CM))[..., None]
    mu_s = (wn * src).sum(axis=1)
    mu_d = (wn * dst).sum(axis=1)
    a = src - mu_s[:, None]
    b = dst - mu_d[:, None]
    cov = np.einsum("tni,tnj->tij", wn * b, a)
    u, sig, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    corr = np.ones((len(d), 3))
    corr[:, 2] = d
    rot = u @ (corr[:, :, None] * vt)
    if scale:
        var = (wn[..., 0] * (a**2).sum(axis=2)).sum(axis=1)
        s = (sig * corr).sum(axis=1) / np.maximum(var, LENGTH_EPS_CM**2)
    else:
        s = np.ones(len(d))
    t = mu_d - s[:, None] * np.einsum("tij,tj->ti", rot, mu_s)
    if single:
        return s[0], rot[0], t[0]
    return s, rot, t


def _similarity_one(src: NDArray[np.float64], dst: NDArray[np.float64], w: NDArray[np.float64],
                    scale: bool) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One frame of :func:`weighted_similarity` with plain matrix products (the live path)."""
    wn = w / max(float(w.sum()), LENGTH_EPS_CM)
    mu_s = wn @ src
    mu_d = wn @ dst
    a = src - mu_s
    b = dst - mu_d
    cov = (b * wn[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
    corr = np.array([1.0, 1.0, d])
    rot = (u * corr) @ vt
    s = float(sig @ corr) / max(float(wn @ (a * a).sum(axis=1)), LENGTH_EPS_CM**2) if scale else 1.0
    return np.float64(s), rot, mu_d - s * rot @ mu_s


def apply_similarity(points: NDArray[np.floating], s, rot, t) -> NDArray[np.float64]:
    """``s * R @ p + t`` for (n, 3) or (T, n, 3) points (matching the shapes returned above)."""
    points = np.asarray(points, np.float64)
    if np.ndim(rot) == 2:
        return s * points @ rot.T + t
    return np.asarray(s)[:, None, None] * np.einsum("tij,tnj->tni", rot, points) + t[:, None, :]


@numba.njit(cache=True, nogil=True)
def robust_similarity_one(src, dst, w0, cutoff, rounds, settled):  # pragma: no cover - compiled
    """``dst ~ s R src + t`` for one frame, re-weighted by Tukey's biweight of the residuals
    (``cutoff`` in the units of ``src``, after dividing by the scale): ``rounds`` fits at most, stopping
    once no weight moves by more than ``settled``. ``src``, ``dst`` (n, 3); ``w0`` (n,) base weights.
    Returns (s, R (3, 3), t (3,)); the same fits as :func:`weighted_similarity` round by round."""
    n = src.shape[0]
    w = w0.copy()
    s = 1.0
    rot = np.eye(3)
    t = np.zeros(3)
    for it in range(rounds):
        wsum = 0.0
        for i in range(n):
            wsum += w[i]
        wsum = max(wsum, 1e-9)
        mu_s = np.zeros(3)
        mu_d = np.zeros(3)
        for i in range(n):
            for c in range(3):
                mu_s[c] += w[i] * src[i, c] / wsum
                mu_d[c] += w[i] * dst[i, c] / wsum
        cov = np.zeros((3, 3))
        var = 0.0
        for i in range(n):
            wi = w[i] / wsum
            for a in range(3):
                ai = src[i, a] - mu_s[a]
                var += wi * ai * ai
                for b in range(3):
                    cov[b, a] += wi * (dst[i, b] - mu_d[b]) * ai
        u, sig, vt = np.linalg.svd(cov)
        d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
        for r in range(3):
            u[r, 2] *= d
        rot = u @ vt
        s = (sig[0] + sig[1] + d * sig[2]) / max(var, 1e-18)
        for c in range(3):
            t[c] = mu_d[c] - s * (rot[c, 0] * mu_s[0] + rot[c, 1] * mu_s[1] + rot[c, 2] * mu_s[2])
        if it == rounds - 1:
            break
        moved = 0.0
        for i in range(n):
            e = 0.0
            for c in range(3):
                p = s * (rot[c, 0] * src[i, 0] + rot[c, 1] * src[i, 1] + rot[c, 2] * src[i, 2]) + t[c]
                e += (dst[i, c] - p) ** 2
            r = np.sqrt(e) / s / cutoff
            u2 = min(r, 1.0) ** 2
            wi = w0[i] * (1.0 - u2) ** 2
            moved = max(moved, abs(wi - w[i]))
            w[i] = wi
        if moved < settled:
            break
    return s, rot, t
