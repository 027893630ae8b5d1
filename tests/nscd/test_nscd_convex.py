"""Convex polyhedra in the NSCD solver: hull data and the narrow phase (nscd.convex).

References: analytic distances (boxes, spheres), python-fcl (GJK/EPA in float64) for random
convex pairs. Tolerances are stated in each test.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from geometry.checks import ConfigError

CUBE = np.array(list(itertools.product([-0.5, 0.5], repeat=3)), dtype=np.float64)


def _box(hx, hy, hz):
    return CUBE * 2.0 * np.array([hx, hy, hz])


def _rot(axis, angle):
    """Quaternion (x, y, z, w) of a rotation by ``angle`` about ``axis``."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.append(a * np.sin(angle / 2), np.cos(angle / 2))


def _qmat(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1)[:, None]


def _model(device, convex=(), spheres=(), planes=()):
    """A model with one body per shape (shape frame = body frame). Returns the model."""
    from nscd.model import ModelBuilder

    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    nc, ns = len(convex), len(spheres)
    if nc:
        ids = b.add_bodies(positions=np.zeros((nc, 3)), masses=np.ones(nc), inertias=np.ones((nc, 3)))
        b.add_shapes_convex(bodies=ids, hulls=list(convex))
    if ns:
        ids = b.add_bodies(positions=np.zeros((ns, 3)), masses=np.ones(ns), inertias=np.ones((ns, 3)))
        b.add_shapes_sphere(bodies=ids, radii=np.asarray(spheres, float))
    for _ in planes:
        b.add_wall(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
    return b.finalize(device)


def _narrow(model, poses, pairs, *, margin, capacity=4096):
    """Run the convex narrow phase for world shape poses (n, 7: p, quat xyzw) and pairs."""
    import warp as wp

    from nscd.contacts import Contacts
    from nscd.convex import launch_convex_narrow_phase

    d = model.device
    X = wp.array(np.asarray(poses, np.float32), dtype=wp.transform, device=d)
    P = wp.array(np.asarray(pairs, np.int32).reshape(-1, 2), dtype=wp.vec2i, device=d)
    n = P.shape[0]
    cnt = wp.array([n], dtype=wp.int32, device=d)
    c = Contacts(capacity=capacity, device=d)
    launch_convex_narrow_phase(
        model=model, shape_world_q=X, pair_shape=P, pair_count=cnt, pair_capacity=n, contacts=c, margin=margin
    )
    return c, X


# ----------------------------------------------------------------------------- hull data


def test_cube_hull_topology():
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    assert (h.vertex_count, h.face_count, h.edge_count) == (8, 6, 12)
    assert np.all(h.face_vertex_count == 4)
    assert h.volume == pytest.approx(1.0, rel=1e-12)
    for f in range(h.face_count):
        loop = h.vertices[h.face_loop(f)]
        n = h.face_planes[f, :3]
        # counter-clockwise seen from outside: (v1-v0) x (v2-v1) along the outward normal
        for k in range(len(loop)):
            a, b, c = loop[k], loop[(k + 1) % len(loop)], loop[(k + 2) % len(loop)]
            assert np.cross(b - a, c - b) @ n > 0
        assert np.allclose(loop @ n, h.face_planes[f, 3], atol=1e-12)
    assert np.all(h.vertices @ h.face_planes[:, :3].T <= h.face_planes[:, 3] + 1e-12)


def test_simplified_hull_keeps_volume_and_is_closed(rng):
    from nscd.convex import build_convex_hull

    p = rng.normal(size=(2000, 3)) * np.array([1.0, 0.7, 0.4])
    full = build_convex_hull(p, max_vertices=128)
    for budget in (8, 20, 32, 64):
        h = build_convex_hull(p, max_vertices=budget)
        assert 4 <= h.vertex_count <= budget
        assert h.volume == pytest.approx(full.source_hull_volume, rel=1e-9)
        assert h.vertex_count - h.edge_count + h.face_count == 2  # Euler, closed convex polyhedron
        # each edge's two faces contain both its vertices
        for v0, v1, fl, fr in h.edges:
            assert {v0, v1} <= set(h.face_loop(fl)) and {v0, v1} <= set(h.face_loop(fr))


def _pack_convex_hulls_loop(hulls):
    """Reference: the original per-hull loop of nscd.convex.pack_convex_hulls."""
    from nscd.convex import SHAPE_HULL_RANGES

    n = len(hulls)
    out = {k: np.zeros(n, dtype=np.int32) for k in SHAPE_HULL_RANGES}
    verts, planes, fvs, fvc, fv, edges = [], [], [], [], [], []
    nv = nf = nfv = ne = 0
    for s, h in enumerate(hulls):
        out["shape_vertex_start"][s] = nv
        out["shape_face_start"][s] = nf
        out["shape_edge_start"][s] = ne
        if h is None:
            continue
        out["shape_vertex_count"][s] = h.vertex_count
        out["shape_face_count"][s] = h.face_count
        out["shape_edge_count"][s] = h.edge_count
        verts.append(h.vertices)
        planes.append(h.face_planes)
        fvs.append(h.face_vertex_start + nfv)
        fvc.append(h.face_vertex_count)
        fv.append(h.face_vertices)
        edges.append(h.edges)
        nv += h.vertex_count
        nf += h.face_count
        nfv += h.face_vertices.shape[0]
        ne += h.edge_count

    def cat(parts, shape, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype=dtype)

    out["convex_vertices"] = cat(verts, (0, 3), np.float64)
    out["convex_face_planes"] = cat(planes, (0, 4), np.float64)
    out["convex_face_vertex_start"] = cat(fvs, (0,), np.int32)
    out["convex_face_vertex_count"] = cat(fvc, (0,), np.int32)
    out["convex_face_vertices"] = cat(fv, (0,), np.int32)
    out["convex_edges"] = cat(edges, (0, 4), np.int32)
    return out


def test_pack_convex_hulls_matches_the_per_hull_loop(rng):
    """The vectorised packing gives the same arrays (keys, dtypes, values) as the per-hull
    loop on random hulls mixed with non-convex shapes (None), and every shape's slices give
    back its own hull (face loops shifted to global starts, indices local to the shape)."""
    from nscd.convex import HULL_MODEL_ARRAYS, build_convex_hull, pack_convex_hulls

    base = [
        build_convex_hull(
            rng.normal(size=(int(rng.integers(6, 60)), 3)) * rng.uniform(0.5, 2.0, 3),
            max_vertices=int(rng.integers(4, 40)),
        )
        for _ in range(12)
    ]
    cases = [
        [],
        [None, None],
        [base[0]],
        [None, base[1], None],
        [base[int(k)] if rng.random() < 0.8 else None for k in rng.integers(0, len(base), 300)],
    ]
    for hulls in cases:
        got = pack_convex_hulls(hulls)
        ref = _pack_convex_hulls_loop(hulls)
        assert list(got) == list(ref) == list(HULL_MODEL_ARRAYS)
        for k in ref:
            assert got[k].dtype == ref[k].dtype and got[k].shape == ref[k].shape, k
            assert np.array_equal(got[k], ref[k]), k
        for s, h in enumerate(hulls):
            if h is None:
                assert got["shape_vertex_count"][s] == got["shape_face_count"][s] == got["shape_edge_count"][s] == 0
                continue
            v0, f0, e0 = got["shape_vertex_start"][s], got["shape_face_start"][s], got["shape_edge_start"][s]
            assert np.array_equal(got["convex_vertices"][v0 : v0 + h.vertex_count], h.vertices)
            assert np.array_equal(got["convex_face_planes"][f0 : f0 + h.face_count], h.face_planes)
            assert np.array_equal(got["convex_edges"][e0 : e0 + h.edge_count], h.edges)
            for f in range(h.face_count):
                a = got["convex_face_vertex_start"][f0 + f]
                loop = got["convex_face_vertices"][a : a + got["convex_face_vertex_count"][f0 + f]]
                assert np.array_equal(loop, h.face_loop(f))


@pytest.mark.parametrize(
    "points, message",
    [
        (CUBE[:3], "at least 4 non-coplanar vertices"),
        (np.c_[np.random.default_rng(1).normal(size=(12, 2)), np.zeros(12)], "coplanar"),
        (np.outer(np.linspace(0, 1, 6), [1.0, 2.0, 3.0]), "collinear"),
        (np.zeros((5, 3)), "coincide"),
        (np.r_[CUBE, [[np.nan, 0, 0]]], "NaN"),
        (np.zeros((4, 2)), "(n, 3)"),
    ],
)
def test_degenerate_shapes_rejected(points, message):
    from nscd.convex import build_convex_hull

    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        build_convex_hull(points, name="grain 7")
    with pytest.raises(ConfigError, match="grain 7"):
        build_convex_hull(points, name="grain 7")


# ----------------------------------------------------------------------------- vs python-fcl


def _fcl_object(model, shape, pose):
    import fcl

    vs = int(model.shape_vertex_start.numpy()[shape])
    vc = int(model.shape_vertex_count.numpy()[shape])
    fs = int(model.shape_face_start.numpy()[shape])
    fc = int(model.shape_face_count.numpy()[shape])
    verts = model.convex_vertices.numpy()[vs : vs + vc].astype(np.float64)
    fvs = model.convex_face_vertex_start.numpy()
    fvc = model.convex_face_vertex_count.numpy()
    fv = model.convex_face_vertices.numpy()
    tris = []
    for f in range(fs, fs + fc):
        loop = fv[fvs[f] : fvs[f] + fvc[f]]
        for k in range(1, len(loop) - 1):
            tris += [3, loop[0], loop[k], loop[k + 1]]
    geom = fcl.Convex(verts, len(tris) // 4, np.asarray(tris, dtype=np.int64))
    p = np.asarray(pose, np.float32).astype(np.float64)
    q = p[3:7] / np.linalg.norm(p[3:7])
    return fcl.CollisionObject(geom, fcl.Transform(np.array([q[3], q[0], q[1], q[2]]), p[:3]))


def _fcl_signed_distance(oa, ob):
    import fcl

    req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    res = fcl.DistanceResult()
    d = fcl.distance(oa, ob, req, res)
    return d, np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])


