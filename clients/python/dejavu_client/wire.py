"""ctypes mirrors of dejavu's wire types (``shared/protocol/src/messages/``).

Every structure here has the size, alignment and field offsets of its ``#[repr(C)]`` Rust
twin and the iceoryx2 type name the Rust side gives it (``#[type_name("dejavu::...")]``), so
iceoryx2 accepts a Python port on a service the Rust processes created. ``wire_layout.json``
(next to this file) is what the Rust test ``shared/protocol/tests/wire_layout.rs`` measures;
``tests/test_layout.py`` checks these mirrors against it, and :func:`check_layout` does the
same at import time.
"""

from __future__ import annotations

import ctypes
import json
from pathlib import Path

#: Version of the message layouts (``dejavu_protocol::PROTOCOL_VERSION``).
PROTOCOL_VERSION = 8
#: "No seq" (``dejavu_protocol::NO_SEQ``).
NO_SEQ = 2**64 - 1
#: "No session" (``dejavu_protocol::NO_SESSION``): a closure's ``match_session`` with no place.
NO_SESSION = 2**32 - 1
#: Flag bit: the last message of a finite stream.
FLAG_END_OF_STREAM = 1
#: Ack flag bits (``dejavu_protocol::ACK_*``).
ACK_DURABLE = 2
ACK_DUPLICATE = 4
ACK_GAP = 8
ACK_RESET = 16
ACK_NOT_STORED = 32
#: ``MapStats.flags`` bit: the map file refuses the mapper's writes (``dejavu_protocol::STATS_WRITE_BLOCKED``).
STATS_WRITE_BLOCKED = 1
#: Maximum number of stage summaries a stats response carries.
MAX_STAGES = 16

#: ``QueryKind::code``.
QUERY_BY_SEQ = 1
QUERY_BY_DESCRIPTOR = 2
QUERY_STATS = 3

#: Response status codes (``dejavu_protocol::status``) and their names.
STATUS_OK = 0
STATUS_NAMES = {
    0: "ok",
    1: "bad request",
    2: "unknown seq",
    3: "wrong dim",
    4: "not finite",
    5: "protocol version",
    6: "internal error",
}

#: ``LoopClosure::status`` codes (``dejavu_protocol::decision``) and their names.
DECISION_ACCEPTED = 0
DECISION_NAMES = {
    0: "accepted",
    1: "low_confidence",
    2: "no_sequence_support",
    3: "too_few_candidates",
    4: "inside_exclusion_window",
    5: "above_threshold",
}

#: ``LoopClosure::matcher`` codes (``dejavu_protocol::matcher``).
MATCHER_NAMES = {1: "sequence", 2: "single"}

#: ``dejavu_telemetry::Stage`` values and their machine names.
STAGE_NAMES = {
    0: "decode",
    1: "frame_publish",
    2: "queue_wait",
    3: "transport",
    4: "preprocess",
    5: "forward",
    6: "descriptor_publish",
    7: "index_insert",
    8: "search",
    9: "end_to_end",
    10: "lookahead",
}

#: Event ids on ``{prefix}/map/updates`` (``dejavu_protocol::update_event``).
UPDATE_CLOSURE = 1
UPDATE_ACK = 2
UPDATE_RESPONSE = 3
UPDATE_CANDIDATE = 4

#: Service names below ``{prefix}/`` (``dejavu_protocol::names::Names``).
SERVICES = {
    "frames": "frames",
    "frames_ready": "frames/ready",
    "frames_done": "frames/done",
    "descriptors": "descriptors",
    "descriptors_ready": "descriptors/ready",
    "closures": "closures",
    "candidates": "candidates",
    "acks": "acks",
    "map_updates": "map/updates",
    "query": "map/query",
    "query_ready": "map/query/ready",
}

u8, u16, u32, u64 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_uint64
f32, f64 = ctypes.c_float, ctypes.c_double


