"""Checks python/anpid_contract.py's ctypes structures against `anpid contract --json` of the
binary in $ANPID_BIN: type name, size, alignment, every field's name, type, offset and size,
and the layout hash the handshake carries."""

import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "python"))

import anpid_contract as ac  # noqa: E402

contract = json.loads(subprocess.check_output([os.environ["ANPID_BIN"], "contract", "--json"]))
by_name = {m["type_name"]: m for m in contract["messages"]}
failures = []
for struct in (ac.StateMsg, ac.CommandMsg, ac.HelloMsg):
    ours = ac.layout(struct)
    theirs = by_name.get(ours["type_name"])
    if theirs is None:
        failures.append(f"{ours['type_name']}: not in the binary's contract")
        continue
    for key in ("size", "align", "hash", "canonical"):
        if ours[key] != theirs[key]:
            failures.append(f"{ours['type_name']} {key}: python {ours[key]!r}, binary {theirs[key]!r}")
    fields = [{k: f[k] for k in ("name", "type", "offset", "size")} for f in theirs["fields"]]
    if ours["fields"] != fields:
        failures.append(f"{ours['type_name']} fields: python {ours['fields']}, binary {fields}")
if contract["contract_version"] != 1:
    failures.append(f"contract version {contract['contract_version']}: update the binding")
if failures:
    print("\n".join(failures))
    sys.exit(1)
print("ctypes layouts match the binary's contract")
