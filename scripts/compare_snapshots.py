#!/usr/bin/env python3
"""Compares two snapshots of scripts/snapshot.sh: every file byte for byte, except what two
snapshots of one build differ in (wall times, temporary directories). Exit 1 on a difference.

    scripts/compare_snapshots.py OLD NEW
"""
import json
import re
import sys
from pathlib import Path

# What differs between two snapshots of one build: how long a run took.
VOLATILE_KEYS = {"wall_s", "realtime_factor"}
TEMPORARY = re.compile(r"/tmp/\.tmp[A-Za-z0-9]+")
# The cargo test log: its timing line and the progress dots' wrapping.
NOT_COMPARED = {"cli_config-test.log"}


def without_volatile(value):
    if isinstance(value, dict):
        return {k: without_volatile(v) for k, v in value.items() if k not in VOLATILE_KEYS}
    if isinstance(value, list):
        return [without_volatile(v) for v in value]
    return value


def normalised(path: Path):
    text = TEMPORARY.sub("$TMP", path.read_text(errors="replace"))
    if path.suffix == ".out":
        try:
            return json.dumps(without_volatile(json.loads(text)), indent=1, sort_keys=True)
        except json.JSONDecodeError:
            pass
    return text


def main() -> int:
    old, new = Path(sys.argv[1]), Path(sys.argv[2])
    names = sorted({p.name for p in old.iterdir()} | {p.name for p in new.iterdir()})
    differ = 0
    for name in names:
        if name in NOT_COMPARED or (old / name).is_dir():
            continue
        if not (old / name).exists() or not (new / name).exists():
            print(f"{name}: only in {'new' if (new / name).exists() else 'old'}")
            differ += 1
            continue
        a, b = normalised(old / name), normalised(new / name)
        if a != b:
            first = next(
                (i for i, (x, y) in enumerate(zip(a.splitlines(), b.splitlines())) if x != y),
                min(len(a.splitlines()), len(b.splitlines())),
            )
            print(f"{name}: differs from line {first + 1}")
            differ += 1
    compared = len([n for n in names if n not in NOT_COMPARED])
    print(f"{compared} files compared, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
