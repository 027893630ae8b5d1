"""docs/scene_reference.md is generated from the config dataclasses: up to date, every key the
loaders accept listed, nothing they reject listed; the crush file's deprecated key name."""

from __future__ import annotations

import dataclasses
import re
import warnings

import pytest

from coupling.cli import docgen
from coupling.io.config_io import from_dict
from coupling.sim.scene import Scene, scene_from_dict
from geometry.checks import ConfigError


def _documented():
    """{part: {section: [keys]}} from the committed reference ('scene', 'crush', 'sweep')."""
    text = docgen.DOC_PATH.read_text(encoding="utf-8")
    out: dict = {}
    part = section = None
    keys = False
    for line in text.splitlines():
        if line.startswith("## "):
            part = {"Scene": "scene", "Crush": "crush", "Sweep": "sweep"}[line.split()[1]]
            out[part] = {}
        elif line.startswith("### "):
            m = re.match(r"### `\[(\w+)\]`", line)
            section = m.group(1) if m else ""
            out[part][section] = []
        elif line.startswith("| "):
            if not line.startswith("| `"):
                keys = line.startswith("| key |")  # a key table (not the effects table)
            elif keys and section is not None and part is not None:
                out[part][section].append(line.split("`")[1])
    return out


def _default(f):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def test_committed_reference_is_up_to_date():
    assert docgen.main(["--check"]) == 0, "run: python -m coupling.cli.docgen"


def test_scene_reference_lists_exactly_the_accepted_keys():
    doc = _documented()["scene"]
    tables = {
        f.name
        for f in dataclasses.fields(Scene)
        if dataclasses.is_dataclass(f.type) or f.name in ("crushing", "pd") or f.name in dict(docgen.SECTIONS())
    }
    top = [f.name for f in dataclasses.fields(Scene) if f.name not in tables]
    assert doc[""] == top  # the top-level keys (effects are listed in their own table)
    for section, cls in docgen.SECTIONS():
        assert doc[section] == docgen.section_keys(cls), section
        for f in dataclasses.fields(cls):
            if section in ("crushing", "pd"):  # validated by the breakage coupling's dataclasses
                from_dict(cls, {f.name: _default(f)})
                with pytest.raises(ConfigError, match="unknown config key"):
                    from_dict(cls, {f.name + "_x": _default(f)})
            else:
                scene_from_dict({section: {f.name: _default(f)}})
                with pytest.raises(ConfigError, match=rf"unknown config key\(s\) {section}\.{f.name}_x"):
                    scene_from_dict({section: {f.name + "_x": _default(f)}})
    assert set(doc) - {""} == {s for s, _ in docgen.SECTIONS()}
    with pytest.raises(ConfigError, match="unknown config key"):
        scene_from_dict({"no_such_table": {}})
    # the [checkpoint] table of docs/batch.md is a scene table
    assert scene_from_dict({"checkpoint": {"every_strain": 0.02, "enabled": False}}).checkpoint.every_strain == 0.02


def test_crush_reference_and_loader_agree(tmp_path):
    from coupling.cli.cmd_crush import load_config
    from coupling.io.crush_records import CrushConfig

    doc = _documented()["crush"]
    for section, cls in docgen.CRUSH_SECTIONS():
        assert doc[section] == docgen.section_keys(cls), section
    tables = {s for s, _ in docgen.CRUSH_SECTIONS()}
    top = [f.name for f in dataclasses.fields(CrushConfig) if f.name not in tables]
    text = docgen.DOC_PATH.read_text(encoding="utf-8")
    assert all(f"`{k}`" in text.split("## Crush files")[1].split("###")[0] for k in top)
    cfg, _ = load_config(None)  # the packaged default uses the documented names only
    assert cfg.material.young_modulus == 100e9
    with pytest.raises(ConfigError, match="unknown config key"):
        load_config(None, {"material.bulk_modulus": 1.0})


def test_deprecated_crush_key_warns_and_maps(tmp_path):
    from coupling.cli.cmd_crush import DEFAULT_CONFIG, load_config

    old = tmp_path / "old.toml"
    old.write_text(DEFAULT_CONFIG.read_text().replace("young_modulus = 100.0e9", "youngs_modulus = 70.0e9"))
    with pytest.warns(DeprecationWarning, match="material.youngs_modulus is deprecated, use material.young_modulus"):
        cfg, _ = load_config(old)
    assert cfg.material.young_modulus == 70e9 and cfg.material.to_pd().youngs_modulus == 70e9
    both = tmp_path / "both.toml"
    both.write_text(old.read_text().replace("youngs_modulus = 70.0e9", "youngs_modulus = 70.0e9\nyoung_modulus = 1e9"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ConfigError, match="both given"):
            load_config(both)


def test_sweep_reference_lists_the_sweep_table():
    doc = _documented()["sweep"]
    for section, cls in docgen.SWEEP_SECTIONS():
        assert doc[section] == docgen.section_keys(cls)