def _random_hull(rng, n=40, budget=24, scale=1.0):
    from nscd.convex import build_convex_hull

    p = rng.normal(size=(n, 3)) * rng.uniform(0.5, 1.0, size=3) * scale
    return build_convex_hull(p, max_vertices=budget)


def test_random_convex_pairs_match_fcl(device, rng):
    """Separated pairs: distance within 1e-6 relative (+1e-7 m) of fcl's GJK (float64 on the
    same float32 vertices and poses). Penetrating pairs: depth within 3 % of fcl's EPA depth
    (+1e-5 m) and normals within 3°. One pair in four joins a hull 10 times smaller (a
    fragment on a grain)."""
    from nscd.convex import convex_pair_distance

    n = 48
    hulls = [_random_hull(rng, scale=0.1 if (k % 8 == 1) else 1.0) for k in range(2 * n)]
    model = _model(device, convex=hulls)
    radii = model.shape_radius.numpy()
    quats = _random_quats(rng, 2 * n)
    poses = np.zeros((2 * n, 7))
    poses[:, 3:] = quats
    pairs = np.arange(2 * n).reshape(n, 2)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    # place b along a random direction, then move it to a target signed distance by bisection on fcl
    targets = np.concatenate([rng.uniform(0.01, 0.3, n // 2), -rng.uniform(0.005, 0.05, n - n // 2)])
    for i, (a, b) in enumerate(pairs):
        lo, hi = 0.0, float(radii[a] + radii[b]) * 1.5
        oa = _fcl_object(model, a, poses[a])
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            poses[b, :3] = directions[i] * mid
            d, _, _ = _fcl_signed_distance(oa, _fcl_object(model, b, poses[b]))
            if d < targets[i]:
                lo = mid
            else:
                hi = mid
        poses[b, :3] = directions[i] * hi
    import warp as wp

    X = wp.array(poses.astype(np.float32), dtype=wp.transform, device=device)
    dist, normal = convex_pair_distance(model=model, shape_world_q=X, pair_shape=pairs)
    ref = np.array(
        [_fcl_signed_distance(_fcl_object(model, a, poses[a]), _fcl_object(model, b, poses[b]))[0] for a, b in pairs]
    )
    sep = ref > 0
    assert sep.sum() >= n // 2 - 2 and (~sep).sum() >= n // 2 - 2
    np.testing.assert_allclose(dist[sep], ref[sep], rtol=1e-6, atol=1e-7)
    depth, ref_depth = -dist[~sep], -ref[~sep]
    np.testing.assert_allclose(depth, ref_depth, rtol=0.03, atol=1e-5)
    # fcl normals: direction of the minimum translation, from its witness points on the boundary
    import fcl

    for i in np.nonzero(~sep)[0]:
        a, b = pairs[i]
        oa, ob = _fcl_object(model, a, poses[a]), _fcl_object(model, b, poses[b])
        req = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
        res = fcl.CollisionResult()
        assert fcl.collide(oa, ob, req, res) == 1
        nf = np.asarray(res.contacts[0].normal, float)
        nf /= np.linalg.norm(nf)
        assert normal[i] @ nf > np.cos(np.radians(3.0)), (i, normal[i], nf, dist[i], ref[i])
        assert np.linalg.norm(normal[i]) == pytest.approx(1.0, abs=1e-6)  # float32 face planes


# ----------------------------------------------------------------------------- manifolds


def test_cube_face_face_gives_four_points_on_the_face(device):
    """Cube b resting on cube a with an offset (0.2, 0.1): the overlap rectangle
    x in [-0.3, 0.5], y in [-0.4, 0.5] gives 4 points at its corners, normal +z, gap = -0.01."""
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    model = _model(device, convex=[h, h])
    poses = [[0, 0, 0, 0, 0, 0, 1], [0.2, 0.1, 0.99, 0, 0, 0, 1]]
    c, _ = _narrow(model, poses, [[0, 1]], margin=0.02)
    r = c.numpy()
    assert r["count"] == 4
    np.testing.assert_allclose(r["normal"], np.tile([0, 0, 1.0], (4, 1)), atol=1e-6)
    np.testing.assert_allclose(r["gap"], -0.01, atol=1e-6)
    corners = {(x, y) for x in (-0.3, 0.5) for y in (-0.4, 0.5)}
    got = {(round(float(p[0]), 5), round(float(p[1]), 5)) for p in r["point"]}
    assert got == corners
    np.testing.assert_allclose(r["point"][:, 2], 0.495, atol=1e-6)  # midway between the faces
    assert len(set(r["feature"].tolist())) == 4
    assert np.all((r["feature"] >= 0) & (r["feature"] <= 65535))
    # swapped order: same points, normal reversed (a -> b)
    c2, _ = _narrow(model, poses, [[1, 0]], margin=0.02)
    r2 = c2.numpy()
    assert r2["count"] == 4
    np.testing.assert_allclose(r2["normal"], np.tile([0, 0, -1.0], (4, 1)), atol=1e-6)
    assert np.all(r2["shape_a"] == 1) and np.all(r2["body_a"] == model.shape_body.numpy()[1])


def test_separated_face_contact_within_margin_and_rotated(device, rng):
    """A rotated stack of two boxes 1e-3 apart: 4 points with gap 1e-3 (within the margin),
    normal = the rotated z axis; beyond the margin no contact."""
    from nscd.convex import build_convex_hull

    ha = build_convex_hull(_box(0.5, 0.5, 0.5))
    hb = build_convex_hull(_box(0.3, 0.2, 0.25))
    model = _model(device, convex=[ha, hb])
    q = _random_quats(rng, 1)[0]
    R = _qmat(q)
    pb = R @ np.array([0.1, -0.15, 0.5 + 0.25 + 1e-3])
    poses = [np.r_[0, 0, 0, q], np.r_[pb, q]]
    c, _ = _narrow(model, poses, [[0, 1]], margin=2e-3)
    r = c.numpy()
    assert r["count"] == 4
    np.testing.assert_allclose(r["gap"], 1e-3, atol=2e-6)
    np.testing.assert_allclose(r["normal"], np.tile(R[:, 2], (4, 1)), atol=1e-5)
    c, _ = _narrow(model, poses, [[0, 1]], margin=0.5e-3)
    assert c.numpy()["count"] == 0


def test_tilted_cube_gives_points_with_their_own_gaps(device):
    """Cube b tilted by 0.01 rad about y on cube a: manifold points carry gap = height of the
    incident corner above the top face (analytic), only those within the margin are kept."""
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    big = build_convex_hull(_box(1.0, 1.0, 0.5))  # top face z = 0.5 contains b's footprint
    model = _model(device, convex=[big, h])
    th = 0.01
    q = _rot([0, 1, 0], th)
    R = _qmat(q)
    lowest = min((R @ v)[2] for v in CUBE)
    pb = np.array([0.0, 0.0, 0.5 - lowest + 1e-4])
    c, _ = _narrow(model, [[0, 0, 0, 0, 0, 0, 1], np.r_[pb, q]], [[0, 1]], margin=0.02)
    r = c.numpy()
    assert r["count"] == 4
    bottom = [pb + R @ v for v in CUBE if v[2] < 0]
    expected = sorted(p[2] - 0.5 for p in bottom)
    np.testing.assert_allclose(sorted(r["gap"]), expected, atol=2e-6)


def test_crossed_edges_give_one_point(device):
    """Two cubes standing on edges, crossed at 90°: the minimum axis is the edge-edge axis z,
    depth = sqrt(2) - z_b (analytic), one contact at the crossing point."""
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    model = _model(device, convex=[h, h])
    qa = _rot([0, 1, 0], np.pi / 4)  # a's top is an edge along y
    qb = _rot([1, 0, 0], np.pi / 4)  # b's bottom is an edge along x
    zb = np.sqrt(2.0) - 0.004
    c, _ = _narrow(model, [np.r_[0, 0, 0, qa], np.r_[0, 0, zb, qb]], [[0, 1]], margin=0.01)
    r = c.numpy()
    assert r["count"] == 1
    assert r["gap"][0] == pytest.approx(-0.004, abs=1e-6)
    np.testing.assert_allclose(r["normal"][0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(r["point"][0], [0, 0, np.sqrt(0.5) - 0.002], atol=1e-6)


def test_box_on_plane_gives_four_points(device):
    """Box 1 × 0.6 × 0.4 at 1 mm overlap with the plane z = 0: its 4 bottom corners, gap -1e-3,
    normal a → b (box → plane is -z, plane → box is +z)."""
    from nscd.convex import build_convex_hull

    h = build_convex_hull(_box(0.5, 0.3, 0.2))
    model = _model(device, convex=[h], planes=[0])
    poses = [[0.3, -0.2, 0.199, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, 1]]
    for pair, nz in (([0, 1], -1.0), ([1, 0], 1.0)):
        r = _narrow(model, poses, [pair], margin=0.01)[0].numpy()
        assert r["count"] == 4
        np.testing.assert_allclose(r["gap"], -1e-3, atol=1e-6)
        np.testing.assert_allclose(r["normal"], np.tile([0, 0, nz], (4, 1)), atol=1e-7)
        got = {(round(float(p[0]), 5), round(float(p[1]), 5)) for p in r["point"]}
        assert got == {(round(0.3 + x, 5), round(-0.2 + y, 5)) for x in (-0.5, 0.5) for y in (-0.3, 0.3)}
        np.testing.assert_allclose(r["point"][:, 2], -5e-4, atol=1e-6)


def test_polyhedron_on_plane_reduces_to_four_spread_points(device):
    """A prism on a 12-gon resting on a plane: 12 vertices touch, 4 well-spread ones are kept
    (the quadrilateral covers at least 60 % of the 12-gon's area)."""
    from nscd.convex import build_convex_hull

    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.c_[np.cos(ang), np.sin(ang)]
    verts = np.r_[np.c_[ring, np.full(12, -0.2)], np.c_[ring * 0.8, np.full(12, 0.2)]]
    h = build_convex_hull(verts)
    model = _model(device, convex=[h], planes=[0])
    r = _narrow(model, [[0, 0, 0.2, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, 1]], [[0, 1]], margin=0.01)[0].numpy()
    assert r["count"] == 4
    from scipy.spatial import ConvexHull

    quad = ConvexHull(r["point"][:, :2]).volume
    gon = 0.5 * 12 * np.sin(2 * np.pi / 12)
    assert quad >= 0.6 * gon


def test_sphere_convex_matches_analytic_box_distance(device, rng):
    """Sphere vs rotated box, centres in face, edge and vertex regions and inside: the gap is
    the exact box distance minus the radius (1e-6 relative); the normal points a → b."""
    from nscd.convex import build_convex_hull

    hx = np.array([0.5, 0.3, 0.2])
    h = build_convex_hull(_box(*hx))
    n = 200
    model = _model(device, convex=[h] * n, spheres=[0.1] * n)
    qs = _random_quats(rng, n)
    local = rng.uniform(-1.2, 1.2, size=(n, 3)) * hx
    local[:10] = rng.uniform(-0.9, 0.9, size=(10, 3)) * hx  # inside
    poses = np.zeros((2 * n, 7))
    poses[:, 6] = 1.0
    poses[:n, 3:] = qs
    poses[:n, :3] = rng.uniform(-2, 2, size=(n, 3))
    for i in range(n):
        poses[n + i, :3] = poses[i, :3] + _qmat(qs[i]) @ local[i]
    pairs = np.c_[np.arange(n), n + np.arange(n)]
    pairs[::2] = pairs[::2, ::-1]  # both orders
    r = _narrow(model, poses, pairs, margin=10.0, capacity=4 * n)[0].numpy()
    assert r["count"] == n
    q = np.abs(local) - hx
    dist = np.where(q.max(axis=1) > 0, np.linalg.norm(np.maximum(q, 0), axis=1), q.max(axis=1))
    order = np.argsort(np.minimum(r["shape_a"], r["shape_b"]))
    gap = r["gap"][order]
    np.testing.assert_allclose(gap, dist - 0.1, rtol=1e-6, atol=1e-6)
    # normal from box to sphere centre (outside) flips with the pair order
    for k in order[:50]:
        box, sph = (r["shape_a"][k], r["shape_b"][k]) if r["shape_a"][k] < n else (r["shape_b"][k], r["shape_a"][k])
        if dist[box] <= 1e-3:
            continue
        to_sphere = poses[sph, :3] - (r["point"][k])
        nb = r["normal"][k] if r["shape_a"][k] == box else -r["normal"][k]
        assert nb @ to_sphere > 0


def test_overflow_flag_set_and_capacity_respected(device):
    from nscd.contacts import ContactOverflowError
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    model = _model(device, convex=[h, h])
    poses = [[0, 0, 0, 0, 0, 0, 1], [0.0, 0.0, 0.99, 0, 0, 0, 1]]
    c, _ = _narrow(model, poses, [[0, 1]], margin=0.02, capacity=3)
    assert int(c.overflow.numpy()[0]) == 1
    assert c.contact_count() == 3
    assert np.all(c.shape_b.numpy() == 1)  # the 3 slots were written, nothing beyond
    with pytest.raises(ContactOverflowError):
        c.check_overflow()
    c, _ = _narrow(model, poses, [[0, 1]], margin=0.02, capacity=4)
    assert int(c.overflow.numpy()[0]) == 0 and c.contact_count() == 4


def test_feature_ids_stable_under_small_motion(device):
    from nscd.convex import build_convex_hull

    h = build_convex_hull(CUBE)
    model = _model(device, convex=[h, h])
    a = [0, 0, 0, 0, 0, 0, 1]
    f0 = _narrow(model, [a, [0.2, 0.1, 0.99, 0, 0, 0, 1]], [[0, 1]], margin=0.02)[0].numpy()
    q = _rot([0.3, -0.2, 1.0], 2e-3)
    f1 = _narrow(model, [a, np.r_[0.2003, 0.0998, 0.9902, q]], [[0, 1]], margin=0.02)[0].numpy()
    assert f0["count"] == f1["count"] == 4
    m0 = {int(f): p for f, p in zip(f0["feature"], f0["point"])}
    m1 = {int(f): p for f, p in zip(f1["feature"], f1["point"])}
    assert set(m0) == set(m1)
    for f in m0:  # same feature -> nearby point
        assert np.linalg.norm(m0[f] - m1[f]) < 5e-3


def test_batch_of_10000_pairs(device, rng):
    """10,000 cube pairs (random common rotation, lateral offset, gap in [-0.02, 0.02]):
    every pair gives 4 points with the analytic gap and normal R·z."""
    from nscd.convex import build_convex_hull

    n = 10_000
    h = build_convex_hull(CUBE)
    model = _model(device, convex=[h] * (2 * n))
    q = _random_quats(rng, n)
    g = rng.uniform(-0.02, 0.02, n)
    off = np.c_[rng.uniform(-0.45, 0.45, (n, 2)), 1.0 + g]
    centres = rng.uniform(-50, 50, size=(n, 3))
    poses = np.zeros((2 * n, 7))
    poses[:n, :3] = centres
    poses[:n, 3:] = q
    poses[n:, 3:] = q
    Rz = np.empty((n, 3))
    for i in range(n):
        R = _qmat(q[i])
        poses[n + i, :3] = centres[i] + R @ off[i]
        Rz[i] = R[:, 2]
    pairs = np.c_[np.arange(n), n + np.arange(n)]
    r = _narrow(model, poses, pairs, margin=0.03, capacity=4 * n)[0].numpy()
    assert r["count"] == 4 * n
    counts = np.bincount(r["shape_a"], minlength=n)
    assert np.all(counts[:n] == 4)
    np.testing.assert_allclose(r["gap"], g[r["shape_a"]], atol=2e-5)  # float32 poses at |x| ~ 50 m
    np.testing.assert_allclose(r["normal"], Rz[r["shape_a"]], atol=1e-5)


def test_compound_body_on_plane_through_pipeline(device):
    """A compound (two cubes of one body) resting on a wall through nscd.collision: each piece
    gives its own 4-point face contact (8 contacts of one body), no pair between the pieces."""
    from nscd.collision import CollisionPipeline
    from nscd.convex import build_convex_hull
    from nscd.model import ModelBuilder

    b = ModelBuilder(gravity=(0.0, 0.0, -9.81))
    body = b.add_body(position=(0.0, 0.0, 0.4995), mass=1.0, inertia=(1.0, 1.0, 1.0))
    h = build_convex_hull(CUBE)
    b.add_shape_convex(body=body, hull=h, offset=(-0.5, 0.0, 0.0))
    b.add_shape_convex(body=body, hull=h, offset=(0.5, 0.0, 0.0))
    b.add_wall(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
    model = b.finalize(device)
    pipe = CollisionPipeline(model, margin=0.01)
    contacts = pipe.contacts()
    pipe.collide(model.state(), contacts)
    r = contacts.numpy()
    assert r["count"] == 8
    bodies = np.where(r["body_a"] == body, r["body_a"], r["body_b"])
    assert np.all(bodies == body)
    np.testing.assert_allclose(r["gap"], -5e-4, atol=1e-6)
    xs = sorted(round(float(p[0]), 5) for p in r["point"])
    assert xs == [-1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]


@pytest.mark.parametrize("target", ["cube", "wall", "sphere_hits_cube"])
def test_fast_convex_body_does_not_tunnel_at_large_dt(device, target):
    """A 1 mm cube (or a sphere) at 30 m/s, dt = 1e-4 s (3 mm per step, 3× the cube size) aimed
    at a cube at rest 1 mm away (or at a wall): ``collide(dt=)`` widens the convex pairs'
    margin by both shapes' sweeps, so the pair gets its speculative contact and the PGS
    stops the approach instead of the body passing through in one step. Inelastic impact
    of equal masses: both move on at 15 m/s, in order, overlap < 5 % of the size; the wall
    stops the cube with overlap < 5 % of the size."""
    from nscd.collision import CollisionPipeline
    from nscd.convex import build_convex_hull
    from nscd.model import ModelBuilder, hull_mass_properties
    from nscd.solver import SolverOptions, SolverPGS

    s, v0, dt = 1.0e-3, 30.0, 1.0e-4
    hull = build_convex_hull(CUBE * s)
    vol, _, inertia = hull_mass_properties(hull)
    rho = 2650.0
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0), friction=[[0.0, 0.0], [0.0, 0.0]])
    if target == "sphere_hits_cube":
        r = 0.5 * s * (6.0 / np.pi) ** (1.0 / 3.0)  # same volume (mass) as the cube
        b.add_spheres(
            positions=[[-2.0 * s - (r - 0.5 * s), 0.0, 0.0]], radii=r, density=rho, velocities=[[v0, 0.0, 0.0]]
        )
    else:
        proj = b.add_bodies(
            positions=[[-2.0 * s, 0.0, 0.0]], masses=[rho * vol], inertias=[rho * inertia], velocities=[[v0, 0.0, 0.0]]
        )
        b.add_shapes_convex(bodies=proj, hulls=[hull])
    if target == "wall":
        b.add_wall(point=(0.5 * s, 0.0, 0.0), normal=(-1.0, 0.0, 0.0))
    else:
        tgt = b.add_bodies(positions=[[0.0, 0.0, 0.0]], masses=[rho * vol], inertias=[rho * inertia])
        b.add_shapes_convex(bodies=tgt, hulls=[hull])
    model = b.finalize(device)
    pipe = CollisionPipeline(model)
    assert pipe.margin < 0.1 * s  # the margin alone is far below the 1 mm gap
    contacts = pipe.contacts()
    solver = SolverPGS(
        model, contact_capacity=pipe.contact_capacity, options=SolverOptions(iterations=200, tolerance=1e-9)
    )
    state = model.state()
    for _ in range(5):
        pipe.collide(state, contacts, dt=dt, check=True)
        solver.step(state, state, contacts, dt)
    x = state.body_q.numpy()[:, 0]
    v = state.body_v.numpy()[:, 0]
    rp = r if target == "sphere_hits_cube" else 0.5 * s
    if target == "wall":
        assert x[0] + rp < 0.5 * s + 0.05 * s  # stopped at the wall
        assert abs(v[0]) < 0.01 * v0
    else:
        overlap = (x[0] + rp) - (x[1] - 0.5 * s)
        assert overlap < 0.05 * s
        assert x[0] < x[1]
        np.testing.assert_allclose(v, [0.5 * v0, 0.5 * v0], rtol=0.02)
