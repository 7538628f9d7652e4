"""Vectorised 2D geometry: rays against segments, axis-aligned boxes and circles; distances for collisions.

Rays are given by one origin `p` (2,) and unit directions `u` (R, 2); every function returns the hit distance
along each ray for each primitive, shape (R, N), with `inf` where the ray misses.
"""

from __future__ import annotations

import numpy as np

INF = np.float32(np.inf)


def ray_segments(p: np.ndarray, u: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distances to segments `seg` (N, 4) = (x0, y0, x1, y1)."""
    a, s = seg[:, :2], seg[:, 2:] - seg[:, :2]
    ux, uy = u[:, :1], u[:, 1:]
    denom = ux * s[None, :, 1] - uy * s[None, :, 0]
    ap = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[None, :, 0] * s[None, :, 1] - ap[None, :, 1] * s[None, :, 0]) / denom
        q = (ap[None, :, 0] * uy - ap[None, :, 1] * ux) / denom
    hit = (np.abs(denom) > 1e-9) & (t > 1e-6) & (q >= 0.0) & (q <= 1.0)
    return np.where(hit, t, INF)


def ray_boxes(p: np.ndarray, u: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances to boxes (N, 4) = (xmin, ymin, xmax, ymax) by the slab method, and whether an x-face was hit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(u) < 1e-12, 1e-12, u)
        tx1 = (boxes[None, :, 0] - p[0]) * inv[:, :1]
        tx2 = (boxes[None, :, 2] - p[0]) * inv[:, :1]
        ty1 = (boxes[None, :, 1] - p[1]) * inv[:, 1:]
        ty2 = (boxes[None, :, 3] - p[1]) * inv[:, 1:]
    txn, tyn = np.minimum(tx1, tx2), np.minimum(ty1, ty2)
    tmin = np.maximum(txn, tyn)
    tmax = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    hit = (tmax >= tmin) & (tmin > 1e-6)
    return np.where(hit, tmin, INF), txn >= tyn


def ray_circles(p: np.ndarray, u: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Distances to circles (N, 3+) = (x, y, r, ...)."""
    f = p - circles[:, :2]  # (N, 2)
    b = u @ f.T  # (R, N)
    c = np.einsum("ij,ij->i", f, f) - circles[:, 2] ** 2
    disc = b * b - c[None, :]
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    hit = (disc >= 0.0) & (t > 1e-6)
    return np.where(hit, t, INF)


def point_segment_distance(x: float, y: float, seg: np.ndarray) -> np.ndarray:
    """Distance from a point to each segment (N, 4)."""
    a, s = seg[:, :2], seg[:, 2:] - seg[:, :2]
    ap = np.array([x, y]) - a
    ss = np.maximum(np.einsum("ij,ij->i", s, s), 1e-12)
    q = np.clip(np.einsum("ij,ij->i", ap, s) / ss, 0.0, 1.0)
    d = ap - q[:, None] * s
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def point_box_distance(x: float, y: float, boxes: np.ndarray) -> np.ndarray:
    """Distance from a point to each box (N, 4) (0 inside)."""
    dx = np.maximum(np.maximum(boxes[:, 0] - x, x - boxes[:, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[:, 1] - y, y - boxes[:, 3]), 0.0)
    return np.hypot(dx, dy)
