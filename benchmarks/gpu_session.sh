#!/bin/bash
# Every GPU figure of docs/benchmarks.md in one device call, most important first, within a
# wall-clock budget (the device tool gives at most 600 s a call and 30 min a session).
#
#   START=$(date +%s) LIMIT=570 BW=4800 bash benchmarks/gpu_session.sh
#
# START: epoch seconds when the call began (set it before installing Warp); LIMIT: seconds
# the whole call may take; BW: the card's memory bandwidth in GB/s for the PD roofline
# (H100 SXM 3350, H200 4800); PAPER=0 leaves the paper case out (run it in a call of its own with
# benchmarks/paper_case.py, and go on from its specimen.h5 with --specimen in the next);
# SKIP="bench_nscd ...": leave those steps out; PD_BATCH, PD_MAXREG, PD_FAST, PD_PACKED, PD_LOADS, PD_MAX: bench_pd's
# batches (default 512 1024 64 1), register caps (default: none given, i.e. the automatic cap of
# each kernel; a value caps both kernels), fast math (off/on/both, default on), 128-bit packed loads
# (ADRTuning.packed_loads; off/on/both, default on), slot loads (--slot-loads items: plain, prefetch,
# compact_prefetch or D/F pairs of those; default "auto prefetch": CUDA's automatic pair, dilatation
# prefetch / force compact_prefetch at caps 40 / 48, against prefetch in both kernels) and seconds; NCU_PACKED: packed loads in the ncu steps (off/on, default on); NSCD_BODIES, NSCD_MAX: bench_nscd's body counts and seconds; TC_COUNTS, TC_CONS, TC_MAX: triaxial_cost's grain counts, consolidation
# step cap and seconds;
# PDB_MAX, PDB_ARGS, PDB_CASES: seconds, more flags (e.g. "--max-grains 128") and the saved candidates of the paper-load PD batch
# (bench_pd_batch.py; default the committed 600-step batch, PDB_CASES= dumps one 5 steps in);
# PAPER_ARGS: more paper_case.py flags (e.g. "--pd-exact-math");
# SPECIMEN=path: the paper case shears from that consolidated specimen.h5 (no consolidation;
# default benchmarks/specimens/paper_5000_s12_agitated.h5, SPECIMEN= to consolidate on the GPU). Results go to $OUT (or ./gpu_out): one file per benchmark.
# Order: PD bond rate (issue 9 target), ncu counters of the bond kernels (SKIP="ncu_pd_off ncu_pd_on" leaves them out), NSCD contact_colored sweep rate, the CUDA tests of the newest
# kernels (TESTS_MAX seconds), PD grain analyses under contact
# loads, the PD batch of the paper specimen's first screening (bench_pd_batch.py), NC wall time per 1 % strain against N, then the paper-size crushable case with the
# time that is left (its JSON: time split, projected hours to 60 %, void ratio).
set -u
START=${START:-$(date +%s)}
LIMIT=${LIMIT:-570}
BW=${BW:-3350}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1  # a step cut off by its timeout still leaves every line it printed
F='^Warp\|^   \|^Module'
left() { echo $((LIMIT - ($(date +%s) - START))); }
step() {  # step NAME MAX_SECONDS COMMAND...: run when enough time is left, output to $OUT/NAME.txt
  local name=$1 max=$2; shift 2
  case " ${SKIP:-} " in *" $name "*) echo "skip $name (SKIP)"; return;; esac
  local t; t=$(left)
  if [ "$t" -lt 20 ]; then echo "skip $name ($t s left)"; return; fi
  [ "$t" -lt "$max" ] && max=$t
  echo "== $name ($(date -u +%H:%M:%S), up to $max s)"
  timeout "$max" "$@" 2>&1 | grep --line-buffered -v "$F" | tee "$OUT/$name.txt"
}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
step bench_pd ${PD_MAX:-150} python benchmarks/bench_pd.py --device cuda:0 --batch ${PD_BATCH:-512 1024 64 1} --iterations 20 ${PD_MAXREG:+--max-registers $PD_MAXREG} --fast-math ${PD_FAST:-on} --packed ${PD_PACKED:-on} --slot-loads ${PD_LOADS:-auto prefetch} --table --bandwidth "$BW"
# hardware counters of the two bond kernels and the ADR update (exact, then fast math) when ncu can read them
# (Firecracker machines; KINDS.md): occupancy, issue rate, stall reasons, memory traffic
NCU="ncu --clock-control none --target-processes all -k regex:dilatation_kernel|force_kernel|adr_update_kernel --launch-skip 15 --launch-count 3 --section SpeedOfLight --section Occupancy --section LaunchStats --section SchedulerStats --section WarpStateStats --section MemoryWorkloadAnalysis"
for fm in off on; do
  # --log-file: the report's lines are indented, and step's filter of Warp's log lines would drop them
  step ncu_pd_$fm ${NCU_MAX:-60} $NCU --log-file "$OUT/ncu_pd_$fm.log" python benchmarks/bench_pd.py --device cuda:0 --batch 512 --iterations 2 --max-registers 0 --fast-math $fm --packed ${NCU_PACKED:-on} --table
