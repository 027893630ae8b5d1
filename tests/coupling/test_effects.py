"""Effects a scene does not call for cost nothing (issue 8).

A scene lists its effects (``coupling.sim.scene.KNOWN_EFFECTS``). Proven here:

- a non-crushable run (``run_scene`` on a small specimen, in a fresh interpreter) never
  imports :mod:`pd`, :mod:`coacd`, :mod:`geometry.decompose` or :mod:`geometry.fragments`;
- a sphere-only run never imports :mod:`nscd.convex` (no hull build, no GJK/SAT kernels) and
  its model has no convex shapes;
- frictionless contacts skip the tangential solve: their tangential impulses are exactly 0,
  the solver stores μ = 0 for them and uses W_nn (a sphere hitting a wall obliquely stops in
  the normal direction only, γ_n = m v_n exactly, tangential velocity kept bit for bit);
  without the ``friction`` effect a whole run has zero tangential impulses;
- without ``concave_fragments`` a non-convex fragment becomes one convex child and CoACD is
  never imported (with it: a compound of CoACD pieces);
- without ``contact_output`` no contacts are written with the snapshots (and with it they are);
  without ``gravity`` the model's gravity is 0; without ``servo_walls`` the lateral walls
  are kinematic;
- an unknown effect fails at load time and the message lists every known effect.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from coupling.sim.scene import KNOWN_EFFECTS, scene_from_dict
from geometry.checks import ConfigError
from test_scene import unknown_effect_message

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("effects")

ROOT = Path(__file__).resolve().parents[2]

HEAVY = ("pd", "coacd", "geometry.decompose", "geometry.fragments", "nscd.convex", "nscd.convex_kernels")


def _specimen_code(path) -> str:
    """Python source that imports json, sys and numpy and saves a 27-sphere specimen (3×3×3 simple
    cubic, touching the walls) at ``path``, its path in ``spec``."""
    return textwrap.dedent(
        f"""
        import json, sys
        import numpy as np
        from coupling.triaxial.specimen import Specimen, save_specimen
        d = 1.0e-3
        g = (np.arange(3) + 0.5) * d
        pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        sp = Specimen(positions=pos, diameters=np.full(27, d), wall_position=np.array([0, 3, 0, 3, 0, 3.0]) * d)
        spec = save_specimen({str(path)!r}, sp)
        """
    )


def _python_json(script) -> dict:
    """Runs ``script`` in a fresh interpreter, which must succeed, and returns what its last line
    that starts with "JSON" holds."""
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [s for s in proc.stdout.splitlines() if s.startswith("JSON")][-1]
    return json.loads(line[4:])


def _run_script(tmp_path, effects, *, extra="") -> dict:
    """Build a 27-sphere specimen (3×3×3 simple cubic, touching the walls), run ``run_scene``
    for 40 steps of shear in a fresh interpreter and return what it reports as JSON."""
    script = (
        _specimen_code(tmp_path / "spec.h5")
        + textwrap.dedent(
            f"""
        from coupling.sim.scene import scene_from_dict
        from coupling.jobs.run import run_scene
        from coupling.io.records import read_snapshot
        scene = scene_from_dict({{
            "name": "effects", "seed": 1, "effects": {effects!r},
            "specimen": {{"count": 27, "file": str(spec)}},
            "triaxial": {{"sigma3": 1.0e5, "b": 0.5, "target_strain": 0.3}},
            "output": {{"interval_steps": 20, "snapshot_steps": 20}},
        }})
        summary = run_scene(scene, out_dir={str(tmp_path / "out")!r}, progress=False, max_steps=40)
        snap = read_snapshot({str(tmp_path / "out" / "run.h5")!r})
        out = {{"modules": sorted(m for m in sys.modules if m.split(".")[0] in ("pd", "coacd", "geometry", "nscd")),
                "snapshot_groups": sorted(snap.keys()), "steps": summary["steps"]}}
        """
        )
        + textwrap.dedent(extra)
        + '\nprint("JSON" + json.dumps(out))\n'
    )
    return _python_json(script)


@pytest.fixture(scope="module")
def nc_run(tmp_path_factory):
    """Sphere-only non-crushable run with friction and servo walls, no contact output."""
    return _run_script(tmp_path_factory.mktemp("nc"), ["friction", "servo_walls"])


def test_non_crushable_run_never_imports_pd_or_coacd(nc_run):
    mods = set(nc_run["modules"])
    assert nc_run["steps"] == 40
    for m in ("pd", "coacd", "geometry.decompose", "geometry.fragments"):
        assert m not in mods, f"{m} imported by a non-crushable run"
    assert not any(m.startswith("pd.") for m in mods)
    assert "nscd.solver" in mods  # the run really ran the contact solver


def test_sphere_only_run_never_imports_the_convex_narrow_phase(nc_run):
    mods = set(nc_run["modules"])
    assert "nscd.convex" not in mods and "nscd.convex_kernels" not in mods
    assert "nscd.collision_kernels" in mods


def test_snapshots_carry_no_contacts_unless_asked(nc_run, tmp_path):
    assert "contacts" not in nc_run["snapshot_groups"]
    asked = _run_script(
        tmp_path,
        ["friction", "servo_walls", "contact_output"],
        extra='out["contact_force_rows"] = int(np.asarray(snap["contacts"]["force"]).shape[0])',
    )
    assert "contacts" in asked["snapshot_groups"]
    assert asked["contact_force_rows"] > 0


def test_run_without_friction_effect_has_no_tangential_impulse(tmp_path):
    """No ``friction`` effect: every contact of the run has γ_t exactly 0 (the walls press
    the grains, so normal impulses are nonzero)."""
    out = _run_script(
        tmp_path,
        ["servo_walls"],
        extra=textwrap.dedent(
            """
        # a few more steps on the same scene to read the last step's impulses
        from coupling.sim.simulation import Simulation
        from coupling.triaxial.specimen import load_specimen
        sim = Simulation.from_specimen(scene, load_specimen(spec))
        sim.set_wall_loads(np.full(6, 0.0))
        sim.set_wall_velocities(np.array([0, 0, 0, 0, 0, 0.05]))
        for _ in range(20):
            sim.step()
        c = sim.contacts.numpy()
        k = int(sim.contacts.count.numpy()[0])
        imp = c["impulse"][:k]
        out["max_tangential"] = float(np.abs(imp[:, 1:]).max())
        out["max_normal"] = float(imp[:, 0].max())
        out["mu_max"] = float(sim.solver.c_mu.numpy()[:k].max())
        """
        ),
    )
    assert out["max_normal"] > 0.0
    assert out["max_tangential"] == 0.0
    assert out["mu_max"] == 0.0


# ----------------------------------------------------------------------------- solver level


def _oblique_impact(device, mu):
    """A sphere (r = 0.5 mm) touching a floor, velocity (0.3, 0, −0.2) m/s: one step."""
    from nscd.collision import CollisionPipeline
    from nscd.model import ModelBuilder
    from nscd.solver import SolverOptions, SolverPGS

    r = 0.5e-3
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0), friction=[[mu, mu], [mu, mu]])
    s = b.add_spheres(positions=[[0.0, 0.0, r]], radii=[r], density=2650.0, velocities=[(0.3, 0.0, -0.2)])
    b.add_wall(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
    model = b.finalize(device)
    pipe = CollisionPipeline(model)
    contacts = pipe.contacts()
    solver = SolverPGS(
        model, contact_capacity=pipe.contact_capacity, options=SolverOptions(iterations=500, tolerance=1e-12)
    )
    state = model.state()
    pipe.collide(state, contacts)
    solver.step(state, state, contacts, 1.0e-5)
    k = int(contacts.count.numpy()[0])
    return model, state, contacts.numpy(), solver, k, int(s[0])


def test_frictionless_contact_skips_the_tangential_solve(device):
    """μ = 0: tangential impulse exactly 0, tangential velocity and spin untouched bit for bit,
    normal velocity 0 after the step (γ_n = m v_n, rel 1e-5). Control μ = 0.3: the same impact
    has a tangential impulse (sticks: |γ_t| = μ γ_n at most) and the sphere spins."""
    model, state, c, solver, k, s = _oblique_impact(device, 0.0)
    assert k == 1
    assert np.all(c["impulse"][0, 1:] == 0.0)
    assert float(solver.c_mu.numpy()[0]) == 0.0
    v = state.body_v.numpy()[s]
    w = state.body_w.numpy()[s]
    assert v[0] == np.float32(0.3) and v[1] == 0.0
    assert np.all(w == 0.0)
    assert abs(v[2]) < 1e-6
    m = model.body_mass[s]
    assert c["impulse"][0, 0] == pytest.approx(m * 0.2, rel=1e-5)

    model, state, c, solver, k, s = _oblique_impact(device, 0.3)
    gn, gt = c["impulse"][0, 0], np.linalg.norm(c["impulse"][0, 1:])
    assert gt > 0.1 * gn and gt <= 0.3 * gn * (1 + 1e-5)
    assert np.abs(state.body_w.numpy()[s]).max() > 0.0


# ----------------------------------------------------------------------------- scene level


def test_unknown_effect_fails_at_load_listing_known_effects(tmp_path):
    p = tmp_path / "bad.toml"
    msg = unknown_effect_message(p, 'name = "bad"\neffects = ["friction", "rolling_resistance"]\n')
    assert "rolling_resistance" in msg
    assert str(p) in msg or "bad.toml" in msg or "effects" in msg


def test_effect_tables_without_their_effect_fail():
    with pytest.raises(ConfigError, match="crushing"):
        scene_from_dict({"effects": ["friction"], "crushing": {"screening_interval_steps": 600}})
    with pytest.raises(ConfigError, match="concave_fragments"):
        scene_from_dict({"effects": ["concave_fragments"]})
    with pytest.raises(ConfigError, match="twice"):
        scene_from_dict({"effects": ["friction", "friction"]})


def test_absent_gravity_and_servo_effects_are_off_in_the_model():
    """No ``gravity``: model gravity exactly 0. No ``servo_walls``: all six walls kinematic
    (nothing is force-controlled), with it the four lateral walls are."""
    import warp as wp

    from coupling.sim.simulation import Simulation
    from coupling.triaxial.specimen import Specimen
    from nscd.model import BODY_FORCE_CONTROLLED, BODY_KINEMATIC

    wp.config.quiet = True
    d = 1.0e-3
    sp = Specimen(
        positions=np.array([[1.5, 1.5, 1.5]]) * d,
        diameters=np.array([d]),
        wall_position=np.array([0, 3, 0, 3, 0, 3.0]) * d,
    )
    for effects, grav, fc in ((["friction"], 0.0, 0), (["friction", "servo_walls", "gravity"], 9.81, 4)):
        scene = scene_from_dict({"effects": effects, "specimen": {"count": 8}})  # the scene minimum; one body here
        sim = Simulation.from_specimen(scene, sp)
        assert np.linalg.norm(sim.model.gravity_np) == pytest.approx(grav, rel=1e-6)
        flags = sim.model.body_flags_np[:6]
        assert int(np.sum(flags == BODY_FORCE_CONTROLLED)) == fc
        assert int(np.sum(flags == BODY_KINEMATIC)) == 6 - fc
        assert not sim.model.has_convex


def test_concave_fragments_effect_switches_coacd(tmp_path):
    """Without ``concave_fragments`` a non-convex fragment becomes one convex child and CoACD
    (``coacd``, ``geometry.decompose``) is never imported; with it the same fragment becomes a
    compound of several pieces. The breakage hook takes the switch from the scene's effects."""
    script = textwrap.dedent(
        """
        import json, sys
        import numpy as np
        from coupling.breakage.hook import BreakageHook
        from coupling.breakage.pd_exchange import FragmentPoints
        from coupling.breakage.replacement import ReplacementOptions, children_from_fragments
        from coupling.sim.scene import scene_from_dict
        h = 2.0e-4
        ijk = np.array([[i, j, k] for i in range(8) for j in range(8) for k in range(3) if i < 3 or j < 3], float)
        pts = (ijk - ijk.mean(axis=0)) * h
        frag = [FragmentPoints(points=pts, spacing=h, volume=len(pts) * h**3)]
        R = 2.0e-3
        kw = dict(parent_position=np.zeros(3), parent_orientation=np.array([0, 0, 0, 1.0]),
                  parent_volume=4 / 3 * np.pi * R**3, parent_gc=15.0, parent_radius=R)
        out = {}
        hooks = {}
        for name, effects in (("off", ["friction", "servo_walls", "crushing"]),
                              ("on", ["friction", "servo_walls", "crushing", "concave_fragments"])):
            scene = scene_from_dict({"effects": effects})
            hooks[name] = BreakageHook.from_scene(scene).concave
        out["hook"] = hooks
        ch = children_from_fragments(frag, options=ReplacementOptions(concave_fragments=False), **kw)
        out["off"] = {"pieces": [len(c.pieces) for c in ch], "compound": [c.compound for c in ch],
                      "volume": [c.material_volume for c in ch],
                      "modules": sorted(m for m in sys.modules if m in ("coacd", "geometry.decompose"))}
        ch = children_from_fragments(frag, options=ReplacementOptions(concave_fragments=True), **kw)
        out["on"] = {"pieces": [len(c.pieces) for c in ch], "compound": [c.compound for c in ch],
                     "modules": sorted(m for m in sys.modules if m in ("coacd", "geometry.decompose"))}
        print("JSON" + json.dumps(out))
        """
    )
    out = _python_json(script)
    assert out["hook"] == {"off": False, "on": True}
    assert out["off"]["pieces"] == [1] and out["off"]["compound"] == [False]
    assert out["off"]["modules"] == []
    assert out["on"]["pieces"][0] > 1 and out["on"]["compound"] == [True]
    assert "coacd" in out["on"]["modules"]


