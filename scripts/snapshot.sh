#!/usr/bin/env bash
# Records every output the restructure of issue 20 must keep byte for byte, from one build:
#   scripts/snapshot.sh OUT [LOGS]
# OUT receives one file per command (stdout, stderr and exit code). LOGS holds the IPC logs
# the analysis commands read; when it does not exist yet, this build records them there (an
# old build's logs are what a new build must still report and replay bit for bit).
# Compare two snapshots with scripts/compare_snapshots.py OLD NEW.
# The binaries are this checkout's release build (built here, into $CARGO_TARGET_DIR when set);
# the bad-input matrix is the exit code and message of every `anpid` call in
# tests/it/cli_config.rs, recorded by it.
set -euo pipefail
out=$(realpath -m "$1")
logs=$(realpath -m "${2:-$out/logs}")
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
cargo build --release --quiet --bins --examples
bin=$(realpath -m "${CARGO_TARGET_DIR:-$root/target}")/release/anpid
mkdir -p "$out"

# Runs `anpid ARGS…` into $out/NAME.{out,err,code}.
record() {
    local name=$1
    shift
    local code=0
    "$bin" "$@" >"$out/$name.out" 2>"$out/$name.err" || code=$?
    echo "$code" >"$out/$name.code"
}

controllers=(cpid apid anpid ct anpid_ff anpid_plus)
all=$(IFS=,; echo "${controllers[*]}")
record table1 table1 --json --controllers "$all"
for config in config/case*.toml config/default.toml; do
    scenario=$(basename "$config" .toml)
    for controller in "${controllers[@]}"; do
        record "sim-$scenario-$controller" sim --config "$config" --controller "$controller" \
            --json --csv "$out/sim-$scenario-$controller.csv"
    done
done
record sim-latency sim --latency normal:300,200 --json
record sim-latency-zero sim --latency normal:450,200 --set loop.fallback=zero --json
record budget budget --json
record contract contract --json

if [ ! -d "$logs" ]; then
    mkdir -p "$logs"
    # The external controller is the example Python PD controller (iceoryx2's Python
    # package: .ci/run's venv, or $ANPID_PYTHON).
    python=${ANPID_PYTHON:-${TMPDIR:-/tmp}/anpid-ci-venv/bin/python}
    external="$python $root/examples/python/pd_controller.py"
    "$bin" run --duration 2 --mode deadline --out "$logs/deadline" --json >/dev/null || true
    "$bin" run --duration 2 --mode lockstep --out "$logs/lockstep" --json >/dev/null || true
    "$bin" run --duration 2 --mode deadline --controller-cmd "$external" \
        --out "$logs/external" --json >/dev/null || true
    echo "$external" >"$logs/external/controller_cmd"
    "$bin" sim --latency normal:450,200 --set loop.fallback=zero \
        --mcap "$logs/sim-zero.mcap" >/dev/null
fi
analyse() {
    local name=$1 log=$2
    shift 2
    record "report-$name" report "$log" --json
    record "replay-$name" replay "$log" --json "$@"
    record "resim-$name" replay "$log" --resim --json "$@"
}
for run in deadline lockstep; do
    analyse "$run" "$(ls "$logs/$run"/*/run.mcap)"
done
analyse external "$(ls "$logs/external"/*/run.mcap)" \
    --controller-cmd "$(cat "$logs/external/controller_cmd")"
analyse sim-zero "$logs/sim-zero.mcap"

ANPID_RECORD_OUTCOMES="$out/bad-inputs.jsonl" cargo test --quiet --test it cli_config:: \
    >"$out/cli_config-test.log" 2>&1 || echo "cli_config tests failed: $out/cli_config-test.log"
echo "snapshot in $out (logs in $logs)"
