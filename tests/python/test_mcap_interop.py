"""An `anpid sim --mcap` log read by the stock Python MCAP readers.

Checks that the file validates (CRCs on), that every cycle appears exactly once on each
per-cycle channel, that the decoded values agree with what `anpid sim --json` reported, and
that the metadata and attachments are there.

    python3 -m venv venv && venv/bin/pip install -r tests/python/requirements.txt
    ANPID_BIN=target/debug/anpid venv/bin/python tests/python/test_mcap_interop.py
"""

import json
import math
import os
import subprocess
import tempfile
import unittest

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ANPID_BIN = os.environ.get("ANPID_BIN", "target/debug/anpid")
PER_CYCLE_TOPICS = ["/plant/state", "/controller/command", "/cycle/timing"]
STAGES = ["wake_late", "period", "state_transfer", "compute", "torque_transfer", "round_trip"]
OVERRIDES = [
    "run.duration_s=3",
    "metrics.window_start_s=1",
    "metrics.window_end_s=2",
    "loop.fallback=\"hold\"",
]


class McapInterop(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.path = os.path.join(cls.tmp.name, "run.mcap")
        args = [ANPID_BIN, "sim", "--json", "--mcap", cls.path]
        for override in OVERRIDES:
            args += ["--set", override]
        done = subprocess.run(args, capture_output=True, text=True, check=True)
        cls.sim = json.loads(done.stdout)
        cls.messages = {topic: [] for topic in PER_CYCLE_TOPICS + ["/arm/scene"]}
        with open(cls.path, "rb") as f:
            # A fresh factory per file: it caches decoders by schema id.
            reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
            cls.summary = reader.get_summary()
            cls.counted = 0
            for _schema, channel, message, decoded in reader.iter_decoded_messages():
                cls.counted += 1
                cls.messages.setdefault(channel.topic, []).append((message, decoded))
            cls.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            cls.attachments = {a.name: a for a in reader.iter_attachments()}

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_the_statistics_count_every_message(self):
        self.assertEqual(self.summary.statistics.message_count, self.counted)

    def test_every_cycle_appears_exactly_once_per_channel(self):
        samples = self.sim["samples"]
        for topic in PER_CYCLE_TOPICS:
            cycles = sorted(decoded.cycle for _, decoded in self.messages[topic])
            self.assertEqual(cycles, list(range(samples)), topic)

    def test_log_time_is_the_simulated_time(self):
        for message, decoded in self.messages["/plant/state"]:
            self.assertEqual(message.log_time, decoded.cycle * 1_000_000)
            self.assertEqual(decoded.t, decoded.cycle * 1e-3)

    def test_tracking_metrics_recomputed_from_the_logged_errors(self):
        window = self.sim["window"]
        first, last = window["first_sample"], window["last_sample"]
        errors = [
            list(decoded.e)
            for _, decoded in sorted(self.messages["/controller/command"], key=lambda m: m[1].cycle)
            if first <= decoded.cycle <= last
        ]
        self.assertEqual(len(errors), window["samples"])
        for axis, name in enumerate(["x", "y"]):
            values = [e[axis] for e in errors]
            ma = max(abs(v) for v in values)
            rms = math.sqrt(sum(v * v for v in values) / len(values))
            self.assertTrue(math.isclose(ma, self.sim[name]["ma"], rel_tol=1e-12), name)
            self.assertTrue(math.isclose(rms, self.sim[name]["rms"], rel_tol=1e-12), name)

    def test_applied_torque_is_tau_plus_noise(self):
        for _, state in self.messages["/plant/state"]:
            for axis in range(2):
                self.assertEqual(state.applied_torque[axis], state.tau[axis] + state.noise[axis])

    def test_every_verdict_is_on_time_with_one_switch_at_the_tick(self):
        for _, timing in self.messages["/cycle/timing"]:
            self.assertEqual(timing.verdict, 0)  # ON_TIME
            self.assertEqual(len(timing.switches), 1)
            self.assertEqual(timing.switches[0].offset_ns, 0)
            self.assertEqual(timing.switches[0].command_cycle, timing.cycle)

    def test_every_command_of_an_in_process_run_was_used(self):
        self.assertTrue(all(decoded.used for _, decoded in self.messages["/controller/command"]))

    def test_the_arm_scene_is_decimated_to_50_hz(self):
        scenes = self.messages["/arm/scene"]
        self.assertEqual(len(scenes), (self.sim["samples"] - 1) // 20 + 1)
        entity = scenes[0][1].entities[0]
        self.assertEqual(entity.id, "arm")
        self.assertEqual(len(entity.lines[0].points), 3)

    def test_metadata_and_attachments(self):
        for name in ["config", "build", "machine", "rt", "summary"]:
            self.assertIn(name, self.metadata)
        self.assertIn("[run]", self.metadata["config"]["toml"])
        self.assertEqual(int(self.metadata["summary"]["cycles_logged"]), self.sim["samples"])
        for stage in STAGES:
            for ext in ["hlog", "hgrm"]:
                self.assertIn(f"latency/{stage}.{ext}", self.attachments)


if __name__ == "__main__":
    unittest.main()
