"""Sweeps: expansion and names, manifest states, serial vs ``mpirun -n 2``, failures, PD work over ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from coupling import parallel
from coupling.jobs import batch
from coupling.jobs.batch import run_sweep
from coupling.jobs.sweep import Manifest, SweepConfig, case_name, expand_cases, load_sweep
from coupling.parallel import map_ordered
from geometry.checks import ConfigError
from _sigkill import batch_command, sigkill_when
from test_checkpoint import tiny_specimen, tiny_toml

ROOT = Path(__file__).resolve().parents[2]
MPI_TIMEOUT = 120


# ------------------------------------------------------------------ toy runner and work function
def toy_runner(scene, *, out_dir, resume, progress, device, source):
    """A deterministic stand-in for run_scene: a seeded random walk, an HDF5 file, a summary."""
    import h5py

    b = scene["triaxial"]["b"]
    if scene.get("fail_at_b") is not None and b == scene["fail_at_b"]:
        raise RuntimeError(f"toy failure at b = {b}")
    rng = np.random.default_rng([scene["seed"], int(round(b * 1000))])
    x = np.cumsum(rng.normal(size=(scene.get("steps", 200), 3)), axis=0)
    time.sleep(scene.get("sleep", 0.0))
    with h5py.File(Path(out_dir) / "toy.h5", "w") as f:
        f["x"] = x
        f.attrs["device"] = device
    return {"final": x[-1], "b": b, "resumed": resume, "device": device}


def pd_runner(scene, *, out_dir, resume, progress, device, source):
    """A case whose 'PD analyses' go through map_ordered (the rank group's pool, if any)."""
    items = [(i, scene["seed"]) for i in range(scene["items"])]
    pool = parallel.current_pool()
    return {"results": map_ordered(square_plus_seed, items), "pool_size": pool.size if pool else 1}


def bad_viz_runner(scene, *, out_dir, resume, progress, device, source):
    """A run whose records hold a snapshot the ParaView export cannot draw (no bodies)."""
    import h5py

    with h5py.File(Path(out_dir) / "run.h5", "w") as f:
        f.create_group("series").create_dataset("step", data=[0.0])
        f.create_group("snapshots").create_group("0000000000").attrs["step"] = 0
    return {"ok": True}


def sabotage_runner(scene, *, out_dir, resume, progress, device, source):
    """Makes the sweep manifest unwritable (a directory in its place) while the job runs."""
    m = Path(out_dir).parents[1] / "manifest.json"
    m.unlink()
    m.mkdir()
    return {}


def checkpointed_runner(scene, *, out_dir, resume, progress, device, source):
    """A case with a checkpointed loop (tests/coupling/test_checkpoint.py toy_run), slow enough to kill."""
    from test_checkpoint import toy_run

    resume = resume and (Path(out_dir) / "checkpoint.h5").is_file()
    r = toy_run(out_dir, resume=resume, steps=scene["steps"], sleep=scene["sleep"], every_strain=0.005)
    return {"x": r["x"], "events": r["events"], "series": r["series"], "snapshots": r["snapshots"], "resumed": resume}


def wall_runner(scene, *, out_dir, resume, progress, device, source, wall_limit_s=None):
    """A case that needs ``scene["need_s"]`` seconds (0.05 s once resumed: its checkpoint did the rest); stops
    (finished false) when its wall limit is shorter, after using all of it, as run_scene does."""
    need = 0.05 if resume else scene["need_s"][str(scene["triaxial"]["b"])]
    if wall_limit_s is not None and wall_limit_s < need:
        time.sleep(wall_limit_s)
        return {"finished": False, "stopped": "wall limit", "wall_limit_s": wall_limit_s, "resumed": resume}
    time.sleep(need)
    return {"finished": True, "wall_limit_s": wall_limit_s, "resumed": resume}


def square_plus_seed(item):
    """Deterministic per-item work (stands for one PD analysis)."""
    i, seed = item
    if seed < 0:
        raise ValueError(f"bad item {i}")
    r = np.random.default_rng([seed, i]).random(4)
    return {"i": i, "value": float(i * i) + float(r.sum())}


def square_chunk(chunk):
    """A chunk function: one call per rank block (stands for many grains in one PD model)."""
    return [square_plus_seed(item) for item in chunk]


def pd_options():
    """The PD analyses of these tests: h = 0.12 d, 16 N per load step, 150 ADR iterations per load
    step, at most 200 load steps, exact CUDA math."""
    from pd.crushing import GrainAnalysisOptions
    from pd.model import Discretisation
    from pd.solver import ADROptions

    return GrainAnalysisOptions(
        discretisation=Discretisation(spacing_ratio=0.12),
        load_step_time=1e-5,
        max_load_steps=200,
        adr=ADROptions(max_iterations=150, break_localisation=0.0, fast_math=False),
    )


def pd_cases():
    """Three 1 mm spheres under diametral point loads: one elastic, two with broken bonds."""
    from coupling.breakage.pd_exchange import GrainLoadCase

    r = 0.5e-3
    return [
        GrainLoadCase(
            body_id=10 + i,
            volume=4.0 / 3.0 * np.pi * r**3,
            gc=1.0,
            position=np.full(3, 1e-3 * i),
            orientation=[0, 0, 0, 1],
            points=[[1e-3 * i, 1e-3 * i, 1e-3 * i + r], [1e-3 * i, 1e-3 * i, 1e-3 * i - r]],
            forces=[[0, 0, -F], [0, 0, F]],
            radius=r,
        )
        for i, F in enumerate((5.0, 120.0, 30.0))
    ]


def pd_chunk(chunk):
    """A rank's block of candidates in one PD model (coupling.breakage.pd_exchange.analyse_grains)."""
    from coupling.breakage.pd_exchange import analyse_grains

    return analyse_grains(list(chunk), options=pd_options(), device=batch.local_device()).grains


def _write_sweep(tmp: Path, *, bs=(0.0, 0.25, 0.5, 0.75, 1.0), fail_at=None, runner="test_batch:toy_runner", extra=""):
    (tmp / "base.toml").write_text(
        textwrap.dedent(f"""
        seed = 7
        steps = 300
        sleep = 0.05
        {"fail_at_b = " + repr(fail_at) if fail_at is not None else ""}
        [triaxial]
        b = 0.0
        sigma3 = 1.5e6
        """)
    )
    return _runner_sweep(tmp, "toy", runner, f"b = {list(bs)!r}\ncrushable = [false]\n{extra}")


def _runner_sweep(tmp: Path, name, runner, parameters, *, sweep="") -> Path:
    """``tmp/sweep.toml``: the sweep ``name`` of ``runner`` (no ParaView files) over ``tmp/base.toml``;
    ``parameters``: the lines of its [parameters] table, ``sweep``: more lines of its [sweep] table."""
    lines = ["[sweep]", f'name = "{name}"', 'base = "base.toml"', f'runner = "{runner}"', "viz = false", sweep]
    (tmp / "sweep.toml").write_text("\n".join([*lines, "[parameters]", parameters, ""]))
    return tmp / "sweep.toml"


def _env():
    env = dict(os.environ)
    tests = [str(ROOT / "tests" / d) for d in ("coupling", "geometry", "pd", "nscd")] + [str(ROOT / "tests")]
    env["PYTHONPATH"] = os.pathsep.join([*tests, str(ROOT), env.get("PYTHONPATH", "")])
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _mpirun_python(n, *argv, cwd):
    """``mpirun -n N python ARGV...`` with the tests on the path, its output captured."""
    cmd = ["mpirun", "-n", str(n), sys.executable, *map(str, argv)]
    return subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=MPI_TIMEOUT)


