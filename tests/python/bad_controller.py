#!/usr/bin/env python3
"""A controller that breaks the contract on purpose, for tests/controller_contract.rs:

    --break type-name   its command type is named anpid::CommandMsg.v1 (this build: .v2)
    --break layout      its command type swaps `kind` and `flags` (same name, size, alignment:
                        iceoryx2 alone would connect it)
"""

import argparse
import ctypes
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "python"))

import anpid_contract as ac  # noqa: E402


class OldCommandMsg(ac.CommandMsg):
    @staticmethod
    def type_name() -> str:
        return "anpid::CommandMsg.v1"


class SwappedCommandMsg(ctypes.Structure):
    _fields_ = [
        ("cycle", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("t", ctypes.c_double),
        ("signals", (ctypes.c_double * 2) * ac.SIGNAL_COUNT),
        ("state_published_ns", ctypes.c_uint64),
        ("state_received_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "anpid::CommandMsg.v2"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--break", dest="broken", choices=["type-name", "layout"], required=True)
    options, _ = parser.parse_known_args()
    command_type = OldCommandMsg if options.broken == "type-name" else SwappedCommandMsg
    run = ac.RunInfo.from_argv_or_env()
    connection = ac.connect(run, command_type=command_type)
    return connection.serve(lambda state: (0.0, 0.0))


if __name__ == "__main__":
    sys.exit(main())
