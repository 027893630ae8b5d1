"""The geometry phase in worker processes (coupling/breakage/geometry_pool.py, ``[crushing] geometry_workers``):
the same child shapes bit for bit as the serial loop (convex, polyhedral-parent and CoACD
fragments), in the hook too; config validation; workers that import no Warp."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from coupling.breakage.geometry_pool import GeometryPool, automatic_workers, usable_cpus
from coupling.breakage.hook import CrushingConfig, crushing_configs
from coupling.breakage.pd_exchange import FragmentPoints, grain_lattice
from coupling.breakage.replacement import ReplacementOptions, children_from_fragments
from coupling.sim.scene import scene_from_dict
from geometry.checks import ConfigError

OPTS = ReplacementOptions(weibull_modulus=3.1, max_pieces=4, seed=7)


def _fragments(pts, h, masks):
    return [FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3) for m in masks]


def _unrotated_sphere(fragments, *, volume, gc, radius) -> dict:
    """children_from_fragments keywords but options: a sphere at the origin, unrotated, broken into ``fragments``."""
    return dict(
        fragments=fragments,
        parent_position=np.zeros(3),
        parent_orientation=np.array([0, 0, 0, 1.0]),
        parent_volume=volume,
        parent_gc=gc,
        parent_radius=radius,
        parent_pieces=None,
    )


def _grains() -> list:
    """Broken grains of every kind (children_from_fragments keywords but options): a sphere in
    three convex pieces, a polyhedral child split in two, a 1.6 mm sphere with an L-shaped
    (CoACD compound) fragment, a sphere split by a rough plane (the hulls overlap: separation)."""
    rng = np.random.default_rng(3)
    out = []
    d = 0.9e-3
    V = math.pi / 6 * d**3
    pts, h = grain_lattice(volume=V, spacing_ratio=0.12, radius=0.5 * d)
    a, b = pts[:, 0] > 0.1 * d, pts[:, 1] > -0.05 * d
    q = rng.normal(size=4)
    out.append(
        dict(
            fragments=_fragments(pts, h, (a, ~a & b, ~a & ~b)),
            parent_position=np.array([1e-3, 2e-3, -1e-3]),
            parent_orientation=q / np.linalg.norm(q),
            parent_volume=V,
            parent_gc=15.0,
            parent_radius=0.5 * d,
            parent_pieces=None,
        )
    )
    kid = children_from_fragments(
        out[0]["fragments"],
        parent_position=np.zeros(3),
        parent_orientation=np.array([0, 0, 0, 1.0]),
        parent_volume=V,
        parent_gc=15.0,
        parent_radius=0.5 * d,
        options=OPTS,
    )[0]
    p2, h2 = grain_lattice(volume=kid.material_volume, spacing_ratio=0.12, pieces=kid.pieces)
    cut = p2 @ np.array([0.3, -0.5, 0.8]) > 0.0
    out.append(
        dict(
            fragments=_fragments(p2, h2, (cut, ~cut)),
            parent_position=kid.position,
            parent_orientation=kid.orientation,
            parent_volume=kid.material_volume,
            parent_gc=kid.gc,
            parent_radius=0.0,
            parent_pieces=kid.pieces,
        )
    )
    d3 = 1.6e-3
    V3 = math.pi / 6 * d3**3
    p3, h3 = grain_lattice(volume=V3, spacing_ratio=0.09, radius=0.5 * d3)
    L = (p3[:, 0] < 0) | (p3[:, 1] < 0)
    out.append(_unrotated_sphere(_fragments(p3, h3, (L, ~L)), volume=V3, gc=12.0, radius=0.5 * d3))
    rough = pts @ np.array([0.0, 0.6, 0.8]) + 0.06 * d * np.sin(pts[:, 0] * 9e3) > 0
    out.append(_unrotated_sphere(_fragments(pts, h, (rough, ~rough)), volume=V, gc=20.0, radius=0.5 * d))
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert len(x.pieces) == len(y.pieces)
        for (v1, f1), (v2, f2) in zip(x.pieces, y.pieces):
            assert np.array_equal(v1, v2) and np.array_equal(f1, f2)
        for k in ("position", "orientation", "centroid_parent_frame", "inertia_per_density"):
            assert np.array_equal(getattr(x, k), getattr(y, k)), k
        for k in (
            "material_volume",
            "geometric_volume",
            "gc",
            "convexity",
            "equivalent_diameter",
            "shrink",
            "compound",
            "decomposition_fallback",
            "points",
        ):
            assert getattr(x, k) == getattr(y, k), k


@pytest.fixture(scope="module")
def grains():
    return _grains()


def _loaded_modules(_x=None):
    return sorted(m for m in ("warp", "coacd", "coupling.breakage.replacement") if m in sys.modules)


def _blas_threads(_x=None):
    from coupling.breakage.geometry_pool import _openblas_controls

    return [g() for g, _s in _openblas_controls()]


def test_pool_gives_the_serial_children_bit_for_bit(grains):
    jobs = [dict(g, options=OPTS) for g in grains]
    serial = [children_from_fragments(**j) for j in jobs]
    assert any(k.compound for kids in serial for k in kids)  # a CoACD compound is among them
    assert any(k.shrink < 1.0 for kids in serial for k in kids) or any(
        k.geometric_volume < k.material_volume for kids in serial for k in kids
    )
    with GeometryPool(2, min_jobs=1, min_start_jobs=1) as pool:
        par = pool.map(jobs)
        assert pool.started and pool.size == 2 and pool.last_workers == 2 and pool.start_time > 0
        again = pool.map(jobs[::-1])[::-1]  # another order, the warm pool
        # the workers came from the forkserver: no Warp (the replacement code is preloaded)
        mods = pool._executor.submit(_loaded_modules).result()
        assert "warp" not in mods and "coupling.breakage.replacement" in mods
        assert all(n == 1 for n in pool._executor.submit(_blas_threads).result())  # BLAS on one thread there
    assert not pool.started
    for a, b, c in zip(serial, par, again):
        _assert_same(a, b)
        _assert_same(a, c)
    assert [[k.gc for k in kids] for kids in serial] == [[k.gc for k in kids] for kids in par]


def test_small_jobs_stay_serial_and_worker_counts(grains):
    pool = GeometryPool(0)  # automatic; default thresholds
    out = pool.map([dict(grains[0], options=OPTS)])
    assert not pool.started and pool.last_workers == 1 and len(out) == 1
    out = pool.map([dict(g, options=OPTS) for g in grains[:2]])  # 2 < MIN_START_JOBS: no start for these
    assert not pool.started and len(out) == 2
    assert GeometryPool(1, min_jobs=1, min_start_jobs=1).map([dict(g, options=OPTS) for g in grains[:2]])
    assert automatic_workers() == min(usable_cpus(), 8) >= 1
    assert pool.map([]) == []


def test_geometry_workers_config():
    assert CrushingConfig().geometry_workers == 0
    assert CrushingConfig(geometry_workers=1).geometry_workers == 1
    c, _ = crushing_configs(scene_from_dict({"effects": ["crushing"], "crushing": {"geometry_workers": 4}}))
    assert c.geometry_workers == 4
    with pytest.raises(ConfigError, match=r"crushing\.geometry_workers.*allowed range \[0, 256\].*in s\.toml"):
        crushing_configs(
            scene_from_dict({"effects": ["crushing"], "crushing": {"geometry_workers": -1}}), source="s.toml"
        )
    with pytest.raises(ConfigError, match=r"crushing\.geometry_workers.*integer"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "crushing": {"geometry_workers": 1.5}}))
    with pytest.raises(ConfigError, match=r"geometry_workers.*number"):
        CrushingConfig(geometry_workers=True)
    with pytest.raises(ConfigError, match=r"geometry_workers.*allowed range"):
        CrushingConfig(geometry_workers=1000)


def test_hook_exchange_is_the_same_with_workers(tmp_path, monkeypatch):
    """A screening whose three candidates all break (PD replaced by plane splits of their
    lattices): the bodies after the exchange, their G_c and the event rows are the same with
    geometry_workers = 1 and with a pool of 2."""
    from coupling.breakage.pd_exchange import BatchResult, GrainBreakage

    from test_breakage import _column

    def fake_analyse(self, cases):
        grains = []
        for c in cases:
            pts, h = grain_lattice(volume=c.volume, spacing_ratio=0.15, radius=c.radius, pieces=c.pieces)
            s = pts @ np.array([0.6, 0.0, 0.8]) + 1e-5 * c.body_id
            frs = _fragments(pts, h, (s <= 0, s > 0))
            grains.append(
                GrainBreakage(
                    body_id=c.body_id,
                    broken=True,
                    fragments=frs,
                    fines_volume=0.0,
                    fines_count=0,
                    grain_volume=len(pts) * h**3,
                    spacing=h,
                    points=len(pts),
                    iterations=1,
                    load_steps=1,
                    load_factor=1.0,
                    max_contact_force=1.0,
                    broken_bonds=1,
                )
            )
        return BatchResult(grains=grains, points=sum(g.points for g in grains))

    from coupling.breakage.hook import BreakageHook
    from coupling.breakage.screening import crushing_force

    monkeypatch.setattr(BreakageHook, "analyse", fake_analyse)
    fc = crushing_force(1.0e-3, 15.0, 100.0e9, 1.7)
    results = []
    for workers in (1, 2):
        scene, sim, run, hook = _column(
            tmp_path / f"w{workers}",
            top_force=1.5 * fc,
            crushing={"force_threshold_fraction": 0.3, "geometry_workers": workers},
        )
        for i in sim.bodies.ids:
            hook.gc[int(i)] = 15.0
        if workers > 1:
            hook.geometry_pool = GeometryPool(workers, min_jobs=1, min_start_jobs=1)
        info = hook(run)
        assert info["broken"] == 3 and info["children"] == 6
        assert hook.geometry_pool.last_workers == workers
        hook.close()
        bt = sim.bodies
        results.append(
            (
                list(bt.ids),
                bt.mass.copy(),
                bt.volume.copy(),
                [[v.copy() for v, _f in p] for p in bt.pieces],
                dict(hook.gc),
                sim.grain_poses(),
            )
        )
        run.records.close()
    (ids1, m1, v1, p1, gc1, pose1), (ids2, m2, v2, p2, gc2, pose2) = results
    assert ids1 == ids2 and gc1 == gc2
    assert np.array_equal(m1, m2) and np.array_equal(v1, v2)
    assert all(np.array_equal(a, b) for pa, pb in zip(p1, p2) for a, b in zip(pa, pb))
    assert all(np.array_equal(a, b) for a, b in zip(pose1, pose2))


def test_single_blas_thread_restores_the_thread_count():
    from coupling.breakage.geometry_pool import _openblas_controls, single_blas_thread

    import numpy as np

    ctl = _openblas_controls()
    if "openblas" in np.show_config(mode="dicts")["Build Dependencies"]["blas"]["name"].lower():
        assert ctl, "numpy links OpenBLAS, but no openblas_set_num_threads was found in this process"
    before = [g() for g, _s in ctl]
    with single_blas_thread():
        assert all(g() == 1 for g, _s in ctl)
    assert [g() for g, _s in ctl] == before