def _mpirun(n, *args, cwd):
    return _mpirun_python(n, "-m", "coupling.cli.main", *args, cwd=cwd)


def _popen_mpirun_batch(sweep, out, *extra, cwd):
    """``mpirun -n 2`` of the batch command on the CPU, in a process group of its own, its output dropped."""
    cmd = ["mpirun", "-n", "2", *batch_command(sweep, out, *extra)]
    return subprocess.Popen(
        cmd, cwd=cwd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))


# ------------------------------------------------------------------ expansion
def test_case_names_are_stable_and_unique():
    assert case_name([("b", 0.25), ("sigma3", 1.5e6), ("crushable", False), ("seed", 1)]) == "b0.25_s3-1.5MPa_NC_seed1"
    assert case_name([("sigma3", 12.0e6)]) == "s3-12MPa"
    assert case_name([("crushable", True), ("nscd.dt", 1e-5)]) == "CR_dt-1e-5"
    base = {"triaxial": {"b": 0.0}, "seed": 1}
    cases = expand_cases(base, {"b": [0.0, 0.5], "seed": [1, 2], "nscd.dt": [1e-5]})
    assert [c.name for c in cases] == [
        "b0_seed1_dt-1e-5",
        "b0_seed2_dt-1e-5",
        "b0.5_seed1_dt-1e-5",
        "b0.5_seed2_dt-1e-5",
    ]
    assert cases[2].scene["triaxial"]["b"] == 0.5 and cases[2].scene["nscd"]["dt"] == 1e-5
    assert base == {"triaxial": {"b": 0.0}, "seed": 1}  # base untouched
    # same input, same names and hashes
    again = expand_cases(base, {"b": [0.0, 0.5], "seed": [1, 2], "nscd.dt": [1e-5]})
    assert [c.scene_hash for c in again] == [c.scene_hash for c in cases]
    zipped = expand_cases(base, {"b": [0.0, 0.5], "seed": [3, 4]}, mode="zip")
    assert [c.name for c in zipped] == ["b0_seed3", "b0.5_seed4"]


