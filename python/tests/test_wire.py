"""The Python codec against the Rust one: every payload of tests/golden/wire.json (the
bytes the Rust encoder gives, checked by tests/tests/golden.rs) must decode to the same
contents as the Rust test built them with, and encode back to the same bytes.

Run: python3 python/tests/test_wire.py (no dependencies); tests/tests/python_client.rs
runs it in the test suite.
"""

import json
import os
import random
import sys
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from clustercomm import wire  # noqa: E402
from clustercomm.keys import Keys  # noqa: E402

GOLDEN = os.path.join(HERE, "..", "..", "tests", "golden", "wire.json")

OBS = {
    "step": 41,
    "phase": "Train",
    "obs": [0, 1, 0, 0, 1, 0, 0, 1, 1, 0, 0, 0],
    "rewards": [-0.03125, 0.96875, 0.0],
    "dones": [False, True, True],
    "truncated": [False, False, True],
    "final_obs": [0, 0, 1, 0],
    "dense": [],
    "final_dense": [],
    "successes": [False, True, False],
    "missed": True,
}

# The contents tests/tests/golden.rs encodes, by name: (kind, payload).
EXPECTED = {
    "obs": ("obs", OBS),
    "obs_eval": ("obs", dict(OBS, phase="Eval", missed=False)),
    "obs_dense": (
        "obs",
        dict(
            OBS,
            obs=[],
            final_obs=[],
            dense=[0.5, -1.25, 3.0, 0.0, 0.125, -0.0625],
            final_dense=[2.5, -4.0],
        ),
    ),
    "act": ("act", {"step": 41, "actions": [0, 4, 2]}),
    "msg_k8": ("msg", {"step": 41, "indices": [7, 0, 3, 5, 1]}),
    "msg_k16_silence": ("msg", {"step": 9, "indices": [15, wire.SILENCE, 2]}),
    "latent": ("latent", {"step": 41, "dim": 2, "values": [0.5, -1.25, 3.0, 0.0]}),
    "centroids": ("centroids", {"k": 2, "dim": 2, "centres": [1.0, 2.0, -0.5, 0.25]}),
    "status": ("status", {"agent": 1, "state": "Updating", "step": 128}),
    "episodes": (
        "episodes",
        {
            "step": 64,
            "phase": "Eval",
            "episodes": [{"copy": 3, "returns": [0.75, -0.5], "success": True, "steps": 12}],
        },
    ),
    "run_info": (
        "run_info",
        {
            "env": "closedrooms",
            "agents": 2,
            "copies": 16,
            "obs_kind": "Cells",
            "spaces": [{"obs_dim": 825, "actions": 5, "noop_action": 0}] * 2,
            "max_steps": 32,
            "train_steps": 50_000,
            "comm": "cluster-spherical",
            "k": 8,
        },
    ),
    "run_info_dense": (
        "run_info",
        {
            "env": "pettingzoo:mpe2:simple_speaker_listener_v4",
            "agents": 2,
            "copies": 4,
            "obs_kind": "Dense",
            "spaces": [
                {"obs_dim": 3, "actions": 3, "noop_action": 0},
                {"obs_dim": 11, "actions": 5, "noop_action": 0},
            ],
            "max_steps": 25,
            "train_steps": 1_000_000,
            "comm": "cluster",
            "k": 4,
        },
    ),
    "control": ("control", {"Shutdown": {"reason": "done"}}),
}


class WireAgainstRust(unittest.TestCase):
    def setUp(self):
        with open(GOLDEN) as f:
            self.golden = json.load(f)

    def test_every_recorded_payload_is_covered(self):
        self.assertEqual(sorted(self.golden), sorted(EXPECTED))

    def test_rust_bytes_decode_to_the_contents_and_encode_back_byte_for_byte(self):
        for name, (kind, payload) in EXPECTED.items():
            with self.subTest(name):
                data = bytes.fromhex(self.golden[name])
                got_kind, got = wire.decode(data)
                self.assertEqual(got_kind, kind)
                self.assertEqual(got, payload)
                self.assertEqual(wire.encode(kind, payload).hex(), self.golden[name])

    def test_bad_bytes_are_refused(self):
        good = bytes.fromhex(self.golden["act"])
        for bad, why in [
            (good[:3], "too short"),
            (b"XX" + good[2:], "magic"),
            (good[:2] + bytes([9]) + good[3:], "version"),
            (good[:3] + bytes([99]) + good[4:], "kind"),
            (good + b"\x00", "trailing"),
            (good[:-1], "truncated"),
        ]:
            with self.subTest(why):
                with self.assertRaises(wire.WireError):
                    wire.decode(bad)
        with self.assertRaises(wire.WireError):
            wire.decode(good, expect="obs")


class Packing(unittest.TestCase):
    def test_indices_round_trip_at_every_width(self):
        rng = random.Random(7)
        for top in [0, 1, 2, 3, 7, 8, 15, 16, 100, 254]:
            for count in [0, 1, 2, 3, 7, 8, 9, 33]:
                for silence in [False, True]:
                    xs = [rng.randint(0, top) for _ in range(count)]
                    if silence and count:
                        xs[rng.randrange(count)] = wire.SILENCE
                    msg = {"step": 3, "indices": xs}
                    self.assertEqual(wire.decode(wire.encode("msg", msg)), ("msg", msg))

    def test_k8_costs_three_bits_per_copy(self):
        code, data = wire.pack_indices([7] * 16)
        self.assertEqual((code, len(data)), (3, 6))

    def test_nonzero_padding_is_refused(self):
        with self.assertRaises(wire.WireError):
            wire.unpack_indices(3, 2, bytes([0xFF]))

    def test_varints_at_every_boundary(self):
        for v in [0, 250, 251, 65535, 65536, 2**32 - 1, 2**32, 2**64 - 1]:
            act = {"step": v, "actions": [1]}
            self.assertEqual(wire.decode(wire.encode("act", act))[1], act)


class KeyExpressions(unittest.TestCase):
    def test_keys_of_a_run(self):
        k = Keys("r1")
        self.assertEqual(k.obs(2), "cc/r1/obs/2")
        self.assertEqual(k.all("msg"), "cc/r1/msg/*")
        self.assertEqual(k.alive_agent(0), "cc/r1/alive/agent/0")
        for bad in ["", "a/b", "a b", "x" * 65, "a\n"]:
            with self.assertRaises(ValueError):
                Keys(bad)


if __name__ == "__main__":
    unittest.main()