def test_cli_run_of_a_non_crushable_scene_imports_neither_pd_nor_coacd(tmp_path):
    """``pdnscd run`` (coupling.cli.main, which imports every subcommand module) on a small NC scene
    finishes, and pd / coacd / the convex narrow phase stay unimported; a scene with an
    unknown effect exits with status 2 and the list of known effects on stderr."""
    script = _specimen_code(tmp_path / "spec.h5") + textwrap.dedent(
        f"""
        cfg = {str(tmp_path / "nc.toml")!r}
        open(cfg, "w").write(
            'name = "nc"\\neffects = ["friction", "servo_walls"]\\n'
            '[specimen]\\ncount = 27\\nfile = "' + str(spec) + '"\\n'
            '[triaxial]\\nsigma3 = 1.0e5\\ntarget_strain = 0.002\\n'
            '[output]\\ninterval_steps = 5\\nsnapshot_steps = 5\\n')
        from coupling.cli.main import main
        rc = main(["run", cfg, "--out", {str(tmp_path / "out")!r}, "--no-progress", "--json"])
        mods = sorted(m for m in sys.modules if m.split(".")[0] in ("pd", "coacd") or m.startswith("nscd.convex"))
        print("JSON" + json.dumps({{"rc": rc, "modules": mods}}))
        """
    )
    out = _python_json(script)
    assert out["rc"] == 0
    assert out["modules"] == []

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\neffects = ["friction", "rolling_resistance"]\n')
    proc = subprocess.run(
        [sys.executable, "-m", "coupling.cli.main", "run", str(bad), "--out", str(tmp_path / "b")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert "rolling_resistance" in proc.stderr
    for name in KNOWN_EFFECTS:
        assert name in proc.stderr