def test_crushable_switches_the_crushing_effect():
    base = {
        "effects": ["friction", "servo_walls", "crushing", "concave_fragments"],
        "crushing": {"x": 1},
        "pd": {"y": 2},
    }
    cr, nc = expand_cases(base, {"crushable": [True, False]})
    assert (cr.name, nc.name) == ("CR", "NC")
    assert cr.scene["effects"] == base["effects"] and cr.scene["crushing"] == {"x": 1}
    assert nc.scene["effects"] == ["friction", "servo_walls"] and "crushing" not in nc.scene and "pd" not in nc.scene
    (cr2,) = expand_cases({}, {"crushable": [True]})
    assert cr2.scene["effects"] == ["friction", "servo_walls", "crushing"]  # the Scene default plus crushing
    with pytest.raises(ConfigError, match="parameters.crushable .*true/false"):
        expand_cases({}, {"crushable": ["yes"]})
    from coupling.sim.scene import scene_from_dict

    assert not scene_from_dict(nc.scene).has("crushing")


def test_set_table_and_scene_names(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0, 1.0))
    text = sweep.read_text().replace("[parameters]", '[set]\n"triaxial.sigma3" = 6.0e6\nsteps = 50\n[parameters]')
    sweep.write_text(text)
    sw = load_sweep(sweep)
    assert [c.name for c in sw.cases] == ["b0_NC", "b1_NC"]  # [set] keys are not in the names
    assert all(c.scene["triaxial"]["sigma3"] == 6.0e6 and c.scene["steps"] == 50 for c in sw.cases)
    assert [c.scene["name"] for c in sw.cases] == ["toy_b0_NC", "toy_b1_NC"]
    sweep.write_text(text.replace("[set]", "[sets]"))
    with pytest.raises(ConfigError, match=r"unknown table\(s\) sets"):
        load_sweep(sweep)


def test_sweep_small_config_expands_and_validates():
    from coupling.jobs.batch import validate_cases

    sw = load_sweep(ROOT / "configs" / "sweep_small.toml")
    validate_cases(sw)  # every case builds a valid Scene
    assert [c.name for c in sw.cases] == ["b0_NC", "b0.25_NC", "b0.5_NC", "b0.75_NC", "b1_NC"]
    assert all("crushing" not in c.scene["effects"] for c in sw.cases)
    assert [c.scene["triaxial"]["b"] for c in sw.cases] == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_sweep_main_config_has_crushable_cases_with_nc_twins():
    """The README's main job: b = 0, 0.5, 1 at 12 MPa, each crushable and NC, same specimen size."""
    from coupling.jobs.batch import validate_cases

    sw = load_sweep(ROOT / "configs" / "sweep_main.toml")
    validate_cases(sw)
    assert [c.name for c in sw.cases] == ["b0_CR", "b0_NC", "b0.5_CR", "b0.5_NC", "b1_CR", "b1_NC"]
    for c in sw.cases:
        assert ("crushing" in c.scene["effects"]) is c.name.endswith("_CR")
        assert "contact_output" in c.scene["effects"]
        assert c.scene["triaxial"]["sigma3"] == 12e6 and c.scene["specimen"]["count"] == 120
        assert c.scene["triaxial"]["target_strain"] == 0.15
    assert [c.scene["triaxial"]["b"] for c in sw.cases] == [0.0, 0.0, 0.5, 0.5, 1.0, 1.0]


def test_bad_sweeps_name_key_and_file(tmp_path):
    base = {"triaxial": {"b": 0.0}}
    with pytest.raises(ConfigError, match="parameters.b .*non-empty list"):
        expand_cases(base, {"b": []}, source="s.toml")
    with pytest.raises(ConfigError, match="mode = 'zip'"):
        expand_cases(base, {"b": [0.0, 1.0], "seed": [1]}, mode="zip")
    with pytest.raises(ConfigError, match="same name"):
        expand_cases(base, {"b": [0.5, 0.5]})
    sweep = _write_sweep(tmp_path)
    text = sweep.read_text().replace('name = "toy"', 'name = "toy"\nmode = "grid"')
    sweep.write_text(text)
    with pytest.raises(ConfigError, match=r"sweep.mode .*not one of"):
        load_sweep(sweep)
    sweep.write_text(text.replace('mode = "grid"', "bogus = 1"))
    with pytest.raises(ConfigError, match=r"sweep.bogus.*sweep.toml"):
        load_sweep(sweep)
    sweep.write_text(text.replace('mode = "grid"', "").replace("base.toml", "missing.toml"))
    with pytest.raises(ConfigError, match=r"sweep.base .*missing.toml does not exist"):
        load_sweep(sweep)


