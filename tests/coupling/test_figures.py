"""Every paper figure renders from a small fixture sweep (files exist and are non-empty)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coupling.post import analysis as an
from coupling.post import figures as fg
from coupling.post import figures_common, figures_contacts, figures_grading, figures_stress, rundata


def _snapshot(rng, strain, n_orig, n_child, *, contacts=True, d0=1.0e-3):
    """A hand-made snapshot: n_orig 1 mm spheres and n_child fragments on a grid box."""
    n = n_orig + n_child
    ids = np.arange(n)
    gen = np.r_[np.zeros(n_orig, int), np.ones(n_child, int)]
    vol = np.r_[np.full(n_orig, np.pi / 6 * d0**3), np.pi / 6 * (d0 * rng.uniform(0.3, 0.8, n_child)) ** 3]
    d = an.equivalent_diameter(vol)
    ps = d[:, None] * np.c_[rng.uniform(0.7, 1.0, n), np.ones(n), rng.uniform(1.0, 1.4, n)]
    ps[:n_orig] = d0
    sph = np.r_[np.ones(n_orig), rng.uniform(0.6, 0.9, n_child)]
    pos = rng.uniform(0, 5e-3, size=(n, 3))
    snap = fg.Snapshot(
        strain=strain,
        time=strain / 4.41,
        body_id=ids,
        parent_id=np.where(gen == 0, -1, 0),
        generation=gen,
        volume=vol,
        principal_sizes=ps,
        sphericity=sph,
        position=pos,
        box_volume=1.25e-7 * (1 - 0.5 * strain),
    )
    if contacts:
        m = 4 * n
        a = rng.integers(0, n, m)
        b = rng.integers(0, n, m)
        keep = a != b
        a, b = a[keep], b[keep]
        a = np.r_[a, [0, 1]]
        b = np.r_[b, [10_000, 10_001]]  # two wall contacts (ids not among the grains)
        nrm = pos[b % n] - pos[a]
        nrm[-2:] = [0, 0, 1]
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        # anisotropic forces: larger along z, growing with strain
        fn = rng.exponential(1.0, a.size) * (1 + 3 * strain * nrm[:, 2] ** 2) * 5.0
        snap.contact_a, snap.contact_b, snap.normal = a, b, nrm
        snap.force = nrm * fn[:, None] + 0.1 * rng.normal(size=(a.size, 3))
        snap.point = pos[a]
    return snap


def _run(rng, *, b, sigma3, crushable, contacts=True, n=40):
    strains = np.linspace(0.0, 0.5, 6)
    eps = np.linspace(0.0, 0.5, 101)
    ratio = 1 + (2.5 + b) * (1 - np.exp(-eps / 0.04))
    s3 = np.full_like(eps, sigma3)
    s1 = ratio * s3
    s2 = s3 + b * (s1 - s3)
    ev = (0.02 if crushable else -0.05) * np.tanh(eps / 0.1)
    snaps = []
    for k, e in enumerate(strains):
        nc = int(12 * k) if crushable else 0
        snaps.append(_snapshot(rng, e, n - (k if crushable else 0), nc, contacts=contacts))
        if crushable:
            snaps[-1].fines_volume = 0.01 * k * np.pi / 6 * 1e-9
    events = None
    if crushable:
        ne = 30
        es = np.sort(rng.uniform(0.0, 0.5, ne))
        events = fg.Events(
            time=es / 4.41,
            strain=es,
            parent=rng.integers(0, n, ne),
            parent_volume=np.pi / 6 * (1e-3 * rng.uniform(0.4, 1.0, ne)) ** 3,
            n_children=rng.integers(2, 6, ne),
            fines_volume=np.full(ne, 1e-12),
        )
    return fg.RunData(
        name=f"b{b}_s{sigma3 / 1e6:g}{'' if crushable else '_nc'}",
        b=b,
        sigma3=sigma3,
        crushable=crushable,
        series={
            "time": eps / 4.41,
            "axial_strain": eps,
            "volumetric_strain": ev,
            "sigma1": s1,
            "sigma2": s2,
            "sigma3": s3,
            "b": np.full_like(eps, b),
        },
        snapshots=snaps,
        events=events,
    )


@pytest.fixture(autouse=True)
def _low_dpi(monkeypatch):
    monkeypatch.setattr(figures_common, "DPI", 50)  # same drawing, smaller PNG: keeps the suite fast


@pytest.fixture(scope="module")
def sweep():
    rng = np.random.default_rng(7)
    runs = [_run(rng, b=b, sigma3=12e6, crushable=True) for b in (0.0, 0.5, 1.0)]
    runs.append(_run(rng, b=0.0, sigma3=12e6, crushable=False))
    runs.append(_run(rng, b=0.0, sigma3=1.5e6, crushable=True))
    return runs


@pytest.mark.parametrize("name", sorted(fg.FIGURES))
def test_every_figure_renders(sweep, tmp_path, name):
    table = fg.FIGURES[name](sweep, tmp_path)
    assert len(table.files) == 2
    for f in table.files:
        p = tmp_path / f.split("/")[-1]
        assert p.exists() and p.stat().st_size > 1000, p
    assert table.rows, "no plotted numbers recorded"
    for row in table.rows:
        assert len(row["y"]) > 0


def test_tables_hold_plotted_numbers(sweep, tmp_path):
    tables = [fg.fig04_stress_ratio(sweep, tmp_path), fg.fig13_coordination(sweep, tmp_path)]
    jpath, cpath = fg.write_tables(tables, tmp_path)
    data = json.loads(jpath.read_text())
    row = next(r for r in data[0]["series"] if r["series"] == sweep[0].label)
    s = sweep[0].series
    assert np.allclose(row["y"], an.stress_ratio(s["sigma1"], s["sigma2"], s["sigma3"]))
    z_row = next(r for r in data[1]["series"] if r["series"] == sweep[0].label)
    if "Zm" in s:  # Fig. 13 draws the recorded series
        assert np.allclose(z_row["y"], s["Zm"][np.isfinite(s["Zm"])])
    else:  # records without it: the snapshots, with the run's definition (walls hold grains)
        z0 = rundata._zm_of_snapshot(sweep[0].snapshots[0], *sweep[0].snapshots[0].grain_pairs()[:2])[0]
        assert z_row["y"][0] == pytest.approx(z0)
    lines = cpath.read_text().splitlines()
    assert lines[0] == "figure,panel,series,x_name,y_name,x,y"
    assert len(lines) - 1 == sum(len(r["y"]) for t in data for r in t["series"])


def test_missing_data_is_reported_not_faked(tmp_path):
    rng = np.random.default_rng(3)
    nc_only = [_run(rng, b=0.0, sigma3=6e6, crushable=False, contacts=False)]
    for fn in (fg.fig07_hardin, fg.fig09_crushing_rate, fg.fig12_breakage_ratio, fg.fig13_coordination):
        with pytest.raises(fg.MissingData):
            fn(nc_only, tmp_path)
    # the macroscopic figures still render for an NC run
    assert fg.fig04_stress_ratio(nc_only, tmp_path).files


def test_snapshot_grain_pairs_drop_walls_and_merge():
    snap = fg.Snapshot(
        strain=0.0,
        time=0.0,
        body_id=np.array([0, 1, 2]),
        parent_id=np.full(3, -1),
        generation=np.zeros(3, int),
        volume=np.ones(3),
        principal_sizes=np.ones((3, 3)),
        sphericity=np.ones(3),
        position=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]),
        contact_a=np.array([0, 0, 1, 2]),
        contact_b=np.array([1, 1, 99, 0]),
        normal=np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, -1, 0.0]]),
        force=np.array([[1, 0, 0], [2, 0, 0], [0, 0, 5], [0, 0, 0.0]]),
        box_volume=1.0,
    )
    a, b, n, f, fn, branch = snap.grain_pairs()
    assert list(a) == [0] and list(b) == [1]  # wall contact dropped, zero-force pair dropped
    assert fn[0] == pytest.approx(3.0) and np.allclose(branch[0], [1, 0, 0])


#: the 12 triangles of the cube with vertices [x, y, z] for x, y, z in (-1, 1), index 4x + 2y + z
CUBE_FACES = np.array(
    [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
)


def _write_record(path, rng, *, b, sigma3, crushable, n=30, with_parent_volume=True):
    """A small run record written with coupling.io.records (the project's writer)."""
    from coupling.io.records import RecordsWriter

    scene = {
        "name": path.parent.name,
        "effects": ["friction", "servo_walls", "contact_output"] + (["crushing"] if crushable else []),
        "triaxial": {"b": b, "sigma3": sigma3},
        "material": {"friction": 0.3},
    }
    run = _run(rng, b=b, sigma3=sigma3, crushable=crushable, n=n)
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    with RecordsWriter(path, scene_dict=scene) as w:
        s = run.series
        snap_rows = {0: 0, 20: 1, 40: 2, 60: 3, 80: 4, 100: 5}
        for i in range(s["time"].size):
            w.append_series(
                {
                    "step": i,
                    "time": s["time"][i],
                    "eps1": s["axial_strain"][i],
                    "eps_v": s["volumetric_strain"][i],
                    "sigma1": s["sigma1"][i],
                    "sigma2": s["sigma2"][i],
                    "sigma3": s["sigma3"][i],
                }
            )
            if i in snap_rows:
                sn = run.snapshots[snap_rows[i]]
                child = np.flatnonzero(sn.generation > 0)
                half = np.cbrt(sn.volume[child]) / 2  # cubes of the body's volume
                verts = (cube[None, :, :] * half[:, None, None]).reshape(-1, 3)
                shapes = {
                    "piece_body": child,
                    "vertex_start": 8 * np.arange(child.size),
                    "vertex_count": np.full(child.size, 8),
                    "vertices": verts,
                }
                if with_parent_volume:  # the other fixture run leaves faces out: hull areas
                    shapes.update(
                        face_start=12 * np.arange(child.size),
                        face_count=np.full(child.size, 12),
                        faces=np.tile(CUBE_FACES, (child.size, 1)),
                    )
                off = 1000  # body ids differ from table rows, as after breakage
                w.write_snapshot(
                    i,
                    {
                        "bodies": {
                            "id": sn.body_id + off,
                            "parent": np.where(sn.parent_id >= 0, sn.parent_id + off, -1),
                            "generation": sn.generation,
                            "radius": np.where(sn.generation == 0, 0.5e-3, 0.0),
                            "position": sn.position,
                            "volume": sn.volume,
                            "inertia": np.repeat(np.eye(3)[None], sn.body_id.size, axis=0),
                            "shapes": shapes,
                        },
                        "walls": {"position": np.array([0, 5e-3, 0, 5e-3, 0, 5e-3 * (1 - s["axial_strain"][i])])},
                        "contacts": {
                            "body_a": sn.contact_a + off,
                            "body_b": sn.contact_b + off,
                            "point": sn.point,
                            "normal": sn.normal,
                            "force": sn.force,
                        },
                    },
                    attrs={"time": float(s["time"][i])},
                )
        if crushable:
            ev = run.events
            for k in range(len(ev)):
                # the columns coupling/breakage/hook.py writes (a subset), plus its "screening" table
                w.append_event(
                    "screening",
                    {
                        "time": float(ev.time[k]),
                        "strain": float(ev.strain[k]),
                        "candidates": 2,
                        "broken": 1,
                        "children": int(ev.n_children[k]),
                    },
                )
                row = {"time": float(ev.time[k]), "strain": float(ev.strain[k]), "parent": int(ev.parent[k]) + off}
                if with_parent_volume:  # without it the reader looks the parent's volume up in the snapshots
                    row["parent_volume"] = float(ev.parent_volume[k])
                    row["n_children"] = int(ev.n_children[k])
                w.append_event(
                    "breakage",
                    {**row, "children": list(range(int(ev.n_children[k]))), "fines_volume": float(ev.fines_volume[k])},
                )
    return run


def test_read_run_and_cli_on_a_sweep_written_by_records(tmp_path, capsys):
    from coupling.cli.main import main

    rng = np.random.default_rng(11)
    ref = _write_record(tmp_path / "b0_s12" / "run.h5", rng, b=0.0, sigma3=12e6, crushable=True)
    ref1 = _write_record(
        tmp_path / "b1_s12" / "run.h5", rng, b=1.0, sigma3=12e6, crushable=True, with_parent_volume=False
    )
    _write_record(tmp_path / "b0_s12_nc" / "run.h5", rng, b=0.0, sigma3=12e6, crushable=False)
    got = fg.read_run(tmp_path / "b0_s12" / "run.h5")
    assert got.crushable and got.b == 0.0 and got.sigma3 == 12e6
    assert len(got.snapshots) == 6 and len(got.events) == len(ref.events)
    assert np.allclose(got.events.n_children, ref.events.n_children)
    assert np.allclose(got.events.parent_volume, ref.events.parent_volume)
    got1 = fg.read_run(tmp_path / "b1_s12" / "run.h5")
    vol_of = {}
    for sn in ref1.snapshots:
        vol_of.update(zip((sn.body_id + 1000).tolist(), sn.volume.tolist()))
    assert np.allclose(got1.events.parent_volume, [vol_of[i] for i in got1.events.parent])
    sn1 = got1.snapshots[-1]
    assert np.allclose(sn1.sphericity[sn1.generation > 0], (36 * np.pi) ** (1 / 3) / 6, rtol=1e-6)
    assert np.allclose(got.snapshots[2].strain, ref.snapshots[2].strain)
    sn = got.snapshots[-1]
    child = sn.generation > 0
    # cubes: sphericity (36 pi)^(1/3) / 6 = 0.806 and equal principal extents
    assert np.allclose(sn.sphericity[child], (36 * np.pi) ** (1 / 3) / 6, rtol=1e-6)
    assert np.allclose(sn.principal_sizes[child][:, 0], np.cbrt(sn.volume[child]), rtol=1e-6)
    assert np.allclose(sn.sphericity[~child], 1.0)
    assert sn.box_volume == pytest.approx(1.25e-7 * (1 - ref.series["axial_strain"][-1]), rel=1e-9)
    out = tmp_path / "figs"
    only = ["fig04", "fig06", "fig07", "fig12", "fig13", "fig17"]  # every figure: test_every_figure_renders
    assert main(["figures", str(tmp_path), "--out", str(out), "--only", *only]) == 0
    printed = capsys.readouterr().out
    assert "3 run(s)" in printed
    for name in only:
        assert list(out.glob(f"{name}_*.png")), name
    data = json.loads((out / "figures.json").read_text())
    assert [t["figure"][:5] for t in data] == only
    runs = json.loads((out / "runs.json").read_text())
    assert {r["name"] for r in runs} == {"b0_s12", "b1_s12", "b0_s12_nc"}
    nc = next(r for r in runs if r["name"] == "b0_s12_nc")
    assert nc["events"] == 0 and "breakage_ratio" not in nc


def test_real_run_record_reads_back_and_matches_run_time_measures(tmp_path):
    """A tiny real NC run (coupling.jobs.run.run_scene, 27 spheres) read by read_run: the series
    and the Z_m recomputed from its contact snapshots agree with what the run recorded."""
    from coupling.io.records import read_series
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import scene_from_dict
    from coupling.triaxial.specimen import Specimen, save_specimen

    d = 1.0e-3
    g = (np.arange(3) + 0.5) * d
    pos = np.array([[x, y, z] for x in g for y in g for z in g])
    pos += np.random.default_rng(0).normal(scale=2e-5, size=pos.shape)
    save_specimen(
        tmp_path / "sp.h5",
        Specimen(
            positions=pos,
            diameters=np.full(27, d),
            wall_position=np.array([0, 3 * d, 0, 3 * d, 0, 3 * d]),
            sigma3=1.5e6,
        ),
    )
    scene = scene_from_dict(
        {
            "name": "tiny_nc",
            "seed": 3,
            "effects": ["friction", "servo_walls", "contact_output"],
            "specimen": {"count": 27, "file": str(tmp_path / "sp.h5")},
            "triaxial": {"b": 0.5, "sigma3": 1.5e6, "target_strain": 0.02},
            "nscd": {"iterations": 30},
            "output": {"interval_steps": 10, "snapshot_steps": 50},
        }
    )
    run_scene(scene, out_dir=tmp_path / "case", device="cpu", progress=False)
    path = tmp_path / "case" / "run.h5"
    run = fg.read_run(path)
    raw = read_series(path)
    assert run.b == 0.5 and run.sigma3 == 1.5e6 and not run.crushable and run.events is None
    assert np.array_equal(run.series["axial_strain"], raw["eps1"])
    assert run.snapshots[0].strain == 0.0 and len(run.snapshots) >= 3
    assert np.allclose(run.snapshots[0].sphericity, 1.0)
    assert np.allclose(run.snapshots[0].principal_sizes, d)
    checked = 0
    for s in run.snapshots:
        if not s.has_contacts:
            continue
        rows = np.flatnonzero(raw["step"] == s.step)
        if rows.size == 0:
            continue  # a snapshot between series rows
        row = int(rows[0])
        fnorm = np.linalg.norm(s.force, axis=1)
        live = fnorm > 1e-9 * fnorm.max()  # the run's force floor (coupling/triaxial/protocol.py)
        z, _, _ = an.mechanical_coordination(s.body_id, s.contact_a[live], s.contact_b[live], count_walls=True)
        assert z == pytest.approx(raw["Zm"][row], rel=1e-12)
        # one Z_m definition: the figures' snapshot measure is the recorded series value
        assert fg.snapshot_measures(run, s)["Z_m"] == pytest.approx(raw["Zm"][row], rel=1e-12)
        # eq. 15 with wall terms (merged grain pairs + boundary points) equals the per-point
        # particle form Σ_p Σ_c f_on_p ⊗ (x_p − x_c) / V of coupling/triaxial/protocol.py
        sig = fg.snapshot_measures(run, s)["sigma_contact"]
        x = dict(zip(s.body_id.tolist(), s.position))
        ga, gb = np.isin(s.contact_a, s.body_id), np.isin(s.contact_b, s.body_id)
        f_on = np.concatenate([s.force[gb], -s.force[ga]])
        arm = np.concatenate(
            [
                np.array([x[i] for i in s.contact_b[gb]]) - s.point[gb],
                np.array([x[i] for i in s.contact_a[ga]]) - s.point[ga],
            ]
        )
        assert np.allclose(sig, f_on.T @ arm / s.box_volume, rtol=1e-9, atol=1e-9 * np.abs(sig).max())
        checked += 1
    assert checked >= 2
    assert fg.fig13_coordination([run], tmp_path / "figs").files


def _drawn(monkeypatch):
    """Collect each figure (axes titles, legend labels, bar extents) as _save receives it, then
    close it unsaved (test_every_figure_renders checks the files; writing them is the slow part)."""
    seen = []

    def spy(fig, table, out_dir, stem):
        figures_common._panel_letters(fig)  # as _save does first (idempotent)
        axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and ax.axison]
        seen.append(
            {
                "stem": stem,
                "titles": [ax.get_title() for ax in axes],
                "legends": [
                    [t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else [] for ax in axes
                ],
                "bars": [
                    (p.get_x(), p.get_x() + p.get_width()) for ax in axes for p in ax.patches if hasattr(p, "get_width")
                ],
            }
        )
        figures_common.plt.close(fig)
        return table

    for group in (figures_stress, figures_grading, figures_contacts):  # each figure module saves through it
        monkeypatch.setattr(group, "_save", spy)
    return seen


def test_panel_letters_and_legends_once(sweep, tmp_path, monkeypatch):
    seen = _drawn(monkeypatch)
    for name, fn in fg.FIGURES.items():
        try:
            fn(sweep, tmp_path)
        except fg.MissingData:
            pass
    assert len(seen) >= 10
    for f in seen:
        if len(f["titles"]) > 1:  # (a), (b), (c) ... once each, in order
            letters = [t[:3] for t in f["titles"]]
            assert letters == [f"({chr(97 + k)})" for k in range(len(letters))], (f["stem"], f["titles"])
        for labels in f["legends"]:
            assert len(labels) == len(set(labels)), (f["stem"], labels)


def test_fig18_without_crushable_runs_has_one_panel(sweep, tmp_path, monkeypatch):
    seen = _drawn(monkeypatch)
    t = fg.fig18_fabric([r for r in sweep if not r.crushable], tmp_path)
    assert len(seen[0]["titles"]) == 1 and any("panel (b) skipped" in n for n in t.notes)


def test_fig17_bars_stay_inside_the_b_range(sweep, tmp_path, monkeypatch):
    seen = _drawn(monkeypatch)
    two = [r for r in sweep if r.crushable and r.b in (0.0, 1.0)]
    fg.fig17_stress_decomposition(two, tmp_path)
    bars = seen[0]["bars"]
    assert bars and all(0.0 <= lo < hi <= 1.0 for lo, hi in bars)


def test_strain_labels_are_distinct():
    assert figures_common._strain_labels([0.0, 0.061, 0.064]) == ["ε1=0.0%", "ε1=6.1%", "ε1=6.4%"]
    assert figures_common._strain_labels([0.0, 0.05, 0.1]) == ["ε1=0%", "ε1=5%", "ε1=10%"]