def _fixed_str(n: int) -> type[ctypes.Structure]:
    class FixedStr(ctypes.Structure):
        _fields_ = [("len", u32), ("bytes", u8 * n)]

        def text(self) -> str:
            """The text; invalid contents (a corrupt writer) read as ``"<invalid>"``."""
            if self.len > n:
                return "<invalid>"
            try:
                return bytes(self.bytes[: self.len]).decode("utf-8")
            except UnicodeDecodeError:
                return "<invalid>"

    FixedStr.__name__ = FixedStr.__qualname__ = f"FixedStr{n}"
    return FixedStr


#: ``FixedStr<48>``: short names (model, layer).
Name = _fixed_str(48)
#: ``FixedStr<200>``: error texts in responses.
Text = _fixed_str(200)


class _Wire(ctypes.Structure):
    """A wire type: its iceoryx2 type name is ``dejavu::<class name>``."""

    @classmethod
    def type_name(cls) -> str:
        return f"dejavu::{cls.__name__}"


class FrameHeader(_Wire):
    _fields_ = [
        ("version", u32),
        ("flags", u32),
        ("seq", u64),
        ("stamp_ns", u64),
        ("decode_ns", u64),
        ("sent_ns", u64),
        ("prev_publish_ns", u64),
        ("width", u32),
        ("height", u32),
        ("pixel_format", u32),
        ("source_index", u32),
        ("prev_seq", u64),
        ("generation", u32),
        ("_reserved", u32),
    ]


class DescriptorHeader(_Wire):
    _fields_ = [
        ("version", u32),
        ("flags", u32),
        ("seq", u64),
        ("stamp_ns", u64),
        ("model", Name),
        ("layer", Name),
        ("dim", u32),
        ("layer_index", u16),
        ("layer_count", u16),
        ("decode_ns", u64),
        ("frame_publish_ns", u64),
        ("frame_sent_ns", u64),
        ("extractor_idle_ns", u64),
        ("frame_received_ns", u64),
        ("preprocess_ns", u64),
        ("forward_ns", u64),
        ("prev_publish_ns", u64),
        ("sent_ns", u64),
        ("prev_seq", u64),
        ("generation", u32),
        ("_reserved", u32),
    ]


class LoopClosure(_Wire):
    _fields_ = [
        ("version", u32),
        ("status", u32),
        ("query_seq", u64),
        ("match_seq", u64),
        ("distance", f32),
        ("score", f32),
        ("confidence", f64),
        ("log_expected_false", f64),
        ("velocity", f32),
        ("length", u32),
        ("z", f32),
        ("support_z", f32),
        ("matcher", u32),
        ("query_session", u32),
        ("query_stamp_ns", u64),
        ("match_stamp_ns", u64),
        ("frame_sent_ns", u64),
        ("sent_ns", u64),
        ("layer", Name),
        ("match_session", u32),
    ]


class MapAck(_Wire):
    _fields_ = [
        ("version", u32),
        ("flags", u32),
        ("seq", u64),
        ("map_len", u64),
        ("last_seq", u64),
        ("generation", u32),
        ("_reserved", u32),
    ]


class QueryHeader(_Wire):
    _fields_ = [
        ("version", u32),
        ("kind", u32),
        ("seq", u64),
        ("k", u32),
        ("dim", u32),
    ]


class Match(_Wire):
    _fields_ = [
        ("seq", u64),
        ("stamp_ns", u64),
        ("distance", f32),
        ("_pad", u32),
    ]


class StageStat(_Wire):
    _fields_ = [
        ("stage", u32),
        ("reserved", u32),
        ("count", u64),
        ("min_ns", u64),
        ("p50_ns", u64),
        ("p90_ns", u64),
        ("p99_ns", u64),
        ("max_ns", u64),
        ("mean_ns", f64),
    ]


class MapStats(_Wire):
    _fields_ = [
        ("frames", u64),
        ("closures", u64),
        ("rejected", u64),
        ("received", u64),
        ("dim", u32),
        ("flags", u32),
        ("first_seq", u64),
        ("last_seq", u64),
        ("frames_per_s", f64),
        ("model", Name),
        ("layer", Name),
        ("duplicates", u64),
        ("gaps", u64),
        ("skipped", u64),
        ("not_stored", u64),
    ]