done
step bench_nscd ${NSCD_MAX:-60} python benchmarks/bench_nscd.py --device cuda:0 --bodies ${NSCD_BODIES:-5000 80000} --sweeps 100 --steps 2 --method contact_colored --graph on
# the newest CUDA paths (contact_colored, fast-math bond kernels, the PD batch's device component summary) checked by their tests
PDNSCD_TEST_DEVICES=cuda:0 step gpu_tests ${TESTS_MAX:-240} python -m pytest -q -p no:cacheprovider \
  tests/nscd/test_nscd_contact_colour.py tests/pd/test_pd_solver.py tests/pd/test_pd_exchange.py tests/coupling/test_replacement.py
step bench_coupling_pd 60 python benchmarks/bench_coupling.py pd --grains 64 --spacing 0.055 --device cuda:0
# the PD batch of the paper specimen's first screening at the paper's loads, profiled, with its
# time split: the committed 600-step batch (PDB_CASES; benchmarks/specimens/README.md), else one
# dumped 5 steps in (PDB_CASES=)
PDB_CASES=${PDB_CASES-benchmarks/specimens/screening600_paper_s12.npz}
if [ -z "$PDB_CASES" ]; then
  step pd_batch_dump 60 python benchmarks/bench_pd_batch.py dump --device cuda:0 --out "$OUT/screening.npz"
  PDB_CASES="$OUT/screening.npz"
fi
[ -f "$PDB_CASES" ] && step pd_batch ${PDB_MAX:-150} python benchmarks/bench_pd_batch.py run --device cuda:0 \
  --cases "$PDB_CASES" --profile ${PDB_ARGS:-}
step triaxial_cost ${TC_MAX:-100} python benchmarks/triaxial_cost.py --device cuda:0 --counts ${TC_COUNTS:-300 1000} --strain 0.01 --max-consolidation-steps ${TC_CONS:-2500}
# the committed paper specimen (benchmarks/specimens/README.md) unless SPECIMEN is set ("" = consolidate)
SPECIMEN=${SPECIMEN-benchmarks/specimens/paper_5000_s12_agitated.h5}
t=$(left)
if [ "${PAPER:-1}" = 1 ] && [ "$t" -gt 120 ]; then
  echo "== paper_case ($t s)"
  # straight into $OUT (no tail, no copy afterwards): whatever it wrote comes back even when the
  # device call is cut off (session 4 lost a whole run to a buffered | tail)
  python benchmarks/paper_case.py --device cuda:0 --prep-budget $((t / 3)) --budget "$t" --wall-limit $((t - 30)) \
    ${SPECIMEN:+--specimen "$SPECIMEN"} \
    --progress-every 30 ${PAPER_ARGS:-} --out "$OUT/paper_case" 2>&1 | grep --line-buffered -v "$F" > "$OUT/paper_case.txt"
  tail -5 "$OUT/paper_case.txt"
else
  echo "skip paper_case ($t s left)"
fi
