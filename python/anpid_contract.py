"""The anpid controller contract for Python: ctypes mirrors of the messages and a helper that
joins a run as its controller through the official `iceoryx2` package (0.10.0, the Rust crate's
version; python/requirements.txt).

The contract itself is docs/controller-contract.md; `anpid contract --json` prints the layouts
this module must match (tests/python/test_contract_layout.py checks it). A controller:

    import anpid_contract as ac

    def step(state):                      # an ac.StateMsg, every state in order
        return (0.0, 0.0)                 # tau (N m), or a full ac.CommandMsg signals array

    run = ac.RunInfo.from_argv_or_env()   # what `anpid run --controller-cmd` passes
    raise SystemExit(ac.connect(run).serve(step))

`serve` stamps `state_received_ns` and `published_ns` (CLOCK_MONOTONIC), publishes the command,
notifies the command event, ends on the plant's end marker (exit status 0) and sends the abort
marker on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

SIGNAL_COUNT = 14
SIGNALS = ("tau", "x", "dx", "x_d", "dx_d", "e", "de", "ev", "k0", "kp", "kd", "ki", "u_pid", "u_nn")

KIND_SAMPLE = 0
KIND_END = 1
KIND_ABORT = 2

FLAG_NOT_FINITE = 1

HELLO_MAGIC = int.from_bytes(b"anpidhi1", "little")
HELLO_NAME_BYTES = 64

# Subscriber depth for states: every state in order even when the controller falls behind.
PEER_BUFFER = 64


class StateMsg(ctypes.Structure):
    """Plant -> controller: the state at tick k."""

    _fields_ = [
        ("cycle", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("t", ctypes.c_double),
        ("q", ctypes.c_double * 2),
        ("dq", ctypes.c_double * 2),
        ("scheduled_ns", ctypes.c_uint64),
        ("wake_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        # Age (ns) of the last command the plant applied in the previous sample, when it
        # acted: a latency-aware controller's measured loop delay.
        ("command_age_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "anpid::StateMsg.v2"


class CommandMsg(ctypes.Structure):
    """Controller -> plant: tau_k (signals[0]) and the controller's other signals."""

    _fields_ = [
        ("cycle", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("t", ctypes.c_double),
        ("signals", (ctypes.c_double * 2) * SIGNAL_COUNT),
        ("state_published_ns", ctypes.c_uint64),
        ("state_received_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "anpid::CommandMsg.v2"


class HelloMsg(ctypes.Structure):
    """Controller -> plant, once, first: the start-up handshake."""

    _fields_ = [
        ("magic", ctypes.c_uint64),
        ("pid", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("state_hash", ctypes.c_uint64),
        ("command_hash", ctypes.c_uint64),
        ("state_type", ctypes.c_uint8 * HELLO_NAME_BYTES),
        ("command_type", ctypes.c_uint8 * HELLO_NAME_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "anpid::HelloMsg.v1"


_PRIMITIVES = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_double: "f64",
}


def wire_type(ctype) -> str:
    """The contract's name of a ctypes type: u64, f64, [f64; 2], [[f64; 2]; 14]..."""
    if ctype in _PRIMITIVES:
        return _PRIMITIVES[ctype]
    if issubclass(ctype, ctypes.Array):
        return f"[{wire_type(ctype._type_)}; {ctype._length_}]"
    return ctype.__name__


def canonical(struct) -> str:
    """The layout's canonical text, exactly as the Rust side builds it (src/ipc/contract.rs)."""
    name = struct.type_name() if hasattr(struct, "type_name") else struct.__name__
    text = f"{name} size={ctypes.sizeof(struct)} align={ctypes.alignment(struct)}"
    for field_name, ctype in struct._fields_:
        descriptor = getattr(struct, field_name)
        text += f";{field_name}:{wire_type(ctype)}@{descriptor.offset}+{descriptor.size}"
    return text


def fnv1a64(data: bytes) -> int:
    value = 0xCBF29CE484222325
    for byte in data:
        value ^= byte
        value = (value * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return value


def layout_hash(struct) -> int:
    return fnv1a64(canonical(struct).encode())


def layout(struct) -> dict:
    """The layout in the shape of `anpid contract --json`'s messages (without units)."""
    return {
        "type_name": struct.type_name(),
        "size": ctypes.sizeof(struct),
        "align": ctypes.alignment(struct),
        "fields": [
            {
                "name": name,
                "type": wire_type(ctype),
                "offset": getattr(struct, name).offset,
                "size": getattr(struct, name).size,
            }
            for name, ctype in struct._fields_
        ],
        "hash": f"{layout_hash(struct):016x}",
        "canonical": canonical(struct),
    }


def monotonic_ns() -> int:
    """The clock every stamp of the contract is on."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


@dataclass
class RunInfo:
    """What `anpid run --controller-cmd` hands the controller (arguments win over the
    environment)."""

    run_id: str
    config: str
    service_prefix: str
    iceoryx_prefix: str
    iceoryx_root: str

    @staticmethod
    def from_argv_or_env(argv: Sequence[str] | None = None) -> "RunInfo":
        parser = argparse.ArgumentParser(add_help=False)
        parser.add_argument("--run-id", default=os.environ.get("ANPID_RUN_ID"))
        parser.add_argument("--config", default=os.environ.get("ANPID_CONFIG"))
        parser.add_argument("--service-prefix", default=os.environ.get("ANPID_SERVICE_PREFIX"))
        parser.add_argument("--iceoryx-prefix", default=os.environ.get("ANPID_ICEORYX_PREFIX"))
        parser.add_argument("--iceoryx-root", default=os.environ.get("ANPID_ICEORYX_ROOT"))
        known, _ = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
        missing = [k for k, v in vars(known).items() if not v]
        if missing:
            raise SystemExit(
                "anpid_contract: missing " + ", ".join("--" + m.replace("_", "-") for m in missing)
                + " (start this controller with `anpid run --controller-cmd`)"
            )
        return RunInfo(
            known.run_id, known.config, known.service_prefix, known.iceoryx_prefix, known.iceoryx_root
        )

    def load_config(self) -> dict:
        """The run's resolved configuration (TOML) as a dict."""
        import tomllib

        with open(self.config, "rb") as file:
            return tomllib.load(file)


class ContractError(RuntimeError):
    pass


def _iox():
    import iceoryx2

    return iceoryx2


def _name_bytes(name: str):
    raw = name.encode()[:HELLO_NAME_BYTES]
    return (ctypes.c_uint8 * HELLO_NAME_BYTES)(*raw)


def hello_for(state_type=StateMsg, command_type=CommandMsg) -> HelloMsg:
    return HelloMsg(
        magic=HELLO_MAGIC,
        pid=os.getpid(),
        _reserved=0,
        state_hash=layout_hash(state_type),
        command_hash=layout_hash(command_type),
        state_type=_name_bytes(state_type.type_name()),
        command_type=_name_bytes(command_type.type_name()),
    )


class Connection:
    """The controller's ports on one run."""

    def __init__(self, run: RunInfo, state_type=StateMsg, command_type=CommandMsg, hello=None,
                 timeout_s: float = 10.0):
        iox2 = _iox()
        iox2.set_log_level(iox2.LogLevel.Error)
        self.iox2 = iox2
        self.run = run
        self.state_type = state_type
        self.command_type = command_type
        config = iox2.config.default()
        config.global_cfg.prefix = iox2.FileName.new(run.iceoryx_prefix)
        config.global_cfg.root_path = iox2.Path.new(run.iceoryx_root)
        self.node = (
            iox2.NodeBuilder.new()
            .config(config)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        deadline = time.monotonic() + timeout_s

        def name(leaf):
            return iox2.ServiceName.new(run.service_prefix + leaf)

        def retry(open_it, what):
            while True:
                try:
                    return open_it()
                except Exception as error:  # the plant may not have created it yet
                    if "DoesNotExist" not in repr(error) and "DoesNotExist" not in str(type(error)):
                        raise ContractError(f"cannot open {run.service_prefix}{what}: {error!r}") from error
                    if time.monotonic() > deadline:
                        raise ContractError(
                            f"{run.service_prefix}{what} did not appear within {timeout_s} s"
                        ) from error
                    time.sleep(0.005)

        # The handshake first: the plant refuses another contract with a clear error.
        self._hello_service = hello_service = retry(
            lambda: self.node.service_builder(name("hello")).publish_subscribe(HelloMsg).open(), "hello"
        )
        self.hello_publisher = hello_service.publisher_builder().create()
        self.hello = hello if hello is not None else hello_for(state_type, command_type)
        self.hello_publisher.send_copy(self.hello)
        try:
            self._open_loop_services(name, retry, state_type, command_type)
        except Exception:
            # Leave the plant time to take the handshake: its refusal names the mismatch,
            # which is clearer than this process's own error. Repeat it meanwhile, as the
            # loop does until the first state: a sample sent before the plant's subscriber
            # connected is not delivered.
            for _ in range(100):
                self.hello_publisher.send_copy(self.hello)
                time.sleep(0.02)
            raise

    def _open_loop_services(self, name, retry, state_type, command_type):
        state = retry(
            lambda: self.node.service_builder(name("state")).publish_subscribe(state_type).open(), "state"
        )
        command = retry(
            lambda: self.node.service_builder(name("command")).publish_subscribe(command_type).open(),
            "command",
        )
        state_event = retry(lambda: self.node.service_builder(name("state")).event().open(), "state event")
        command_event = retry(
            lambda: self.node.service_builder(name("command")).event().open(), "command event"
        )
        self._services = (state, command, state_event, command_event)
        self.subscriber = state.subscriber_builder().buffer_size(PEER_BUFFER).create()
        self.listener = state_event.listener_builder().create()
        self.publisher = command.publisher_builder().create()
        self.notifier = command_event.notifier_builder().create()
        self.publisher.update_connections()

    def receive(self, timeout_s: float, greet: bool = False):
        """The next state (a copy), or None after `timeout_s` without one. With `greet` the
        handshake is sent again every 10 ms meanwhile (the plant's subscriber may have come
        after the first one; duplicates are harmless)."""
        end = time.monotonic() + timeout_s
        while True:
            if greet:
                self.hello_publisher.send_copy(self.hello)
            sample = self.subscriber.receive()
            if sample is not None:
                state = self.state_type.from_buffer_copy(sample.payload().contents)
                del sample
                return state
            left = end - time.monotonic()
            if left <= 0 or _stop_requested:
                return None
            self.listener.timed_wait(self.iox2.Duration.from_millis(max(1, min(10, int(left * 1e3)))))

    def publish(self, command) -> None:
        command.published_ns = monotonic_ns()
        self.publisher.send_copy(command)
        self.notifier.notify()

    def abort(self, cycle: int) -> None:
        self.publisher.send_copy(self.command_type(cycle=cycle, kind=KIND_ABORT))
        self.notifier.notify()

    def serve(self, step: Callable, first_timeout_s: float = 30.0, timeout_s: float = 10.0) -> int:
        """Answers every state in order with `step(state)` -> tau (2 numbers) or a full signals
        array (14 x 2). Returns the exit status: 0 at the plant's end marker, 1 otherwise."""
        _install_stop_handler()
        expected = 0
        first = True
        while True:
            if _stop_requested:
                self.abort(expected)
                return 128 + _stop_requested
            state = self.receive(first_timeout_s if first else timeout_s, greet=first)
            if state is None:
                if _stop_requested:
                    continue
                print(f"anpid_contract: no state for {timeout_s} s after cycle {expected}", file=sys.stderr)
                return 1
            received = monotonic_ns()
            first = False
            if state.kind == KIND_END:
                return 0
            if state.kind == KIND_ABORT:
                print(f"anpid_contract: the plant aborted at cycle {state.cycle}", file=sys.stderr)
                return 1
            expected = state.cycle + 1
            output = step(state)
            command = self.command_type()
            command.cycle = state.cycle
            command.kind = KIND_SAMPLE
            command.t = state.t
            if len(output) == 2 and not hasattr(output[0], "__len__"):
                command.signals[0][0] = float(output[0])
                command.signals[0][1] = float(output[1])
            else:
                for i, pair in enumerate(output):
                    command.signals[i][0] = float(pair[0])
                    command.signals[i][1] = float(pair[1])
            tau = command.signals[0]
            if not all(v == v and abs(v) != float("inf") for v in (tau[0], tau[1])):
                tau[0] = 0.0
                tau[1] = 0.0
                command.flags = FLAG_NOT_FINITE
            command.state_published_ns = state.published_ns
            command.state_received_ns = received
            self.publish(command)


def connect(run: RunInfo, **kwargs) -> Connection:
    return Connection(run, **kwargs)


_stop_requested = 0


def _on_stop(signum, _frame):
    global _stop_requested
    if not _stop_requested:
        _stop_requested = signum


def _install_stop_handler() -> None:
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, _on_stop)