class ResponseHeader(_Wire):
    _fields_ = [
        ("version", u32),
        ("status", u32),
        ("message", Text),
        ("stats", MapStats),
        ("stage_count", u32),
        ("_pad", u32),
        ("stages", StageStat * MAX_STAGES),
    ]


#: Every mirrored type by its Rust name (the keys of ``wire_layout.json``'s ``types``).
TYPES: dict[str, type[ctypes.Structure]] = {
    "Name": Name,
    "Text": Text,
    "FrameHeader": FrameHeader,
    "DescriptorHeader": DescriptorHeader,
    "LoopClosure": LoopClosure,
    "MapAck": MapAck,
    "QueryHeader": QueryHeader,
    "Match": Match,
    "StageStat": StageStat,
    "MapStats": MapStats,
    "ResponseHeader": ResponseHeader,
}

#: The layout the Rust test measured (``shared/protocol/tests/wire_layout.rs``).
LAYOUT_FILE = Path(__file__).with_name("wire_layout.json")


def layout_of(t: type[ctypes.Structure]) -> dict:
    """Size, alignment and fields (name, offset, size) of a mirror, as in ``wire_layout.json``."""
    fields = []
    for name, _ in t._fields_:
        d = getattr(t, name)
        fields.append({"name": name, "offset": d.offset, "size": d.size})
    return {"size": ctypes.sizeof(t), "align": ctypes.alignment(t), "fields": fields}


def _constants() -> dict:
    return {
        "PROTOCOL_VERSION": PROTOCOL_VERSION,
        "NO_SEQ": NO_SEQ,
        "NO_SESSION": NO_SESSION,
        "FLAG_END_OF_STREAM": FLAG_END_OF_STREAM,
        "ACK_DURABLE": ACK_DURABLE,
        "ACK_DUPLICATE": ACK_DUPLICATE,
        "ACK_GAP": ACK_GAP,
        "ACK_RESET": ACK_RESET,
        "ACK_NOT_STORED": ACK_NOT_STORED,
        "MAX_STAGES": MAX_STAGES,
        "QUERY_BY_SEQ": QUERY_BY_SEQ,
        "QUERY_BY_DESCRIPTOR": QUERY_BY_DESCRIPTOR,
        "QUERY_STATS": QUERY_STATS,
        "UPDATE_CLOSURE": UPDATE_CLOSURE,
        "UPDATE_ACK": UPDATE_ACK,
        "UPDATE_RESPONSE": UPDATE_RESPONSE,
        "UPDATE_CANDIDATE": UPDATE_CANDIDATE,
    }


def layout_mismatches(expected: dict) -> list[str]:
    """What differs between these mirrors and ``expected`` (the parsed ``wire_layout.json``)."""
    problems = []

    def same(what: str, got, want) -> None:
        if got != want:
            problems.append(f"{what}: Python has {got!r}, Rust has {want!r}")

    types = expected.get("types", {})
    same("wire types", sorted(TYPES), sorted(types))
    for name, t in TYPES.items():
        want = types.get(name)
        if want is None:
            continue
        got = layout_of(t)
        same(f"{name} size", got["size"], want["size"])
        same(f"{name} align", got["align"], want["align"])
        same(f"{name} fields", got["fields"], want["fields"])
        if "type_name" in want:
            same(f"{name} type name", t.type_name(), want["type_name"])
    for key, value in _constants().items():
        same(f"constant {key}", value, expected.get("constants", {}).get(key))
    for key, table in [
        ("status", STATUS_NAMES),
        ("decision", DECISION_NAMES),
        ("matcher", MATCHER_NAMES),
        ("stage", STAGE_NAMES),
    ]:
        want = {int(k): v for k, v in expected.get("names", {}).get(key, {}).items()}
        same(f"{key} names", table, want)
    same("services", SERVICES, expected.get("services"))
    return problems


def check_layout(path: Path = LAYOUT_FILE) -> None:
    """Raises ``RuntimeError`` naming every difference between the mirrors and ``path``."""
    with open(path, encoding="utf-8") as f:
        expected = json.load(f)
    problems = layout_mismatches(expected)
    if problems:
        raise RuntimeError(
            f"dejavu_client's ctypes mirrors differ from {path}: " + "; ".join(problems)
        )