# ------------------------------------------------------------------ serial runs, manifest, resume
def test_serial_sweep_failure_and_rerun(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0, 0.5, 1.0), fail_at=0.5)
    out = tmp_path / "out"
    data = run_sweep(sweep, out_dir=out, device="cpu")
    states = {n: e["state"] for n, e in data["cases"].items()}
    assert states == {"b0_NC": "done", "b0.5_NC": "failed", "b1_NC": "done"}
    failed = data["cases"]["b0.5_NC"]
    assert "RuntimeError: toy failure at b = 0.5" in failed["traceback"] and "toy_runner" in failed["traceback"]
    done = data["cases"]["b1_NC"]
    assert done["summary"]["b"] == 1.0 and done["summary"]["device"] == "cpu" and done["rank"] == 0
    assert (out / "cases" / "b1_NC" / "toy.h5").is_file() and (out / "cases" / "b1_NC" / "scene.json").is_file()
    assert Manifest.read(out) == data  # what is on disk is what was returned

    # re-run: the done cases are skipped (their files untouched), the failed one retried (resume)
    mtime = (out / "cases" / "b0_NC" / "toy.h5").stat().st_mtime_ns
    data2 = run_sweep(sweep, out_dir=out, resume=True, device="cpu")
    assert (out / "cases" / "b0_NC" / "toy.h5").stat().st_mtime_ns == mtime
    assert data2["cases"]["b0.5_NC"]["state"] == "failed" and data2["cases"]["b0.5_NC"]["attempts"] == 2
    assert data2["cases"]["b0_NC"]["attempts"] == 1

    # a changed scene under the same case name is refused
    (tmp_path / "base.toml").write_text((tmp_path / "base.toml").read_text().replace("steps = 300", "steps = 301"))
    with pytest.raises(ConfigError, match="different scene"):
        run_sweep(sweep, out_dir=out, device="cpu")
    with pytest.raises(ConfigError, match="--resume: no sweep manifest"):
        run_sweep(sweep, out_dir=tmp_path / "elsewhere", resume=True, device="cpu")


def test_sweep_grown_and_shrunk_in_place(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0, 0.5))
    out = tmp_path / "out"
    run_sweep(sweep, out_dir=out, device="cpu")
    _write_sweep(tmp_path, bs=(0.5, 1.0))  # one case dropped, one added
    data = run_sweep(sweep, out_dir=out, device="cpu")
    assert data["order"][:2] == ["b0.5_NC", "b1_NC"] and "b0_NC" in data["cases"]  # old entry kept
    assert data["cases"]["b0.5_NC"]["attempts"] == 1 and data["cases"]["b1_NC"]["state"] == "done"


def test_viz_failure_keeps_the_case_done(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0,), runner="test_batch:bad_viz_runner")
    sweep.write_text(sweep.read_text().replace("viz = false", "viz = true"))
    data = run_sweep(sweep, out_dir=tmp_path / "out", device="cpu")
    e = data["cases"]["b0_NC"]
    assert e["state"] == "done" and e["summary"]["ok"] is True
    assert "KeyError" in e["summary"]["viz_error"] and "bodies" in e["summary"]["viz_error"]


def test_two_jobs_never_share_a_sweep_directory(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0,))
    out = tmp_path / "out"
    with batch.sweep_lock(out):  # as held by a running job
        code = (
            "import sys; from coupling.jobs.batch import run_sweep; "
            f"run_sweep({str(sweep)!r}, out_dir={str(out)!r}, device='cpu')"
        )
        res = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=60)
        assert res.returncode != 0 and "another pdnscd batch is running on" in res.stderr
        assert f"pid {os.getpid()}" in res.stderr
    data = run_sweep(sweep, out_dir=out, device="cpu")  # released: runs
    assert data["cases"]["b0_NC"]["state"] == "done"


def test_interrupted_case_resumes(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0, 0.5))
    out = tmp_path / "out"
    sw = load_sweep(sweep)
    out.mkdir()
    m = Manifest.open(out, sw)
    m.mark_running("b0_NC", 0)  # as left behind by a killed job
    data = run_sweep(sw, out_dir=out, device="cpu")
    assert data["cases"]["b0_NC"]["summary"]["resumed"] is True
    assert data["cases"]["b0.5_NC"]["summary"]["resumed"] is False
    assert all(e["state"] == "done" for e in data["cases"].values())


