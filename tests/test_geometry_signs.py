"""Signs of MeshDistance.signed on meshes as ShapeNet gives them: a closed bottle whose vertices
are split at seams, and an open one. The reference is exact: the solid of a polygonal lathe is
{(gauge(x, y), z) inside its profile} (its faces are planar, so this holds to the bit), the
distances are libigl's exact point-triangle distances, the winding numbers libigl's exact
ones."""

from __future__ import annotations

import igl
import numpy as np
import pytest

from shapegen_data.geometry.distance import MeshDistance, weld_by_position

SIDES = 24
#: (radius, z) from the bottom centre to the top centre: a punted bottom (its centre raised to
#: -0.4) on a foot ring (z = -0.5) whose outer side turns back in (an edge sharper than 90
#: degrees, where one face's normal misjudges points beside it), a body, a shoulder, a neck.
BOTTLE = [(0.0, -0.4), (0.28, -0.5), (0.24, -0.35), (0.3, -0.25), (0.3, 0.1), (0.12, 0.25),
          (0.12, 0.45), (0.0, 0.45)]


def lathe(profile, sides: int = SIDES, split: bool = True, closed_top: bool = True):
    """A regular ``sides``-gon lathe of the (radius, z) profile, outward faces -> (V, 3), (F, 3).

    split: every band between two profile points has its own copies of its two rings, and
    each ring its seam vertex twice (at angle 0 and 2 pi, the same coordinates), as a mesh with
    texture seams is stored; closed once its vertices are merged by position. Otherwise one
    vertex per position. closed_top False leaves the last band (the top cap) out."""
    ang = 2 * np.pi * np.arange(sides) / sides
    cs = np.stack([np.cos(ang), np.sin(ang)], 1)
    verts: list[np.ndarray] = []
    faces: list[tuple[int, int, int]] = []
    shared: dict[int, list[int]] = {}

    def ring(j: int) -> list[int]:
        """Indices of ring j's sides + 1 vertices (the last is the seam's copy of the first)."""
        if not split and j in shared:
            return shared[j]
        r, z = profile[j]
        pts = [(r * c, r * s, z) for c, s in cs] if r > 0 else [(0.0, 0.0, z)] * sides
        base = len(verts)
        if r > 0:
            verts.extend(np.array(p) for p in pts)
            idx = list(range(base, base + sides)) + [base]
            if split:  # the seam: a second vertex at exactly the first one's coordinates
                verts.append(np.array(pts[0]))
                idx[-1] = base + sides
        else:
            verts.append(np.array(pts[0]))
            idx = [base] * (sides + 1)
        shared[j] = idx
        return idx

    bands = len(profile) - 1 - (0 if closed_top else 1)
    for j in range(bands):
        a, b = ring(j), ring(j + 1)  # lower-index ring first: the profile runs bottom to top
        for i in range(sides):
            tri = [(a[i], a[i + 1], b[i + 1]), (a[i], b[i + 1], b[i])]
            for t in tri:
                if len({t[0], t[1], t[2]}) == 3 and len({tuple(verts[k]) for k in t}) == 3:
                    faces.append(t)
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def gauge(xy: np.ndarray, sides: int = SIDES) -> np.ndarray:
    """The regular sides-gon's gauge: the circumradius of the lathe's n-gon through each point."""
    phi = 2 * np.pi * (np.arange(sides) + 0.5) / sides
    u = np.stack([np.cos(phi), np.sin(phi)], 1)
    return (xy @ u.T).max(axis=1) / np.cos(np.pi / sides)


def inside_profile(rho: np.ndarray, z: np.ndarray, profile) -> np.ndarray:
    """Even-odd test of (rho, z) against the polygon of the profile closed along the axis."""
    poly = np.asarray(profile, dtype=np.float64)
    inside = np.zeros(len(rho), dtype=bool)
    for (r0, z0), (r1, z1) in zip(poly, np.roll(poly, -1, axis=0)):
        crosses = (z0 > z) != (z1 > z)
        with np.errstate(divide="ignore", invalid="ignore"):
            r_at = r0 + (z - z0) * (r1 - r0) / (z1 - z0)
        inside ^= crosses & (rho < r_at)
    return inside


def grid(nodes: int = 40, half: float = 0.6) -> np.ndarray:
    """Cell centres of a nodes^3 grid over [-half, half]^3 (none on the bottle's planes)."""
    axis = -half + (np.arange(nodes) + 0.5) * (2 * half / nodes)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)


def exact_distance(v, f, p) -> np.ndarray:
    d2, _, _ = igl.point_mesh_squared_distance(p, v, f)
    return np.sqrt(np.maximum(d2, 0.0))


def reference(v, f, p, profile=BOTTLE, margin: float = 1e-9):
    """(exact signed distances (N,), mask of the points farther than margin from the surface,
    where the analytic inside test is beyond float doubt)."""
    d = exact_distance(v, f, p)
    inside = inside_profile(gauge(p[:, :2]), p[:, 2], profile)
    return np.where(inside, -d, d), d > margin


