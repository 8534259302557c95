"""Small synthetic models with known geometry for path and post tests (no scan needed)."""

from __future__ import annotations

import numpy as np

from aligner_engine.io import Model


def plane_mesh(size_mm: float = 60.0, step_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat square grid at z = 0 centred on the origin: (vertices, triangles)."""
    ticks = np.arange(-size_mm / 2, size_mm / 2 + 1e-9, step_mm)
    k = len(ticks)
    xx, yy = np.meshgrid(ticks, ticks, indexing="ij")
    verts = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(k * k)])
    i, j = np.meshgrid(np.arange(k - 1), np.arange(k - 1), indexing="ij")
    a = (i * k + j).ravel()
    tris = np.vstack(
        [np.column_stack([a, a + k, a + 1]), np.column_stack([a + 1, a + k, a + k + 1])]
    )
    return verts, tris


def box_mesh(lo: tuple[float, float, float], hi: tuple[float, float, float], step_mm: float = 0.5):
    """A closed box surface as a triangle soup sampled every ``step_mm`` (vertices, triangles,
    outward normals); faces do not share vertices so every vertex has its face's normal."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    verts, tris, normals = [], [], []
    for axis in range(3):
        for side, value in ((-1.0, lo_a[axis]), (1.0, hi_a[axis])):
            u, v = [d for d in range(3) if d != axis]
            us = np.linspace(lo_a[u], hi_a[u], max(2, int((hi_a[u] - lo_a[u]) / step_mm) + 1))
            vs = np.linspace(lo_a[v], hi_a[v], max(2, int((hi_a[v] - lo_a[v]) / step_mm) + 1))
            uu, vv = np.meshgrid(us, vs, indexing="ij")
            p = np.zeros((uu.size, 3))
            p[:, axis], p[:, u], p[:, v] = value, uu.ravel(), vv.ravel()
            ku, kv = len(us), len(vs)
            i, j = np.meshgrid(np.arange(ku - 1), np.arange(kv - 1), indexing="ij")
            a = (i * kv + j).ravel()
            t = np.vstack(
                [np.column_stack([a, a + kv, a + 1]), np.column_stack([a + 1, a + kv, a + kv + 1])]
            )
            base = sum(len(x) for x in verts)
            verts.append(p)
            tris.append(t + base)
            n = np.zeros((len(p), 3))
            n[:, axis] = side
            normals.append(n)
    return np.vstack(verts), np.vstack(tris), np.vstack(normals)


def plane_model(*boxes: tuple[tuple[float, float, float], tuple[float, float, float]]) -> Model:
    """The plane (normals +z) plus optional boxes standing on it or floating above it."""
    verts, tris = plane_mesh()
    normals = np.tile([0.0, 0.0, 1.0], (len(verts), 1))
    for lo, hi in boxes:
        bv, bt, bn = box_mesh(lo, hi)
        tris = np.vstack([tris, bt + len(verts)])
        verts = np.vstack([verts, bv])
        normals = np.vstack([normals, bn])
    return Model(points=verts, normals=normals, triangles=tris.astype(np.int64), name="plane")


def circle(radius_mm: float = 15.0, n: int = 400, z: float = 0.0) -> np.ndarray:
    """A closed circle of n points in the plane z (counter-clockwise seen from +z)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius_mm * np.cos(t), radius_mm * np.sin(t), np.full(n, z)])
