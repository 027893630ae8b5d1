"""The register cap of the PD bond kernels reaches the CUDA code (ahead-of-time NVRTC compile,
no GPU needed) and benchmarks/kernel_resources.py reads registers and spills from the cubin."""

from __future__ import annotations

import sys

import pytest


def _resources(cap, tmp_path, lattice_only=False, **options):
    import warp as wp

    from benchmarks.kernel_resources import cubin_resources
    from pd import solver_kernels as K

    wp.config.quiet = True
    wp.init()
    out = {}
    for kernel in K.bond_kernels(cap, lattice_only, **options):
        paths = wp.compile_aot_module(kernel.module, arch=90, use_ptx=False, module_dir=tmp_path / kernel.key)
        for path in paths:
            for sym, r in cubin_resources(path).items():
                if "cuda_kernel_forward" in sym:
                    out["dilatation" if "dilatation" in sym else "force"] = r
    return out


# the Linux warp-lang wheels carry NVRTC (CUDA compiles without a driver); other platforms' wheels may not
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="warp-lang ships NVRTC on Linux only")
def test_register_cap_reaches_the_cubin(tmp_path):
    from benchmarks.kernel_resources import warps_per_sm

    free = _resources(0, tmp_path / "free")
    capped = _resources(32, tmp_path / "capped")
    assert set(free) == set(capped) == {"dilatation", "force"}
    for name in free:
        assert 32 < free[name]["registers"] <= 255
        assert capped[name]["registers"] <= 32
        assert free[name].get("frame_bytes", 0) <= capped[name].get("frame_bytes", 0)
    # a (dilatation, force) pair caps each kernel on its own (each is its own module)
    split = _resources((32, 0), tmp_path / "split")
    assert split["dilatation"]["registers"] <= 32 and split["force"]["registers"] == free["force"]["registers"]
    # the lattice-only kernels drop the unstructured-grain path: fewer registers, no spills
    lattice = _resources(0, tmp_path / "lattice", lattice_only=True)
    for name in free:
        assert lattice[name]["registers"] < free[name]["registers"]
        assert lattice[name].get("frame_bytes", 0) == 0
    assert warps_per_sm(32) == 64 and warps_per_sm(59) == 32 and warps_per_sm(111) == 16 and warps_per_sm(176) == 8


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="warp-lang ships NVRTC on Linux only")
def test_compact_slot_kernels_compile_for_cuda(tmp_path):
    """The compact-slot bond kernels (slot loads "compact_prefetch": native 16-bit __ldg of the
    deltas, byte loads of the intact bits) build for sm_90 and take the register cap, packed and
    not, and so does CUDA's automatic pair (AUTO_SLOT_LOADS["cuda"]) under its per-kernel caps."""
    from pd.tuning import AUTO_SLOT_LOADS, auto_max_registers

    for packed in (False, True):
        capped = _resources(
            32,
            tmp_path / f"compact{packed}",
            lattice_only=True,
            scatter=False,
            fast_math=True,
            packed=packed,
            dilatation_loads="compact_prefetch",
            force_loads="compact_prefetch",
        )
        assert set(capped) == {"dilatation", "force"}
        assert all(r["registers"] <= 32 for r in capped.values())
    pair = AUTO_SLOT_LOADS["cuda"]
    caps = auto_max_registers(10**7, pair)
    auto = _resources(
        caps,
        tmp_path / "auto",
        lattice_only=True,
        fast_math=True,
        packed=True,
        dilatation_loads=pair[0],
        force_loads=pair[1],
    )
    assert set(auto) == {"dilatation", "force"}
    assert auto["dilatation"]["registers"] <= caps[0] and auto["force"]["registers"] <= caps[1]


def test_max_registers_option_is_checked():
    from geometry.checks import ConfigError
    from pd.tuning import ADRTuning

    assert ADRTuning(max_registers=40).max_registers == 40
    with pytest.raises(ConfigError, match=r"tuning.max_registers = 8 .*\[16, 255\]"):
        ADRTuning(max_registers=8)


def test_automatic_register_cap_follows_the_batch_size():
    """max_registers = None: with plain slot loads cap 32 from AUTO_REGISTERS_POINTS points
    (measured faster for 512 and 1,024 grains), 40 below (faster for 64 grains); with prefetch
    loads 40 at any size, with compact_prefetch 48, per kernel; an explicit cap is kept for
    both kernels."""
    import numpy as np

    from pd.model import HORIZON_RATIO, Material, ModelBuilder
    from pd.solver import SolverADR
    from pd.tuning import AUTO_REGISTERS_POINTS, ADRTuning, auto_max_registers

    assert ADRTuning().max_registers is None and ADRTuning.for_device("cpu").max_registers is None
    assert auto_max_registers(AUTO_REGISTERS_POINTS) == (32, 32)
    assert auto_max_registers(AUTO_REGISTERS_POINTS - 1) == (40, 40)
    assert auto_max_registers(3147 * 64) == (40, 40) and auto_max_registers(3147 * 512) == (32, 32)
    assert auto_max_registers(3147 * 512, ("prefetch", "plain")) == (40, 40)
    assert auto_max_registers(3147 * 512, ("prefetch", "compact_prefetch")) == (40, 48)
    h = 1.0e-4
    b = ModelBuilder()
    b.add_grain(np.mgrid[0:4, 0:4, 0:4].reshape(3, -1).T * h, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    model = b.finalize("cpu")
    assert SolverADR(model).max_registers == (40, 40)
    assert SolverADR(model, tuning=ADRTuning(max_registers=0)).max_registers == (0, 0)
    assert SolverADR(model, tuning=ADRTuning(max_registers=24)).max_registers == (24, 24)
