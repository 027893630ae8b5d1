#!/bin/bash
# Wall time of one sweep on one GPU three ways: its cases in turn (one rank), RANKS ranks at
# once without CUDA MPS, RANKS ranks under MPS (pdnscd batch --mps). docs/benchmarks.md,
# "Several cases on one GPU".
#
#   SWEEP=configs/sweep_s12_1000.toml STRAIN=0.01 RANKS=10 OUT=mps_out bash benchmarks/sweep_mps.sh
#
# SWEEP: the sweep TOML (each case is cut at STRAIN axial strain: a copy named mps_bench is
# written beside it, so its relative paths resolve); RANKS: MPI ranks for the parallel runs;
# PDNSCD: the command (default pdnscd; "python3 -m coupling.cli.main" where the package is on
# PYTHONPATH but not installed); MPIEXEC: default mpiexec; DEV1 / DEVN: the --device of the
# one-rank and the many-rank runs (default cuda:0 / cuda). A warm-up run of every case to a
# tenth of STRAIN (one rank) fills Warp's kernel cache first, so no timed run compiles.
# MODES: which of "warmup sequential ranks_no_mps ranks_mps" to run (default all); LIMIT: seconds
# each mode may take (default 3600; a mode cut off reports the cases it finished).
# Prints one line a mode: wall time of the whole job, and the sum of the cases' own times.
set -u
SWEEP=${SWEEP:-configs/sweep_s12_1000.toml}
STRAIN=${STRAIN:-0.01}
RANKS=${RANKS:-10}
OUT=${OUT:-mps_out}
PDNSCD=${PDNSCD:-pdnscd}
MPIEXEC=${MPIEXEC:-mpiexec}
MODES=${MODES:-warmup sequential ranks_no_mps ranks_mps}
LIMIT=${LIMIT:-3600}
mkdir -p "$OUT"
bench=$(dirname "$SWEEP")/_mps_bench.toml
cut() {  # cut STRAIN FILE: the sweep with every case ending at STRAIN
  sed -e "s/^\"triaxial.target_strain\" = .*/\"triaxial.target_strain\" = $1/" -e 's/^name = .*/name = "mps_bench"/' \
    "$SWEEP" > "$2"
}
trap 'rm -f "$bench"' EXIT
timed() {  # timed MODE DIR COMMAND...: run, print the job's wall time and the cases' summed time
  local mode=$1 dir=$2; shift 2
  case " $MODES " in *" $mode "*) ;; *) return;; esac
  local t0 t1
  t0=$(date +%s.%N)
  timeout "$LIMIT" "$@" --out "$dir" --no-viz --no-progress > "$OUT/$mode.log" 2>&1
  local rc=$?
  t1=$(date +%s.%N)
  python3 - "$mode" "$rc" "$t0" "$t1" "$dir" <<'PY'
import json, sys
from pathlib import Path
mode, rc, t0, t1, d = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), Path(sys.argv[5])
cases = json.loads((d / "manifest.json").read_text())["cases"] if (d / "manifest.json").exists() else {}
el = [c.get("elapsed_s") or 0.0 for c in cases.values()]
done = sum(c.get("state") == "done" for c in cases.values())
print(f"{mode:14s} rc {rc}  wall {t1 - t0:7.1f} s  cases done {done}/{len(cases)}  "
      f"case times: sum {sum(el):7.1f} s, max {max(el, default=0):6.1f} s", flush=True)
PY
}
cut "$(python3 -c "print($STRAIN / 10)")" "$bench"
timed warmup "$OUT/warmup" $PDNSCD batch "$bench" --device "${DEV1:-cuda:0}"
cut "$STRAIN" "$bench"
timed sequential "$OUT/sequential" $PDNSCD batch "$bench" --device "${DEV1:-cuda:0}"
timed ranks_no_mps "$OUT/ranks" $MPIEXEC -n "$RANKS" $PDNSCD batch "$bench" --device "${DEVN:-cuda}"
timed ranks_mps "$OUT/ranks_mps" $MPIEXEC -n "$RANKS" $PDNSCD batch "$bench" --device "${DEVN:-cuda}" --mps
echo quit | nvidia-cuda-mps-control 2>/dev/null || true
