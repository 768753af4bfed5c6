"""The ctypes mirrors against the layout the Rust side measures.

``dejavu_client/wire_layout.json`` is what ``shared/protocol/tests/wire_layout.rs`` emits
(and checks against the Rust types); this test checks every mirror in ``dejavu_client.wire``
against it: size, alignment, each field's name, offset and size, the iceoryx2 type names,
the protocol constants, code names and service names. Run from anywhere:

    python3 clients/python/tests/test_layout.py
"""

import json
import sys
import unittest
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dejavu_client import wire  # noqa: E402


class Layout(unittest.TestCase):
    def setUp(self) -> None:
        with open(wire.LAYOUT_FILE, encoding="utf-8") as f:
            self.expected = json.load(f)

    def test_every_type_is_mirrored(self) -> None:
        self.assertEqual(sorted(wire.TYPES), sorted(self.expected["types"]))

    def test_sizes_alignments_and_offsets(self) -> None:
        for name, t in wire.TYPES.items():
            with self.subTest(type=name):
                want = self.expected["types"][name]
                got = wire.layout_of(t)
                self.assertEqual(got["size"], want["size"], f"{name} size")
                self.assertEqual(got["align"], want["align"], f"{name} align")
                self.assertEqual(
                    [f["name"] for f in got["fields"]],
                    [f["name"] for f in want["fields"]],
                    f"{name} fields",
                )
                for g, w in zip(got["fields"], want["fields"]):
                    self.assertEqual(g, w, f"{name}.{w['name']}")

    def test_iceoryx2_type_names(self) -> None:
        for name, t in wire.TYPES.items():
            want = self.expected["types"][name].get("type_name")
            if want is not None:
                self.assertEqual(t.type_name(), want, name)

    def test_constants_names_and_services(self) -> None:
        self.assertEqual(wire.layout_mismatches(self.expected), [])

    def test_a_changed_mirror_is_caught(self) -> None:
        class LoopClosure(wire._Wire):
            _fields_ = [(n, t) for n, t in wire.LoopClosure._fields_ if n != "query_session"]

        saved = wire.TYPES["LoopClosure"]
        wire.TYPES["LoopClosure"] = LoopClosure
        try:
            problems = wire.layout_mismatches(self.expected)
        finally:
            wire.TYPES["LoopClosure"] = saved
        self.assertTrue(any("LoopClosure fields" in p for p in problems), problems)

    def test_fixed_str_reads_valid_and_invalid_text(self) -> None:
        n = wire.Name()
        n.len = 5
        n.bytes[:5] = list(b"pool5")
        self.assertEqual(n.text(), "pool5")
        n.len = 1000
        self.assertEqual(n.text(), "<invalid>")
        n.len = 1
        n.bytes[0] = 0xFF
        self.assertEqual(n.text(), "<invalid>")


if __name__ == "__main__":
    unittest.main(verbosity=2)