def foot_layer(n: int = 80) -> np.ndarray:
    """An n x n layer at z = -0.48, just above the foot ring (z = -0.5) and below the punt's
    apex (-0.4): outside under the punt and beside the foot, inside over the foot."""
    axis = np.linspace(-0.4, 0.4, n) + 1e-3
    x, y = np.meshgrid(axis, axis, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, -0.48)], 1)


def test_a_closed_bottle_split_at_seams_gets_exact_signs_on_a_dense_grid():
    v, f = lathe(BOTTLE)
    wf = weld_by_position(v, f)
    assert len(np.unique(wf)) < len(v)  # split as stored: fewer positions than vertices
    # closed once merged: every merged edge in exactly two faces, once each way
    e = np.concatenate([wf[:, [0, 1]], wf[:, [1, 2]], wf[:, [2, 0]]])
    fwd, bwd = np.sort(e[:, 0] * len(v) + e[:, 1]), np.sort(e[:, 1] * len(v) + e[:, 0])
    assert np.array_equal(fwd, bwd) and len(np.unique(fwd)) == len(fwd)
    p = np.concatenate([grid(), foot_layer()])
    ref, sure = reference(v, f, p)
    assert (ref[sure] < 0).sum() > 5000 and (ref[sure] > 0).sum() > 5000
    got = MeshDistance(v, f).signed(p)
    # exact to about 1e-7 (the module docstring: a float32 BVH tie may pick another face)
    np.testing.assert_allclose(np.abs(got), np.abs(ref), rtol=0, atol=1e-6)
    wrong = np.flatnonzero(sure & (np.sign(got) != np.sign(ref)))
    assert len(wrong) == 0, (len(wrong), p[wrong[:5]], got[wrong[:5]], ref[wrong[:5]])
    # the same signs as the mesh stored with one vertex per position
    vm, fm = lathe(BOTTLE, split=False)
    assert len(vm) == len(np.unique(wf))
    np.testing.assert_array_equal(np.sign(MeshDistance(vm, fm).signed(p)), np.sign(got))


def test_an_open_bottle_gets_the_same_signs_however_its_vertices_are_indexed():
    """No top cap: the winding number is between 0 and 1 around the open neck, where the
    sign comes from the pseudonormals of the merged mesh; split or not, the same values."""
    vs, fs = lathe(BOTTLE, closed_top=False)
    vm, fm = lathe(BOTTLE, split=False, closed_top=False)
    p = np.concatenate([grid(), foot_layer()])
    split, merged = MeshDistance(vs, fs), MeshDistance(vm, fm)
    w = merged.winding_number(p)
    unclear = np.abs(w - 0.5) < 0.25
    assert unclear.sum() > 100  # the rule near 0.5 is exercised
    got = split.signed(p)
    np.testing.assert_array_equal(got, merged.signed(p))
    # where the winding number is clear, its sign; it agrees with libigl's exact one there
    exact_w = igl.winding_number(vm, fm, p)
    clear = ~unclear & (np.abs(got) > 1e-9)
    np.testing.assert_array_equal((got < 0)[clear], (exact_w > 0.5)[clear])


def test_two_cubes_meeting_at_an_edge_take_the_pseudonormal_sign_of_their_own_indices():
    """Closed by its own indices, not once merged by position (the two cubes' vertices on the
    edge they share become one, and that edge then has four faces), as a simplified watertight
    mesh pinched where two thin walls meet: the signs come from its own pseudonormals, with no
    winding number per query, and are exact on a grid around the pinch."""
    import trimesh  # noqa: PLC0415

    a = trimesh.creation.box(bounds=[[0.0, 0.0, 0.0], [0.5, 0.5, 0.5]])
    b = trimesh.creation.box(bounds=[[0.5, 0.5, 0.0], [1.0, 1.0, 0.5]])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    d = MeshDistance(v, f)
    g = np.linspace(-0.13, 1.13, 38)  # no node on a face: steps of 1.26 / 37 miss 0, 0.5, 1
    p = np.stack(np.meshgrid(g, g, g[:20], indexing="ij"), -1).reshape(-1, 3)
    got = d.signed(p)
    assert d._closed and d._winding is None  # the pseudonormal path, no winding tree built
    inside = np.zeros(len(p), dtype=bool)
    for lo, hi in (([0, 0, 0], [0.5, 0.5, 0.5]), ([0.5, 0.5, 0], [1, 1, 0.5])):
        inside |= np.all((p > lo) & (p < hi), axis=1)
    np.testing.assert_array_equal(got < 0, inside)
    d2, _, _ = igl.point_mesh_squared_distance(p, v, f.astype(np.int64))
    np.testing.assert_allclose(np.abs(got), np.sqrt(d2), rtol=0, atol=1e-12)
    # inside() asks the winding number (clear everywhere here) and agrees
    np.testing.assert_array_equal(MeshDistance(v, f).inside(p), inside)
