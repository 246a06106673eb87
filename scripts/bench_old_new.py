#!/usr/bin/env python3
# Interleaved old/new builds: sim loop time, replay wall time, 10 kHz round trip.
# usage: scripts/bench_old_new.py OLD_ANPID NEW_ANPID ROUNDS LOG (LOG: a `sim --mcap` log to replay)
# The sim runs config/case2_circle.toml (path below).
import json, subprocess, sys, time, statistics, tempfile, os
old, new, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
log = sys.argv[4]
res = {b: {"sim_s": [], "replay_s": [], "rt_p50": [], "rt_p99": [], "misses": [], "steal": []} for b in ("old", "new")}
def wall(cmd):
    t = time.perf_counter(); p = subprocess.run(cmd, capture_output=True); return time.perf_counter() - t, p
for r in range(rounds):
    for name, b in (("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old)):
        ts = []
        for _ in range(5):
            w, p = wall([b, "sim", "--config", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "config", "case2_circle.toml"), "--json"]); assert p.returncode == 0; ts.append(json.loads(p.stdout)["wall_s"])
        res[name]["sim_s"].append(min(ts))
        ts = []
        for _ in range(3):
            w, p = wall([b, "replay", log, "--json"]); assert p.returncode == 0, p.stderr; ts.append(w)
        res[name]["replay_s"].append(min(ts))
        d = tempfile.mkdtemp(prefix="b20")
        p = subprocess.run([b, "run", "--rate", "10000", "--duration", "5", "--json", "--out", d, "--set", "loop.max_consecutive_misses=0"], capture_output=True)
        rep = json.loads(p.stdout)
        l = rep["latency_us"]["round_trip"]
        res[name]["rt_p50"].append(l["p50"]); res[name]["rt_p99"].append(l["p99"]); res[name]["misses"].append(rep["deadline_misses"])
        res[name]["steal"].append(rep.get("machine", {}).get("steal_ms"))
        subprocess.run(["rm", "-rf", d])
print(json.dumps(res))
for k in ("sim_s", "replay_s", "rt_p50", "rt_p99"):
    o, n = statistics.median(res["old"][k]), statistics.median(res["new"][k])
    print(f"{k}: old median {o:.4g}, new median {n:.4g}, new/old {n/o:.3f}  (old {res['old'][k]}, new {res['new'][k]})")
print("misses old", res["old"]["misses"], "new", res["new"]["misses"], "steal_ms old", res["old"]["steal"], "new", res["new"]["steal"])
