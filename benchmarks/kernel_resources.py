"""Registers and stack frame (spill space) per thread of the PD bond kernels, compiled ahead of
time for a CUDA architecture with NVRTC — no GPU needed (Warp's ``compile_aot_module``).

    python benchmarks/kernel_resources.py --arch 90 --max-registers 0 40 32 [--fast-math both] [--packed both] [--slot-loads plain prefetch/compact_prefetch compact_prefetch]

Each combination for the general kernels (any grain) and the lattice-only ones, the dilatation
kernel with and without the bond-strength scatter (pd.solver_kernels.bond_kernels).

Occupancy on sm_90 follows from the registers: 65,536 per SM, 8 per thread granularity, whole
blocks of Warp's 256 threads, at most 64 resident warps:
warps/SM = min(64, 8 · floor(65536 / (256 · ceil8(regs)))).
A frame > 0 B means registers spilled to local memory.
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/kernel_resources.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.switches import SWITCH, add_switch  # noqa: E402

EIATTR_FRAME_SIZE = 0x11
EIATTR_REGCOUNT = 0x2F


def _sections(data: bytes):
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    stroff = secs[shstrndx][4]

    def name(o):
        return data[stroff + o : data.index(b"\0", stroff + o)].decode()

    return [(name(s[0]), s[1], s[4], s[5], s[6]) for s in secs]  # name, type, offset, size, link


def cubin_resources(path) -> dict:
    """{function symbol: {"registers": n, "frame_bytes": n}} from a cubin's .nv.info attributes."""
    data = Path(path).read_bytes()
    secs = _sections(data)
    syms = []
    for _name, typ, off, size, link in secs:
        if typ == 2:  # SHT_SYMTAB: 24-byte Elf64_Sym entries
            stroff = secs[link][2]
            for k in range(size // 24):
                st_name = struct.unpack_from("<I", data, off + 24 * k)[0]
                syms.append(data[stroff + st_name : data.index(b"\0", stroff + st_name)].decode())
    out = {}
    for name, _typ, off, size, _link in secs:
        if not name.startswith(".nv.info"):
            continue
        p = off
        while p < off + size:
            fmt, attr = data[p], data[p + 1]
            if fmt == 0x04:  # EIFMT_SVAL: 2-byte length, payload
                n = struct.unpack_from("<H", data, p + 2)[0]
                if attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and n == 8:
                    sym, val = struct.unpack_from("<II", data, p + 4)
                    key = "registers" if attr == EIATTR_REGCOUNT else "frame_bytes"
                    out.setdefault(syms[sym], {})[key] = val
                p += 4 + n
            elif fmt == 0x03:  # EIFMT_HVAL: 2-byte value
                p += 4
            else:  # EIFMT_NVAL / EIFMT_BVAL: no payload
                p += 2
    return out


def warps_per_sm(registers: int, block_dim: int = 256) -> int:
    """Resident warps per SM on sm_90 allowed by the register file (65,536 per SM, whole blocks)."""
    blocks = 65536 // (block_dim * ((registers + 7) // 8 * 8))
    return min(64, blocks * block_dim // 32)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=int, default=90)
    p.add_argument("--max-registers", type=int, nargs="*", default=[0])
    add_switch(p, "--fast-math")
    add_switch(p, "--packed", default="both", help="bond kernels with 128-bit packed loads (ADRTuning.packed_loads)")
    p.add_argument(
        "--slot-loads",
        nargs="*",
        default=["plain"],
        help="slot loads of the (dilatation, force) kernels (ADRTuning.dilatation_slot_loads, "
        "force_slot_loads): plain, prefetch, compact_prefetch, or D/F; auto = CUDA's pair",
    )
    a = p.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from pd import solver_kernels as K

    print(f"# PD bond kernels, sm_{a.arch} (NVRTC, ahead of time)")
    print(
        "| kernel | grains | scatter | max_registers | fast math | packed | slot loads | "
        "registers | frame (B) | warps / SM |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    fasts = SWITCH[a.fast_math]
    packs = SWITCH[a.packed]
    from benchmarks.bench_pd import parse_slot_loads
    from pd.tuning import AUTO_SLOT_LOADS

    loads = [
        tuple(AUTO_SLOT_LOADS["cuda"][k] if m == "auto" else m for k, m in enumerate(pair))
        for pair in parse_slot_loads(a.slot_loads)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for lattice_only in (False, True):
            for cap, fast, packed, (dl, fl) in [
                (c, f, q, m) for c in a.max_registers for f in fasts for q in packs for m in loads
            ]:
                for scatter in (True, False):
                    kernels = K.bond_kernels(cap, lattice_only, scatter, fast, packed, dl, fl)
                    # the force kernel has no scatter: listed once, with the scatter pair
                    for kernel in kernels if scatter else kernels[:1]:
                        d = Path(tmp) / f"{kernel.key}_{cap}_{lattice_only}_{scatter}_{fast}_{packed}_{dl}_{fl}"
                        paths = wp.compile_aot_module(kernel.module, arch=a.arch, use_ptx=False, module_dir=d)
                        for path in paths:
                            for sym, r in cubin_resources(path).items():
                                if "cuda_kernel_forward" not in sym:
                                    continue
                                name = "dilatation" if "dilatation" in sym else "force"
                                mode = dl if name == "dilatation" else fl
                                regs = r.get("registers", 0)
                                print(
                                    f"| {name} | {'lattice' if lattice_only else 'any'} | "
                                    f"{'yes' if scatter or name == 'force' else 'no'} | {cap or '-'} | "
                                    f"{'on' if fast else 'off'} | {'on' if packed else 'off'} | {mode} | "
                                    f"{regs} | {r.get('frame_bytes', 0)} | {warps_per_sm(regs)} |",
                                    flush=True,
                                )


if __name__ == "__main__":
    main()
