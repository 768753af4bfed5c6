"""Typed values a client returns, copied out of shared memory (plain Python, safe to keep)."""

from __future__ import annotations

from dataclasses import dataclass, field

from . import wire


@dataclass(frozen=True)
class Closure:
    """A loop-closure decision: frame ``query_seq`` revisits the place of frame ``match_seq``
    (``accepted``), or, for a rejected candidate, its best place and why (``status``)."""

    query_seq: int
    #: The matched (or best rejected) place; ``None`` when there was none.
    match_seq: int | None
    #: ``accepted``, ``low_confidence``, ... (``dejavu_protocol::decision``).
    status: str
    status_code: int
    #: ``sequence`` or ``single``: the rule that decided.
    matcher: str
    #: Single-frame Euclidean distance between the two L2-normalised descriptors.
    distance: float
    #: Sequence score (lower is better; 0 is an average place).
    score: float
    #: Confidence in [0, 1] (the sequence matcher's calibrated ``exp(-E)``).
    confidence: float
    #: ``ln E``, the ranking key behind ``confidence`` (lower is more certain; may be inf).
    log_expected_false: float
    velocity: float
    length: int
    z: float
    support_z: float
    #: Stamps (CLOCK_MONOTONIC ns): the two frames' stamps, the query frame's publish and this
    #: message's send.
    query_stamp_ns: int
    match_stamp_ns: int
    frame_sent_ns: int
    sent_ns: int
    layer: str
    #: The map session of the query frame (its id in the map's session table).
    query_session: int = 0
    #: The map session of the matched place; ``None`` when there was none.
    match_session: int | None = None

    @property
    def cross_session(self) -> bool:
        """Whether the matched place is of another map session than the query frame (a place
        seen in an earlier run)."""
        return (
            self.match_seq is not None
            and self.match_session is not None
            and self.match_session != self.query_session
        )

    @property
    def accepted(self) -> bool:
        """Whether this is an accepted loop closure."""
        return self.status_code == wire.DECISION_ACCEPTED

    @property
    def latency_ms(self) -> float:
        """Query frame published -> this decision sent, in milliseconds."""
        return max(0, self.sent_ns - self.frame_sent_ns) / 1e6

    @staticmethod
    def from_wire(c: wire.LoopClosure) -> Closure:
        return Closure(
            query_seq=c.query_seq,
            match_seq=None if c.match_seq == wire.NO_SEQ else c.match_seq,
            status=wire.DECISION_NAMES.get(c.status, "unknown"),
            status_code=c.status,
            matcher=wire.MATCHER_NAMES.get(c.matcher, "unknown"),
            distance=c.distance,
            score=c.score,
            confidence=c.confidence,
            log_expected_false=c.log_expected_false,
            velocity=c.velocity,
            length=c.length,
            z=c.z,
            support_z=c.support_z,
            query_stamp_ns=c.query_stamp_ns,
            match_stamp_ns=c.match_stamp_ns,
            frame_sent_ns=c.frame_sent_ns,
            sent_ns=c.sent_ns,
            layer=c.layer.text(),
            query_session=c.query_session,
            match_session=None if c.match_session == wire.NO_SESSION else c.match_session,
        )


@dataclass(frozen=True)
class Ack:
    """The mapper's acknowledgement of one descriptor (``MapAck``)."""

    seq: int
    map_len: int
    #: The highest seq in the map (``None`` when empty).
    last_seq: int | None
    flags: int
    generation: int

    @property
    def durable(self) -> bool:
        return bool(self.flags & wire.ACK_DURABLE)

    @property
    def duplicate(self) -> bool:
        return bool(self.flags & wire.ACK_DUPLICATE)

    @property
    def not_stored(self) -> bool:
        """Loop-tested but not stored: too close to the last stored place (not a keyframe)."""
        return bool(self.flags & wire.ACK_NOT_STORED)

    @property
    def end_of_stream(self) -> bool:
        return bool(self.flags & wire.FLAG_END_OF_STREAM)

    @property
    def control(self) -> bool:
        """A gap refusal or a reset: nothing was stored by this message."""
        return bool(self.flags & (wire.ACK_GAP | wire.ACK_RESET))

    @staticmethod
    def from_wire(a: wire.MapAck) -> Ack:
        return Ack(
            seq=a.seq,
            map_len=a.map_len,
            last_seq=None if a.last_seq == wire.NO_SEQ else a.last_seq,
            flags=a.flags,
            generation=a.generation,
        )


@dataclass(frozen=True)
class Match:
    """One match of a query: a stored frame and its distance (nearest first)."""

    seq: int
    stamp_ns: int
    distance: float


@dataclass(frozen=True)
class MapStats:
    """Map statistics, sent with every reply."""

    #: Records in the map (including those reloaded from the file).
    frames: int
    #: Loop closures published by this mapper process.
    closures: int
    #: Descriptors refused (wrong dim, NaN, version) by this mapper process.
    rejected: int
    #: Descriptors received by this mapper process.
    received: int
    dim: int
    first_seq: int
    last_seq: int
    frames_per_s: float
    model: str
    layer: str
    duplicates: int
    gaps: int
    skipped: int
    #: Frames loop-tested but not stored (not keyframes) by this mapper process.
    not_stored: int
    #: The map file refuses the mapper's writes (the disk full): it holds the frame it could
    #: not store, takes no more descriptors and tries again every second.
    write_blocked: bool

    @staticmethod
    def from_wire(s: wire.MapStats) -> MapStats:
        return MapStats(
            frames=s.frames,
            closures=s.closures,
            rejected=s.rejected,
            received=s.received,
            dim=s.dim,
            first_seq=s.first_seq,
            last_seq=s.last_seq,
            frames_per_s=s.frames_per_s,
            model=s.model.text(),
            layer=s.layer.text(),
            duplicates=s.duplicates,
            gaps=s.gaps,
            skipped=s.skipped,
            not_stored=s.not_stored,
            write_blocked=bool(s.flags & wire.STATS_WRITE_BLOCKED),
        )


@dataclass(frozen=True)
class StageStat:
    """Latency summary of one pipeline stage, in nanoseconds."""

    #: ``decode``, ``frame_publish``, ..., ``end_to_end``, ``lookahead``
    #: (``dejavu_telemetry::Stage``).
    stage: str
    count: int
    min_ns: int
    p50_ns: int
    p90_ns: int
    p99_ns: int
    max_ns: int
    mean_ns: float

    @staticmethod
    def from_wire(s: wire.StageStat) -> StageStat:
        return StageStat(
            stage=wire.STAGE_NAMES.get(s.stage, f"stage {s.stage}"),
            count=s.count,
            min_ns=s.min_ns,
            p50_ns=s.p50_ns,
            p90_ns=s.p90_ns,
            p99_ns=s.p99_ns,
            max_ns=s.max_ns,
            mean_ns=s.mean_ns,
        )


@dataclass(frozen=True)
class Reply:
    """A mapper's answer: the matches (nearest first; none for ``stats()``), the map
    statistics and, in the answer to ``stats()`` only, the per-stage latency summaries."""

    matches: list[Match] = field(default_factory=list)
    stats: MapStats | None = None
    stages: list[StageStat] = field(default_factory=list)
