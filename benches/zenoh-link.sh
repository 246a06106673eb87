#!/usr/bin/env bash
# The loop over Zenoh across a veth pair between two network namespaces (issue 21), against
# the raw Zenoh ping-pong of `anpid baseline --zenoh` on the same pair and the shared-memory
# loop on one machine, interleaved round by round. Needs root and iproute2; release build.
#
#   benches/zenoh-link.sh [ROUNDS] [SECONDS] [RATE...]
#
# PREVIOUS=path/to/an/older/anpid adds that build's loop over the same pair to every round (its
# own controller-host on port 7448: both ends must run one version), the previous-build anchor.
# LINK_WAITS="event yield" measures each with both ends of the link (and the ping-pong's
# pinger) waiting that way (`loop.link_wait`; default event).
# HOST_CONFIG=FILE starts the controller host with `--config FILE` (its own [rt.controller]:
# where the host's controller runs and at what priority).
# LOOP_ONLY=1 runs the loop over Zenoh alone (no ping-pong, no shared-memory loop): the sweep
# for the highest rate within 0.1 % misses, e.g. LOOP_ONLY=1 WAITS="event spin" … 1 60 200 500.
#
# Prints one JSON line per measurement (round, what, rate, wait, p50/p99 of the round trip in
# µs, misses, cycles); BENCHMARKS.md holds the figures and the ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
seconds=${2:-10}
shift 2 || true
rates=("${@:-1000}")
anpid=${ANPID:-target/release/anpid}
[ -x "$anpid" ] || { echo "build first: cargo build --release" >&2; exit 2; }

ws=anpid-bench-ws-$$ host=anpid-bench-host-$$ out=$(mktemp -d)
cleanup() {
    [ -n "${host_pid:-}" ] && kill "$host_pid" 2>/dev/null || true
    [ -n "${previous_host_pid:-}" ] && kill "$previous_host_pid" 2>/dev/null || true
    ip netns del "$ws" 2>/dev/null || true
    ip netns del "$host" 2>/dev/null || true
    rm -rf "$out"
}
trap cleanup EXIT
ip netns add "$ws"
ip netns add "$host"
ip -n "$ws" link set lo up
ip -n "$host" link set lo up
ip -n "$ws" link add bw$$ type veth peer name bh$$ netns "$host"
ip -n "$ws" addr add 10.203.0.1/24 dev bw$$
ip -n "$host" addr add 10.203.0.2/24 dev bh$$
ip -n "$ws" link set bw$$ up
ip -n "$host" link set bh$$ up

head -c 32 /dev/urandom | base64 > "$out/secret"
chmod 600 "$out/secret"
endpoint=tcp/10.203.0.2:7447
host_config=()
[ -n "${HOST_CONFIG:-}" ] && host_config=(--config "$HOST_CONFIG")
ip netns exec "$host" "$anpid" controller-host --listen "$endpoint" --secret-file "$out/secret" \
    "${host_config[@]}" --out "$out/served" > "$out/host.log" 2>&1 &
host_pid=$!
previous=${PREVIOUS:-}
if [ -n "$previous" ]; then
    ip netns exec "$host" "$previous" controller-host --listen tcp/10.203.0.2:7448 \
        --secret-file "$out/secret" --out "$out/served-previous" > "$out/host-previous.log" 2>&1 &
    previous_host_pid=$!
fi
sleep 1

summary() { # what rate wait json-file round link-wait
    python3 - "$@" <<'EOF'
import json, sys
what, rate, wait, path, round_, link_wait = sys.argv[1:7]
r = json.load(open(path))
if what == "zenoh_pingpong":
    s = r["zenoh"]["round_trip_us"]; misses = None; cycles = s["count"]
else:
    s = r["latency_us"]["round_trip"]; misses = r["deadline_misses"]; cycles = r["cycles_completed"]
print(json.dumps({"round": int(round_), "what": what, "rate": float(rate), "wait": wait,
                  "link_wait": link_wait,
                  "p50_us": s["p50"], "p99_us": s["p99"], "misses": misses, "cycles": cycles,
                  "status": r.get("status"), "rt_count": s.get("count"), "errors": r.get("errors")}))
EOF
}

for round in $(seq 1 "$rounds"); do
    for rate in "${rates[@]}"; do
        for wait in ${WAITS:-event spin}; do
          for link_wait in ${LINK_WAITS:-event}; do
            set_link=(--set loop.link_wait=\"$link_wait\")
            set_wait=()
            # A spinning plant needs the controller on the other CPU (on one machine).
            [ "$wait" = spin ] && set_wait=(--set loop.plant_wait=\"spin\" --set rt.controller.cpu=1)
            if [ -z "${LOOP_ONLY:-}" ]; then
                ip netns exec "$ws" "$anpid" baseline --json --rate "$rate" --duration "$seconds" \
                    "${set_link[@]}" --zenoh "$endpoint" --secret-file "$out/secret" > "$out/floor.json"
                summary zenoh_pingpong "$rate" "$wait" "$out/floor.json" "$round" "$link_wait"
            fi
            ip netns exec "$ws" "$anpid" run --json --mode deadline --rate "$rate" \
                --duration "$seconds" "${set_wait[@]}" "${set_link[@]}" --controller-at "$endpoint" \
                --secret-file "$out/secret" --out "$out/runs" > "$out/remote.json" || true
            summary zenoh_loop "$rate" "$wait" "$out/remote.json" "$round" "$link_wait"
            if [ -n "$previous" ]; then
                ip netns exec "$ws" "$previous" run --json --mode deadline --rate "$rate" \
                    --duration "$seconds" "${set_wait[@]}" --controller-at tcp/10.203.0.2:7448 \
                    --secret-file "$out/secret" --out "$out/runs" > "$out/previous.json" || true
                summary zenoh_loop_previous "$rate" "$wait" "$out/previous.json" "$round" "$link_wait"
            fi
            [ -n "${LOOP_ONLY:-}" ] && continue
            # The shared-memory loop has no link: measured once per wait.
            [ "$link_wait" != "$(set -- ${LINK_WAITS:-event}; echo "$1")" ] && continue
            "$anpid" run --json --mode deadline --rate "$rate" --duration "$seconds" \
                "${set_wait[@]}" --out "$out/runs" > "$out/local.json" || true
            summary shm_loop "$rate" "$wait" "$out/local.json" "$round" "$link_wait"
          done
        done
    done
done