def test_wall_limit_stops_cases_and_resume_finishes_them(tmp_path, capsys):
    from coupling.cli.main import main

    sweep = _write_sweep(tmp_path, bs=(0.0, 0.5, 1.0), runner="test_batch:wall_runner")
    base = tmp_path / "base.toml"
    base.write_text(base.read_text() + '[need_s]\n"0.0" = 0.05\n"0.5" = 30.0\n"1.0" = 0.05\n')
    out = tmp_path / "out"
    # the b = 0.5 case needs more than the limit: it gets the time left, stops, and no case starts after it
    assert main(["batch", str(sweep), "--out", str(out), "--device", "cpu", "--wall-limit", "1.5"]) == 1
    text = capsys.readouterr().out
    assert "1 done, 0 failed, 2 not finished of 3" in text and "--resume" in text
    cases = Manifest.read(out)["cases"]
    assert [cases[n]["state"] for n in ("b0_NC", "b0.5_NC", "b1_NC")] == ["done", "stopped", "pending"]
    # it got the time left: under the limit less the first case's 0.05 s (how much less also
    # depends on the start-up time of this machine, so no lower bound but a positive one)
    wall_limit = cases["b0.5_NC"]["summary"]["wall_limit_s"]
    assert wall_limit > 0.0 and wall_limit < 1.5 - 0.05
    assert main(["batch", str(sweep), "--out", str(out), "--device", "cpu", "--wall-limit", "-1"]) == 2
    # resumed: the stopped case goes on from its checkpoint, the pending one starts
    data = run_sweep(sweep, out_dir=out, resume=True, device="cpu", wall_limit_s=60.0)
    assert all(e["state"] == "done" for e in data["cases"].values())
    assert data["cases"]["b0.5_NC"]["summary"]["resumed"] is True
    assert data["cases"]["b1_NC"]["summary"]["resumed"] is False and data["cases"]["b0_NC"]["attempts"] == 1


