"""Scene files: every config loads; bad input names the key, the file and the allowed range."""

from __future__ import annotations

from pathlib import Path

import pytest

from coupling.sim.scene import KNOWN_EFFECTS, load_scene, scene_from_dict
from geometry.checks import ConfigError

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("triaxial_*.toml"))


def test_configs_exist_for_the_paper_cases():
    names = {p.stem for p in CONFIGS}
    assert "triaxial_nc_small" in names
    for s3 in ("1p5", "6", "12"):
        for b in ("0", "0p25", "0p5", "0p75", "1"):
            assert f"triaxial_nc_b{b}_s{s3}" in names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_loads(path):
    s = load_scene(path)
    assert s.triaxial.sigma3 in (1.5e6, 6.0e6, 12.0e6)
    assert 0.0 <= s.triaxial.b <= 1.0
    # paper settings: mu 0.3, walls frictionless, dt 1e-5, rho x30, inertia number quasi-static
    assert s.material.friction == 0.3 and s.material.wall_friction == 0.0
    assert s.nscd.dt == 1.0e-5 and s.material.scaled_density == pytest.approx(79500.0)
    assert s.inertia_number() < 2.5e-3


def test_paper_scene_inertia_number_matches_eq7():
    """5000 grains, 0.05 m/s: eps_dot = 0.05/H ~ 3 1/s, I = eps_dot d / sqrt(p0/rho) in the paper's
    2.5e-4 .. 7.2e-4 band (eq. 7 quotes 4.41 1/s for its own H)."""
    s = scene_from_dict({"specimen": {"count": 5000}, "triaxial": {"sigma3": 1.5e6}})
    I = s.inertia_number()
    assert 4.0e-4 < I < 1.0e-3
    s12 = scene_from_dict({"specimen": {"count": 5000}, "triaxial": {"sigma3": 12e6}})
    assert s12.inertia_number() == pytest.approx(I / 8**0.5, rel=1e-9)


def unknown_effect_message(path: Path, text: str) -> str:
    """load_scene's error for the scene file ``path`` holding ``text`` (an unknown effect); it must
    name every known effect."""
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scene(path)
    msg = str(e.value)
    for name in KNOWN_EFFECTS:
        assert name in msg
    return msg


def test_unknown_effect_lists_known_effects(tmp_path):
    p = tmp_path / "bad.toml"
    msg = unknown_effect_message(p, 'effects = ["friction", "magic"]\n')
    assert "'magic'" in msg and str(p) in msg


def test_out_of_range_names_key_file_and_range(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[triaxial]\nb = 1.2\n")
    with pytest.raises(ConfigError) as e:
        load_scene(p)
    assert "triaxial.b" in str(e.value) and str(p) in str(e.value) and "[0.0, 1.0]" in str(e.value)


def test_nscd_method_is_validated_and_reaches_the_solver(tmp_path):
    """[nscd] method: a bad value names the key, the file and the allowed values; a good one is
    the PGS variant of the run's solver (coupling.sim.simulation._make_solver)."""
    from coupling.sim.simulation import _make_solver
    from nscd.model import ModelBuilder

    p = tmp_path / "bad.toml"
    p.write_text('[nscd]\nmethod = "fastest"\n')
    with pytest.raises(ConfigError) as e:
        load_scene(p)
    assert "nscd.method" in str(e.value) and str(p) in str(e.value) and "contact_colored" in str(e.value)
    assert scene_from_dict({}).nscd.method == "auto"
    b = ModelBuilder()
    b.add_spheres(positions=[[0, 0, 0], [0, 0, 2e-3]], radii=1e-3, density=2650.0)
    model = b.finalize("cpu")
    for method in ("gauss_seidel", "contact_colored"):
        cfg = scene_from_dict({"nscd": {"method": method}}).nscd
        assert _make_solver(model, cfg, 16).method == method


def test_unknown_key_rejected(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[specimen]\ncuont = 10\n")
    with pytest.raises(ConfigError, match="specimen.cuont"):
        load_scene(p)


def test_crushing_tables_kept_raw_and_need_the_effect():
    s = scene_from_dict(
        {
            "effects": ["friction", "servo_walls", "crushing"],
            "crushing": {"every_steps": 600},
            "pd": {"spacing_ratio": 0.055},
        }
    )
    assert s.crushing == {"every_steps": 600} and s.pd == {"spacing_ratio": 0.055}
    with pytest.raises(ConfigError, match="crushing"):
        scene_from_dict({"effects": ["friction"], "crushing": {"every_steps": 600}})


def test_friction_effect_switches_friction():
    s = scene_from_dict({"effects": ["servo_walls"]})
    assert s.grain_friction == 0.0
    assert scene_from_dict({}).grain_friction == 0.3
