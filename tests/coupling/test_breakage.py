"""The breakage hook (coupling/breakage/hook.py) on small NSCD assemblies: configs, eq. 3, a single
loaded grain breaking above its strength and not at 50 % of it, mass bookkeeping and no NaN
over 100 breakage events, event records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from coupling.breakage.hook import (
    BreakageHook,
    CrushingConfig,
    PdConfig,
    crushing_configs,
    crushing_summary,
    initial_gc,
)
from coupling.io.records import RecordsWriter
from coupling.jobs.run import TriaxialRun
from coupling.sim.simulation import NWALLS, Simulation
from coupling.sim.scene import scene_from_dict
from coupling.breakage.screening import crushing_force
from coupling.triaxial.specimen import Specimen
from geometry.checks import ConfigError

#: PD settings of these tests: coarse lattice (h = 0.1 d, ~480 points per grain), Table 1 rate,
#: 10 N per load step. Under a diametral pair of contact forces this PD splits a 1 mm sphere
#: with G_c = 15 J/m^2 between 55 N and 77 N (coupling.breakage.screening.calibrate_contact_coefficient:
#: kappa in (1.41, 2.0)); kappa = 1.7 is the estimate used for F_c.
PD = {"spacing_ratio": 0.1, "load_step_time": 6.25e-6, "iterations_per_load_step": 500}
KAPPA = 1.7


def test_table1_defaults_and_errors():
    c, p = CrushingConfig(), PdConfig()
    assert (c.screening_interval_steps, c.relax_steps, c.force_threshold_fraction) == (600, 600, 0.8)
    assert (c.gc0, c.weibull_modulus, c.min_diameter, c.unbalanced_limit) == (15.0, 3.1, 0.25e-3, 0.02)
    assert (p.spacing_ratio, p.horizon_ratio, p.loading_rate, p.iterations_per_load_step) == (0.055, 3.015, 1.6e6, 500)
    assert c.fines_fraction == 0.03 and c.convexity_threshold == 0.85 and c.convex_diameter == 1.0e-3
    sc = scene_from_dict({"effects": ["crushing"], "crushing": {"gc0": 30.0, "reference_diameter": 1.7e-3}})
    c2, _ = crushing_configs(sc)
    assert c2.gc0 == 30.0 and c2.reference_volume == pytest.approx(math.pi / 6 * 1.7e-3**3)
    with pytest.raises(ConfigError, match=r"crushing\.force_threshold_fraction.*allowed range.*in s\.toml"):
        crushing_configs(
            scene_from_dict({"effects": ["crushing"], "crushing": {"force_threshold_fraction": -1}}), source="s.toml"
        )
    with pytest.raises(ConfigError, match=r"pd\.spacing.*known keys"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "pd": {"spacing": 0.1}}), source="s.toml")
    with pytest.raises(ConfigError, match=r"pd\.iterations_per_load_step"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "pd": {"iterations_per_load_step": 0}}))
    assert p.fast_math  # default on (CUDA only; the CPU ignores it)
    assert not crushing_configs(scene_from_dict({"effects": ["crushing"], "pd": {"fast_math": False}}))[1].fast_math
    with pytest.raises(ConfigError, match=r"fast_math"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "pd": {"fast_math": "yes"}}))
    # CoACD settings of docs/study.md and the bounded decomposition
    assert (c.decomposition_threshold, c.decomposition_smoothing, c.decomposition_time_limit) == (0.1, 15, 30.0)
    with pytest.raises(ConfigError, match=r"crushing\.decomposition_time_limit.*allowed range"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "crushing": {"decomposition_time_limit": -1.0}}))
    with pytest.raises(ConfigError, match=r"crushing\.decomposition_smoothing"):
        crushing_configs(scene_from_dict({"effects": ["crushing"], "crushing": {"decomposition_smoothing": 500}}))


def test_initial_gc_is_eq3():
    cfg = CrushingConfig(gc0=15.0, weibull_modulus=3.1, reference_diameter=1e-3)
    n = 40000
    v0 = cfg.reference_volume
    gc = initial_gc(np.arange(n), np.full(n, v0), cfg, seed=3)
    # G_c/G_c0 = [-ln U]^(2/psi): median (ln 2)^(2/psi), P(G_c < G_c0) = 1 - 1/e
    assert np.median(gc) / 15.0 == pytest.approx(math.log(2.0) ** (2 / 3.1), rel=0.02)
    assert np.mean(gc < 15.0) == pytest.approx(1 - math.exp(-1), abs=0.01)
    # same grain id, same draw; volume effect (V/V0)^(-2/psi)
    g8 = initial_gc(np.arange(n), np.full(n, 8 * v0), cfg, seed=3)
    np.testing.assert_allclose(g8 / gc, 8.0 ** (-2 / 3.1), rtol=1e-12)
    det = initial_gc(np.arange(3), np.full(3, v0), CrushingConfig(weibull_draw=False), seed=0)
    np.testing.assert_allclose(det, 15.0)


class _Protocol:
    """The two protocol calls a hook makes (strain for the records, pause after an exchange)."""

    def __init__(self):
        self.paused = 0

    def axial_strain(self):
        return 0.0

    def pause(self, steps):
        self.paused = max(self.paused, steps)


def _column(tmp_path, *, top_force, crushing=None, n=3, d=1.0e-3):
    """n spheres stacked on the bottom wall in a tight box, pressed by a force-controlled top wall."""
    r = 0.5 * d
    scene = scene_from_dict(
        {
            "name": "column",
            "seed": 2,
            "effects": ["friction", "crushing"],
            "crushing": {"crushing_coefficient": KAPPA, "weibull_draw": False, "relax_steps": 50, **(crushing or {})},
            "pd": PD,
            "nscd": {"iterations": 200},
            "triaxial": {"wall_speed_limit": 0.05},
        }
    )
    gap = 1e-6
    pos = np.array([[0.0, 0.0, r + 2 * r * k] for k in range(n)])
    walls = np.array([-r - gap, r + gap, -r - gap, r + gap, 0.0, 2 * r * n])
    sp = Specimen(positions=pos, diameters=np.full(n, d), wall_position=walls)
    sim = Simulation.from_specimen(scene, sp, platen_kinematic=False)
    loads = np.zeros(NWALLS)
    loads[5] = top_force
    for _ in range(300):
        sim.set_wall_loads(loads)
        sim.set_wall_velocities(np.zeros(NWALLS))
        sim.step()
    rec = RecordsWriter(tmp_path / "r.h5", mode="w")
    run = TriaxialRun(scene=scene, sim=sim, protocol=_Protocol(), records=rec)
    hook = BreakageHook.from_scene(scene)
    hook.gc_of(sim.bodies)
    for i in sim.bodies.ids:  # only the middle grain is weak
        hook.gc[int(i)] = 15.0 if int(i) == n // 2 else 1.0e6
    return scene, sim, run, hook


@pytest.mark.parametrize("fraction", [1.5, 0.5])
def test_single_loaded_grain_breaks_above_its_strength_only(tmp_path, fraction):
    fc = crushing_force(1.0e-3, 15.0, 100.0e9, KAPPA)
    # threshold lowered so that the 50 % grain is analysed by PD too (and found intact)
    scene, sim, run, hook = _column(tmp_path, top_force=fraction * fc, crushing={"force_threshold_fraction": 0.3})
    c = sim.contacts_numpy()
    from coupling.breakage.screening import grain_contact_forces

    loads = grain_contact_forces(c, n_walls=NWALLS, n_grains=3)
    assert loads.max_force[1] == pytest.approx(fraction * fc, rel=0.02)  # the column carries the load
    mass0 = sim.bodies.mass.sum()
    keys = sim.model.body_key
    on_parent = (keys[c["body_a"]] == 1) | (keys[c["body_b"]] == 1)
    parent_gap = float(c["gap"][on_parent].min())
    info = hook(run)
    assert info["candidates"] == 1
    if fraction > 1:
        assert info["broken"] == 1 and info["children"] >= 2
        assert len(sim.bodies) == 2 + info["children"]
        assert run.protocol.paused == 50
        fines = hook.fines_mass
        assert (sim.bodies.mass.sum() + fines) / mass0 == pytest.approx(1.0, rel=1e-9)
        ev = run.records.h5["events"]["breakage"]
        assert int(ev.attrs["rows"]) == 1 and int(ev["parent"][0]) == 1
        kids = json.loads(ev["children"][0])
        assert sorted(kids) == sorted(int(i) for i in sim.bodies.ids if i >= 3)
        vm = json.loads(ev["child_volumes"][0])
        vg = json.loads(ev["child_geometric_volumes"][0])
        assert ev["volume_gap"][0] == pytest.approx(sum(vm) - sum(vg), rel=1e-12)
        assert sum(vm) + ev["fines_volume"][0] == pytest.approx(math.pi / 6 * 1e-9, rel=1e-12)
        gcs = json.loads(ev["child_gc"][0])
        for v, g in zip(vm, gcs):
            assert g == pytest.approx(15.0 * (v / (math.pi / 6 * 1e-9)) ** (-2 / 3.1), rel=1e-12)
        # no new overlap: the children's contacts (NSCD narrow phase) are no deeper than the
        # parent's were, within the solver's gap tolerance
        sim.pipeline.collide(sim.state_in, sim.contacts, check=True)
        c2 = sim.contacts.numpy()
        keys2 = sim.model.body_key
        new = np.isin(keys2[c2["body_a"]], kids) | np.isin(keys2[c2["body_b"]], kids)
        assert new.any()
        assert float(c2["gap"][new].min()) >= min(parent_gap, 0.0) - sim.solver.gap_tolerance
        # children start at rest; the relaxation steps keep everything finite
        vel, avel = sim.grain_velocities()
        assert np.all(vel[2:] == 0) and np.all(avel[2:] == 0)
        for _ in range(50):
            sim.step()
        pos, _q = sim.grain_poses()
        assert np.all(np.isfinite(pos)) and np.all(np.isfinite(sim.grain_velocities()[0]))
        s = crushing_summary(run.records.h5, bodies_end=len(sim.bodies))
        assert s["crushing_events"] == 1 and s["breakage_ratio"] == info["children"]
        assert s["volume_gap_sum_m3"] == pytest.approx(ev["volume_gap"][0])
    else:
        assert info["broken"] == 0 and len(sim.bodies) == 3
        assert "breakage" not in run.records.h5["events"]
    assert int(run.records.h5["events"]["screening"].attrs["rows"]) == 1
    run.records.close()


def test_mass_bookkeeping_and_no_nan_over_100_breakage_events(tmp_path):
    """Fast synthetic loop of 100 breakages in 11 screenings: each of the (up to) 10 largest grains is
    split by a random plane through its centre (its lattice points, h = 0.15 d_eq), 2 % of it
    turned to fines, its two halves replaced by child bodies (coupling.breakage.replacement); one model
    rebuild per screening, then 10 NSCD steps of relaxation under gravity in a box of
    fixed walls (force-controlled walls at 0.2-1 MPa agitate this 8-grain box until the convex
    narrow phase lets overlaps grow: an NSCD matter, see docs/coupling.md)."""
    from benchmarks.bench_coupling import split_children

    rng = np.random.default_rng(5)
    scene = scene_from_dict(
        {"name": "loop", "seed": 1, "effects": ["friction", "crushing", "gravity"], "nscd": {"iterations": 200}}
    )
    d = 1.0e-3
    g = np.array([[x, y, z] for x in range(2) for y in range(2) for z in range(2)], dtype=float)
    pos = (g + 0.5) * d * 1.02
    walls = np.array([0.0, 2.04 * d, 0.0, 2.04 * d, 0.0, 2.04 * d])
    sim = Simulation.from_specimen(scene, Specimen(positions=pos, diameters=np.full(8, d), wall_position=walls))
    rho = sim.density
    mass0 = float(sim.bodies.mass.sum())
    fines_mass = 0.0
    gaps = []
    wall_load = np.zeros(NWALLS)
    events = 0
    for screening in range(11):  # like the hook: all breakages of one screening, one model rebuild
        bt = sim.bodies
        rows = np.argsort(-bt.volume, kind="stable")[: min(10, 100 - events)]
        children = split_children(sim, rows, rng, spacing_ratio=0.15)  # fines: < 3 % of the parent
        replacements = {}
        for row in rows:
            kids = children[int(bt.ids[row])]
            fines_mass += rho * (bt.volume[row] - sum(k.material_volume for k in kids))
            gaps.append(sum(k.material_volume - k.geometric_volume for k in kids))
            replacements[int(bt.ids[row])] = [k.new_body() for k in kids]
            events += 1
        sim.replace_bodies(replacements)
        for _ in range(10):
            sim.set_wall_loads(wall_load)
            sim.set_wall_velocities(np.zeros(NWALLS))
            sim.step()
        pos_now, quat_now = sim.grain_poses()
        assert np.all(np.isfinite(pos_now)) and np.all(np.isfinite(quat_now)), f"NaN after screening {screening}"
    assert events == 100
    vel, avel = sim.grain_velocities()
    assert np.all(np.isfinite(vel)) and np.all(np.isfinite(avel))
    assert len(sim.bodies) == 8 + 100
    assert sim.bodies.generation.max() >= 3
    assert (float(sim.bodies.mass.sum()) + fines_mass) / mass0 == pytest.approx(1.0, rel=1e-9)
    assert fines_mass > 0 and all(gp >= -1e-18 for gp in gaps)
    # every body stays inside the box
    assert np.all(pos_now > sim.wall_positions()[[0, 2, 4]] - 1e-4) and np.all(
        pos_now < sim.wall_positions()[[1, 3, 5]] + 1e-4
    )


def test_hook_state_round_trip_through_a_snapshot(tmp_path):
    from coupling.io.records import read_snapshot

    h = BreakageHook(crushing=CrushingConfig(), pd=PdConfig(), young_modulus=1e11, poisson_ratio=0.15, density=2650.0)
    h.gc = {3: 1.5, 7: 2.5, 11: 40.0}
    h.counts["broken"] = 4
    h.timings["pd"] = 3.25
    h.fines_mass = 1.0e-6
    with RecordsWriter(tmp_path / "s.h5", mode="w") as w:
        w.write_snapshot(10, {"hooks": {"0": h.state()}})
    h2 = BreakageHook(crushing=CrushingConfig(), pd=PdConfig(), young_modulus=1e11, poisson_ratio=0.15, density=2650.0)
    h2.load_state(read_snapshot(tmp_path / "s.h5")["hooks"]["0"])
    assert h2.gc == h.gc and h2.counts == h.counts and h2.timings == h.timings and h2.fines_mass == h.fines_mass
