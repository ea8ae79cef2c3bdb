"""Synthetic object and hand clouds for the grasping tests (seen from one side, like a camera)."""

from __future__ import annotations

import numpy as np


def box_cloud(center, half, n_per_face: int, view, rng) -> np.ndarray:
    """Points on the faces of an axis-aligned box that face a camera looking along `view`."""
    view = np.asarray(view, float) / np.linalg.norm(view)
    half = np.asarray(half, float)
    faces = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[ax] = sgn
            if normal @ view > -0.05:
                continue
            p = rng.uniform(-1.0, 1.0, (n_per_face, 3)) * half
            p[:, ax] = sgn * half[ax]
            faces.append(p)
    return (np.concatenate(faces) + np.asarray(center, float)).astype(np.float32)


def cylinder_cloud(center, radius: float, height: float, n: int, view, rng) -> np.ndarray:
    """Points on a vertical cylinder's side facing a camera looking along `view`."""
    view = np.asarray(view, float) / np.linalg.norm(view)
    th = rng.uniform(0, 2 * np.pi, 4 * n)
    normal = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1)
    keep = normal @ view < 0
    th, normal = th[keep][:n], normal[keep][:n]
    z = rng.uniform(-height / 2, height / 2, len(th))
    return (np.asarray(center, float) + radius * normal + np.stack([0 * z, 0 * z, z], 1)).astype(np.float32)


def blob(center, sigma, n: int, rng) -> np.ndarray:
    return rng.normal(center, sigma, (n, 3)).astype(np.float32)
