"""A Foxglove WebSocket client for tests/live_view.rs.

The protocol is Foxglove's WebSocket protocol (ws-protocol, "foxglove.websocket.v1"), which the
Foxglove SDK serves under the subprotocol name "foxglove.sdk.v1" only: a client offering just the
old name is refused with HTTP 400 (recorded as `legacy_subprotocol_status`).

Connects to the live view of a running `anpid run --live`, records what the server advertises,
subscribes to every channel, decodes the protobuf messages with the schemas from the
advertisement (FileDescriptorSet, base64) and prints one JSON summary on stdout. The Rust test
asserts on it.

Modes:
  watch       read everything until the server closes the connection
  stall       subscribe, stop reading (TCP level) for --stall-seconds, then read until closed
  never-read  subscribe, then never read again; exit after --max-seconds
"""

import argparse
import asyncio
import base64
import json
import socket
import struct
import sys
import time

import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA_OPCODE = 0x01
MESSAGE_DATA_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, timestamp (ns)


def f64_bits(value):
    """The IEEE 754 bits of a double, for a bit-exact comparison on the Rust side."""
    return struct.unpack("<Q", struct.pack("<d", value))[0]


def message_classes(channels):
    """Subscription-ready decoders: channel id -> protobuf class, from the advertised schemas."""
    pools = {}
    classes = {}
    for channel in channels:
        if channel["encoding"] != "protobuf" or channel.get("schemaEncoding") != "protobuf":
            continue
        schema = channel["schema"]
        pool = pools.get(schema)
        if pool is None:
            pool = descriptor_pool.DescriptorPool()
            files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema))
            for file in files.file:
                pool.Add(file)
            pools[schema] = pool
        descriptor = pool.FindMessageTypeByName(channel["schemaName"])
        classes[channel["id"]] = message_factory.GetMessageClass(descriptor)
    return classes


async def legacy_handshake_status(host, port):
    """The HTTP status a client offering only the old subprotocol name gets (101 = accepted)."""
    try:
        ws = await websockets.connect(
            f"ws://{host}:{port}", subprotocols=[LEGACY_SUBPROTOCOL], open_timeout=10
        )
    except websockets.InvalidStatus as refused:
        return refused.response.status_code
    await ws.close()
    return 101


async def connect(host, port, deadline, receive_buffer):
    while True:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if receive_buffer:
            # Before connect, so the advertised TCP window stays small.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
        try:
            sock.connect((host, port))
        except OSError:
            sock.close()
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)
            continue
        sock.setblocking(False)
        return await websockets.connect(
            f"ws://{host}:{port}",
            sock=sock,
            subprotocols=[SUBPROTOCOL],
            ping_interval=None,
            max_size=None,
            open_timeout=10,
        )


async def next_json(ws, op):
    while True:
        frame = await ws.recv()
        if isinstance(frame, str):
            message = json.loads(frame)
            if message.get("op") == op:
                return message


async def run(args):
    started = time.monotonic()
    deadline = started + args.max_seconds
    summary = {
        "mode": args.mode,
        "messages": {},
        "plant_state": [],
        "scene_entity_ids": [],
        "latency_stages": [],
        "command_cycles": [],
        "bad_frames": 0,
        "closed_by_server": False,
    }
    ws = await connect(args.host, args.port, started + args.connect_seconds, args.receive_buffer)
    summary["subprotocol"] = ws.subprotocol
    summary["legacy_subprotocol_status"] = await legacy_handshake_status(args.host, args.port)
    server_info = await next_json(ws, "serverInfo")
    summary["server_name"] = server_info.get("name")
    advertise = await next_json(ws, "advertise")
    channels = advertise["channels"]
    summary["channels"] = [
        {key: channel.get(key) for key in ("topic", "encoding", "schemaName", "schemaEncoding")}
        for channel in channels
    ]
    classes = message_classes(channels)
    topics = {channel["id"]: channel["topic"] for channel in channels}
    # Subscription id = channel id: one subscription per channel. The server takes a subscribe
    # message's channels one by one while the logger goes on publishing, so /plant/state comes
    # last: a state that reaches this client was published once every other channel had its
    # subscription, and the cycle's command, timing and scene went out with it.
    ordered = sorted(topics, key=lambda cid: topics[cid] == "/plant/state")
    await ws.send(
        json.dumps(
            {
                "op": "subscribe",
                "subscriptions": [{"id": cid, "channelId": cid} for cid in ordered],
            }
        )
    )
    if args.mode in ("stall", "never-read"):
        ws.transport.pause_reading()
        stall = args.stall_seconds if args.mode == "stall" else args.max_seconds
        await asyncio.sleep(max(0.0, min(stall, deadline - time.monotonic())))
        if args.mode == "never-read":
            summary["elapsed_s"] = time.monotonic() - started
            return summary
        ws.transport.resume_reading()
        summary["resumed"] = True

    while time.monotonic() < deadline:
        try:
            frame = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
        except websockets.ConnectionClosed:
            summary["closed_by_server"] = True
            break
        except asyncio.TimeoutError:
            break
        if isinstance(frame, str):
            continue
        if len(frame) < MESSAGE_DATA_HEADER.size or frame[0] != MESSAGE_DATA_OPCODE:
            summary["bad_frames"] += 1
            continue
        _, subscription, timestamp = MESSAGE_DATA_HEADER.unpack_from(frame)
        topic = topics.get(subscription)
        decoder = classes.get(subscription)
        if topic is None or decoder is None:
            summary["bad_frames"] += 1
            continue
        message = decoder.FromString(frame[MESSAGE_DATA_HEADER.size :])
        summary["messages"][topic] = summary["messages"].get(topic, 0) + 1
        if topic == "/plant/state":
            summary["plant_state"].append(
                {
                    "cycle": message.cycle,
                    "timestamp": timestamp,
                    "t_bits": f64_bits(message.t),
                    "q_bits": [f64_bits(value) for value in message.q],
                    "dq_bits": [f64_bits(value) for value in message.dq],
                }
            )
        elif topic == "/controller/command":
            summary["command_cycles"].append(message.cycle)
        elif topic == "/arm/scene":
            for entity in message.entities:
                if entity.id not in summary["scene_entity_ids"]:
                    summary["scene_entity_ids"].append(entity.id)
        elif topic == "/latency/summary" and not summary["latency_stages"]:
            summary["latency_stages"] = [stage.name for stage in message.stages]
    summary["elapsed_s"] = time.monotonic() - started
    return summary


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--mode", choices=["watch", "stall", "never-read"], default="watch")
    parser.add_argument("--connect-seconds", type=float, default=30.0)
    parser.add_argument("--stall-seconds", type=float, default=2.0)
    parser.add_argument("--max-seconds", type=float, default=60.0)
    parser.add_argument("--receive-buffer", type=int, default=0, help="SO_RCVBUF in bytes")
    args = parser.parse_args()
    summary = asyncio.run(run(args))
    json.dump(summary, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