def test_cli_serial_exit_status(tmp_path, capsys):
    from coupling.cli.main import main

    sweep = _write_sweep(tmp_path, bs=(0.0, 0.25), fail_at=0.25)
    assert main(["batch", str(sweep), "--out", str(tmp_path / "o"), "--device", "cpu"]) == 1
    assert "1 done, 1 failed of 2" in capsys.readouterr().out
    assert main(["batch", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert main(["batch", str(sweep), "--out", str(tmp_path / "o"), "--status"]) == 0
    out = capsys.readouterr().out
    assert "b0_NC" in out and "done" in out and "RuntimeError: toy failure at b = 0.25" in out
    assert "1 done, 1 failed of 2" in out
    assert main(["batch", str(sweep), "--out", str(tmp_path / "none"), "--status"]) == 2


# ------------------------------------------------------------------ mpirun -n 2, real triaxial runs
def _real_sweep(tmp: Path, *, strain=0.02, capacity=(16, 2, 16), bs=(0.0, 0.5, 1.0)):
    tiny_specimen(tmp / "sc27.h5")
    tiny_toml(
        tmp / "base.toml",
        "sc27.h5",
        effects=("friction", "servo_walls", "contact_output"),
        b=None,
        sigma3=1.5e6,
        target_strain=strain,
    )
    (tmp / "sweep.toml").write_text(
        textwrap.dedent(f"""
        [sweep]
        name = "tiny"
        base = "base.toml"
        mode = "zip"
        [parameters]
        b = {list(bs)!r}
        "nscd.contact_capacity_per_body" = {list(capacity)!r}
        """)
    )
    return tmp / "sweep.toml"


VOLATILE = {"wall_time_s", "output"}


def test_mpirun_two_ranks_matches_serial_real_runs(tmp_path):
    from coupling.io.records import read_series, read_snapshot

    sweep = _real_sweep(tmp_path)
    serial = run_sweep(sweep, out_dir=tmp_path / "serial", device="cpu", progress=False)
    res = _mpirun(2, "batch", sweep, "--out", tmp_path / "mpi", "--device", "cpu", cwd=tmp_path)
    assert res.returncode == 1, res.stdout + res.stderr  # the capacity-2 case fails on purpose
    assert "2 done, 1 failed of 3" in res.stdout
    mpi = Manifest.read(tmp_path / "mpi")
    assert (
        mpi["order"]
        == serial["order"]
        == ["b0_contactcapacityperbody-16", "b0.5_contactcapacityperbody-2", "b1_contactcapacityperbody-16"]
    )
    bad = "b0.5_contactcapacityperbody-2"
    for data in (serial, mpi):
        assert data["cases"][bad]["state"] == "failed"
        assert "OverflowError" in data["cases"][bad]["traceback"]
    assert {mpi["cases"][n]["rank"] for n in mpi["order"]} == {0, 1}  # both ranks took cases
    for name in serial["order"]:
        if name == bad:
            continue
        s, p = serial["cases"][name], mpi["cases"][name]
        assert p["state"] == s["state"] == "done", name
        assert s["summary"]["finished"] and s["summary"]["particles"] == 27
        assert {k: v for k, v in p["summary"].items() if k not in VOLATILE} == {
            k: v for k, v in s["summary"].items() if k not in VOLATILE
        }, name
        a = read_snapshot(tmp_path / "serial" / "cases" / name / "run.h5")
        b = read_snapshot(tmp_path / "mpi" / "cases" / name / "run.h5")
        for key in ("position", "orientation", "velocity"):
            assert np.array_equal(a["bodies"][key], b["bodies"][key]), (name, key)
        sa, sb = (
            read_series(tmp_path / "serial" / "cases" / name / "run.h5"),
            read_series(tmp_path / "mpi" / "cases" / name / "run.h5"),
        )
        assert all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
        # ParaView files beside each finished case, read back with meshio: 27 spheres, 42 points and
        # 80 triangles each; one line per recorded contact that carries force; the six walls
        from coupling.io.paraview import read_step

        xdmf = tmp_path / "mpi" / "cases" / name / "run.xdmf"
        m = read_step(xdmf, -1, "bodies")
        assert m.points.shape == (27 * 42, 3) and [(c.type, len(c.data)) for c in m.cells] == [("triangle", 27 * 80)]
        net = read_step(xdmf, -1, "contacts")
        loaded = np.linalg.norm(b["contacts"]["force"], axis=1) > 0  # zero-force contacts are not drawn
        assert len(net.cells[0].data) == int(loaded.sum()) > 0
        assert [(c.type, len(c.data)) for c in read_step(xdmf, -1, "walls").cells] == [("quad", 6)]
    # re-running the same command runs only the failed case again
    res = _mpirun(2, "batch", sweep, "--out", tmp_path / "mpi", "--device", "cpu", cwd=tmp_path)
    again = Manifest.read(tmp_path / "mpi")
    assert [n for n in again["order"] if again["cases"][n]["attempts"] == 2] == [bad]


def test_killed_sweep_resumes_from_checkpoints(tmp_path):
    (tmp_path / "base.toml").write_text("seed = 1\nsteps = 120\nsleep = 0.02\n[triaxial]\nb = 0.0\n")
    sweep = _runner_sweep(tmp_path, "killed", "test_batch:checkpointed_runner", "b = [0.0, 0.25, 0.5, 0.75]")
    fast = load_sweep(sweep)  # the uninterrupted reference, without the sleeps (same numbers)
    for c in fast.cases:
        c.scene["sleep"] = 0.0
    ref = run_sweep(fast, out_dir=tmp_path / "ref", device="cpu", progress=False)
    out = tmp_path / "mpi"
    proc = _popen_mpirun_batch(sweep, out, cwd=tmp_path)
    # kill once cases 3-4 have a checkpoint: mpirun and both ranks, at once
    sigkill_when(
        proc,
        lambda: all((out / "cases" / n / "checkpoint.h5").is_file() for n in ("b0.5", "b0.75")),
        timeout=MPI_TIMEOUT,
        poll=0.05,
        settle=0.3,
        group=True,
        what="the sweep",
    )
    killed = Manifest.read(out)
    states = {n: e["state"] for n, e in killed["cases"].items()}
    assert states["b0"] == states["b0.25"] == "done" and states["b0.5"] == states["b0.75"] == "running"
    res = _mpirun(2, "batch", sweep, "--out", out, "--device", "cpu", "--resume", cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    done = Manifest.read(out)
    for name in ref["order"]:
        e, r = done["cases"][name], ref["cases"][name]
        assert e["state"] == "done"
        assert e["attempts"] == (1 if name in ("b0", "b0.25") else 2), name
        assert e["summary"]["resumed"] is (name in ("b0.5", "b0.75")), name  # continued from the checkpoint
        for k in ("x", "events", "series", "snapshots"):
            assert e["summary"][k] == r["summary"][k], (name, k)  # same final state, no event lost or doubled


def test_dispatcher_failure_aborts_the_job_instead_of_hanging(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0, 0.5, 1.0), runner="test_batch:sabotage_runner")
    t0 = time.monotonic()
    res = _mpirun(2, "batch", sweep, "--out", tmp_path / "out", "--device", "cpu", cwd=tmp_path)
    assert res.returncode != 0 and time.monotonic() - t0 < MPI_TIMEOUT
    assert "dispatcher failed, aborting the job" in res.stderr and "IsADirectoryError" in res.stderr


MAP_SCRIPT = textwrap.dedent("""
    import json, sys
    from mpi4py import MPI
    from coupling.parallel import map_ordered, map_chunked, WorkPool, RemoteError
    from test_batch import square_plus_seed, square_chunk
    items = [(i, 11) for i in range(13)]
    comm = MPI.COMM_WORLD
    collective = map_ordered(square_plus_seed, items, comm=comm)
    chunked = map_chunked(square_chunk, items, comm=comm)
    pool = WorkPool(comm)
    if pool.is_leader:
        with pool:
            pooled = map_ordered(square_plus_seed, items)       # through the active pool
            pooled_chunks = map_chunked(square_chunk, items)
            pooled2 = pool.map(square_plus_seed, items[:1])     # fewer items than ranks
            try:
                pool.map(square_plus_seed, [(0, 1), (1, -1), (2, 1)])
                err = None
            except RemoteError as exc:
                err = str(exc)
        json.dump({"collective": collective, "pooled": pooled, "pooled2": pooled2, "err": err,
                   "chunked": chunked, "pooled_chunks": pooled_chunks,
                   "size": comm.Get_size()}, open(sys.argv[1], "w"))
    else:
        served = pool.serve()
        assert served == 4, served
""")


def test_pd_work_split_over_two_ranks_matches_one(tmp_path):
    script = tmp_path / "map_script.py"
    script.write_text(MAP_SCRIPT)
    items = [(i, 11) for i in range(13)]
    expected = [square_plus_seed(x) for x in items]
    assert map_ordered(square_plus_seed, items) == expected  # serial path
    for n in (1, 2):
        outf = tmp_path / f"map{n}.json"
        res = _mpirun_python(n, script, outf, cwd=tmp_path)
        assert res.returncode == 0, res.stdout + res.stderr
        got = json.loads(outf.read_text())
        assert got["size"] == n
        assert got["collective"] == expected and got["pooled"] == expected
        assert got["chunked"] == expected and got["pooled_chunks"] == expected
        assert got["pooled2"] == expected[:1]
        assert "work item 1 (of 3) raised" in got["err"] and "bad item 1" in got["err"]


def test_rank_groups_share_pd_work(tmp_path):
    (tmp_path / "base.toml").write_text("seed = 5\nitems = 9\n[triaxial]\nb = 0.0\n")
    _runner_sweep(tmp_path, "groups", "test_batch:pd_runner", "seed = [1, 2, 3]", sweep="ranks_per_case = 2")
    serial = run_sweep(tmp_path / "sweep.toml", out_dir=tmp_path / "serial", device="cpu")
    res = _mpirun(2, "batch", tmp_path / "sweep.toml", "--out", tmp_path / "mpi", "--device", "cpu", cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "in 1 groups of up to 2" in res.stderr
    mpi = Manifest.read(tmp_path / "mpi")
    for name in serial["order"]:
        s, p = serial["cases"][name]["summary"], mpi["cases"][name]["summary"]
        assert s["pool_size"] == 1 and p["pool_size"] == 2  # the group shared the work
        assert p["results"] == s["results"] == [square_plus_seed((i, int(name[-1]))) for i in range(9)]
        assert mpi["cases"][name]["rank"] == 0  # only the leader takes cases
    with pytest.raises(ConfigError, match=r"sweep.ranks_per_case = 0 is outside"):
        SweepConfig(base="b.toml", ranks_per_case=0)


PD_SCRIPT = textwrap.dedent("""
    import pickle, sys
    from mpi4py import MPI
    from coupling.parallel import map_chunked
    from test_batch import pd_cases, pd_chunk
    res = map_chunked(pd_chunk, pd_cases(), comm=MPI.COMM_WORLD)
    if MPI.COMM_WORLD.Get_rank() == 0:
        pickle.dump(res, open(sys.argv[1], "wb"))
""")


def test_pd_analyses_split_over_two_ranks_match_one(tmp_path):
    import pickle

    script = tmp_path / "pd_script.py"
    script.write_text(PD_SCRIPT)
    got = {}
    for n in (1, 2):
        outf = tmp_path / f"pd{n}.pkl"
        res = _mpirun_python(n, script, outf, cwd=tmp_path)
        assert res.returncode == 0, res.stdout + res.stderr
        got[n] = pickle.loads(outf.read_bytes())
    one, two = got[1], got[2]
    assert [g.body_id for g in one] == [g.body_id for g in two] == [10, 11, 12]
    assert one[0].broken_bonds == 0 and one[1].broken_bonds > 0  # a real PD outcome, not a trivial one
    for a, b in zip(one, two):
        for f in (
            "broken",
            "fines_volume",
            "fines_count",
            "grain_volume",
            "points",
            "iterations",
            "load_steps",
            "load_factor",
            "max_contact_force",
            "broken_bonds",
        ):
            assert getattr(a, f) == getattr(b, f), (a.body_id, f)
        assert len(a.fragments) == len(b.fragments)
        for fa, fb in zip(a.fragments, b.fragments):
            assert np.array_equal(fa.points, fb.points) and fa.volume == fb.volume


def test_map_ordered_error_lowest_index():
    with pytest.raises(parallel.RemoteError, match=r"work item 2 \(of 5\)"):
        map_ordered(square_plus_seed, [(0, 1), (1, 1), (2, -1), (3, -1), (4, 1)])
    with pytest.raises(parallel.RemoteError, match=r"(?s)work item 0 \(of 2\).*returned 1 results for 2 items"):
        parallel.map_chunked(lambda chunk: chunk[:1], [(0, 1), (1, 1)])


def test_blocks_cover_items_in_order():
    for n in range(0, 12):
        for size in range(1, 5):
            blocks = [parallel._block(n, r, size) for r in range(size)]
            assert [i for b in blocks for i in b] == list(range(n))
            assert max(map(len, blocks)) - min(map(len, blocks)) <= 1


def test_rank_device():
    assert batch.rank_device("cpu", local_rank=3) == "cpu"
    import warp as wp

    wp.config.quiet = True
    wp.init()
    n = wp.get_cuda_device_count()
    if n >= 2:
        assert batch.rank_device("cuda:1", local_rank=0) == "cuda:1"
    else:  # a device the host lacks: refused, naming the ones there are
        with pytest.raises(ConfigError, match=r"--device = 'cuda:1' is not a device of this machine \(available: cpu"):
            batch.rank_device("cuda:1", local_rank=0)
    if n:
        assert batch.rank_device("cuda", local_rank=n + 1) == f"cuda:{(n + 1) % n}"
        assert batch.rank_device("auto", local_rank=0) == "cuda:0"
    else:
        assert batch.rank_device("auto", local_rank=1) == "cpu"
        with pytest.raises(ConfigError, match="no CUDA device"):
            batch.rank_device("cuda", local_rank=0)
    with pytest.raises(ConfigError, match="--device"):
        batch.rank_device("gpu")


def test_killed_real_sweep_resumes_to_the_uninterrupted_state(tmp_path):
    """mpirun -n 2 on two real triaxial cases, SIGKILL after their first checkpoints, re-run:
    the same final state and series as an uninterrupted sweep (run_scene + RunCheckpoint)."""

    from coupling.io.records import read_series, read_snapshot
    from coupling.jobs.checkpoint import load_state

    sweep = _real_sweep(tmp_path, strain=0.05, capacity=(16, 16), bs=(0.0, 1.0))
    ref = run_sweep(sweep, out_dir=tmp_path / "ref", device="cpu", progress=False)
    out = tmp_path / "mpi"
    proc = _popen_mpirun_batch(sweep, out, "--no-viz", cwd=tmp_path)
    names = ref["order"]
    sigkill_when(
        proc,
        lambda: all((out / "cases" / n / "checkpoint.h5").is_file() for n in names),
        timeout=MPI_TIMEOUT,
        poll=0.02,
        group=True,
        what="the sweep",
    )
    killed = Manifest.read(out)
    assert all(killed["cases"][n]["state"] == "running" for n in names)
    at = {n: load_state(out / "cases" / n / "checkpoint.h5")[1]["step"] for n in names}
    res = _mpirun(2, "batch", sweep, "--out", out, "--device", "cpu", cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    done = Manifest.read(out)
    for n in names:
        e, r = done["cases"][n], ref["cases"][n]
        assert e["state"] == "done" and e["attempts"] == 2 and at[n] < r["summary"]["steps"]
        skip = VOLATILE  # every other summary key equal, initial_void_ratio included
        assert {k: v for k, v in e["summary"].items() if k not in skip} == {
            k: v for k, v in r["summary"].items() if k not in skip
        }, n
        a = read_snapshot(tmp_path / "ref" / "cases" / n / "run.h5")
        b = read_snapshot(out / "cases" / n / "run.h5")
        for key in ("position", "orientation", "velocity", "angular_velocity"):
            assert np.array_equal(a["bodies"][key], b["bodies"][key]), (n, key)
        sa, sb = read_series(tmp_path / "ref" / "cases" / n / "run.h5"), read_series(out / "cases" / n / "run.h5")
        assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa), n


# ------------------------------------------------------------------ CUDA MPS (checks mocked: no GPU here)
