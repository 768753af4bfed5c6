//! The messages' checks on every bit pattern a writer may leave.

use core::fmt;

use super::*;
use crate::{PROTOCOL_VERSION, ProtocolError};

#[test]
fn fixed_str_round_trip_and_limits() {
    let s = Name::new("pool5").expect("fits");
    assert_eq!(s.as_str(), "pool5");
    assert!(matches!(
        FixedStr::<4>::new("conv3"),
        Err(ProtocolError::TextTooLong { len: 5, max: 4, .. })
    ));
    assert_eq!(FixedStr::<4>::truncated("héllo").as_str(), "hél");
    let bad = Name { len: 1000, ..Name::default() };
    assert_eq!(bad.as_str(), "<invalid>");
}

#[test]
fn frame_validation() {
    let mut h = FrameHeader::new(7);
    h.width = 4;
    h.height = 2;
    h.pixel_format = PixelFormat::Rgb8.code();
    assert_eq!(h.validate(24, 100), Ok(PixelFormat::Rgb8));
    assert!(matches!(h.validate(23, 100), Err(ProtocolError::FrameSize { .. })));
    assert!(matches!(h.validate(24, 10), Err(ProtocolError::FrameSize { .. })));
    h.width = u32::MAX;
    h.height = u32::MAX;
    assert!(matches!(h.validate(24, 100), Err(ProtocolError::FrameSize { .. })));
    h.pixel_format = 9;
    assert_eq!(h.validate(24, 100), Err(ProtocolError::UnknownPixelFormat { seq: 7, code: 9 }));
    h.version = 99;
    assert!(matches!(h.validate(24, 100), Err(ProtocolError::VersionMismatch { got: 99, .. })));
}

#[test]
fn descriptor_validation() {
    let h = DescriptorHeader {
        dim: 3,
        layer: Name::new("pool5").expect("fits"),
        layer_count: 1,
        ..DescriptorHeader::new(1)
    };
    assert_eq!(h.validate(&[0.0, 1.0, 0.0], Some(3)), Ok(()));
    assert!(matches!(h.validate(&[0.0, 1.0], Some(3)), Err(ProtocolError::DescriptorDim { .. })));
    assert!(matches!(
        h.validate(&[0.0, 1.0, 0.0], Some(4)),
        Err(ProtocolError::DescriptorDim { expected: 4, .. })
    ));
    assert!(matches!(
        h.validate(&[0.0, f32::NAN, 0.0], None),
        Err(ProtocolError::NotFinite { index: 1, .. })
    ));
    // a version-1 sender (before extractor_idle_ns) is refused with both versions named
    let old = DescriptorHeader { version: 1, ..h };
    let e = old.validate(&[0.0, 1.0, 0.0], Some(3)).expect_err("old version");
    assert_eq!(
        e,
        ProtocolError::VersionMismatch {
            what: "descriptor",
            seq: 1,
            got: 1,
            expected: PROTOCOL_VERSION
        }
    );
    assert_eq!(
        e.to_string(),
        format!(
            "descriptor seq 1: protocol version 1, this build speaks version {PROTOCOL_VERSION}"
        )
    );
}

#[test]
fn loop_closure_layout() {
    use core::mem::{align_of, offset_of, size_of};
    assert_eq!((size_of::<LoopClosure>(), align_of::<LoopClosure>()), (160, 8));
    let offsets = [
        (offset_of!(LoopClosure, version), 0),
        (offset_of!(LoopClosure, status), 4),
        (offset_of!(LoopClosure, query_seq), 8),
        (offset_of!(LoopClosure, match_seq), 16),
        (offset_of!(LoopClosure, distance), 24),
        (offset_of!(LoopClosure, score), 28),
        (offset_of!(LoopClosure, confidence), 32),
        (offset_of!(LoopClosure, log_expected_false), 40),
        (offset_of!(LoopClosure, velocity), 48),
        (offset_of!(LoopClosure, length), 52),
        (offset_of!(LoopClosure, z), 56),
        (offset_of!(LoopClosure, support_z), 60),
        (offset_of!(LoopClosure, matcher), 64),
        (offset_of!(LoopClosure, query_stamp_ns), 72),
        (offset_of!(LoopClosure, match_stamp_ns), 80),
        (offset_of!(LoopClosure, frame_sent_ns), 88),
        (offset_of!(LoopClosure, sent_ns), 96),
        (offset_of!(LoopClosure, layer), 104),
    ];
    for (i, (got, want)) in offsets.into_iter().enumerate() {
        assert_eq!(got, want, "field {i}");
    }
    assert_eq!(size_of::<Name>(), 52, "the layer name ends at 156, then 4 bytes of padding");
}

#[test]
fn decision_codes_and_names() {
    let names: Vec<&str> = decision::ALL.iter().map(|&c| decision::name(c)).collect();
    assert_eq!(
        names,
        [
            "accepted",
            "low_confidence",
            "no_sequence_support",
            "too_few_candidates",
            "inside_exclusion_window",
            "above_threshold"
        ]
    );
    assert_eq!(decision::name(99), "unknown");
    let c =
        LoopClosure { status: decision::LOW_CONFIDENCE, match_seq: NO_SEQ, ..Default::default() };
    assert!(!c.is_accepted() && c.matched().is_none());
    assert_eq!(c.status_name(), "low_confidence");
    assert_eq!(
        (matcher::name(matcher::SEQUENCE), matcher::name(matcher::SINGLE)),
        ("sequence", "single")
    );
}

#[test]
fn fixed_str_says_why_it_holds_no_text() {
    let long = Name { len: 49, ..Name::default() };
    assert_eq!(long.try_as_str(), Err(TextError::TooLong { len: 49, max: 48 }));
    let mut bytes = [0u8; 48];
    bytes[..3].copy_from_slice(&[b'a', 0xff, b'b']);
    let not_utf8 = Name { len: 3, bytes };
    assert_eq!(not_utf8.try_as_str(), Err(TextError::NotUtf8 { valid_up_to: 1 }));
    assert_eq!(not_utf8.as_str(), "<invalid>");
    assert_eq!(Name { len: 48, bytes: [b'x'; 48] }.try_as_str().map(str::len), Ok(48));
    assert_eq!(Name { len: u32::MAX, ..Name::default() }.as_str(), "<invalid>");
}

fn field_of(e: Result<impl fmt::Debug, ProtocolError>) -> &'static str {
    match e {
        Err(ProtocolError::BadField { field, .. }) => field,
        other => panic!("not a bad field: {other:?}"),
    }
}

fn good_frame() -> FrameHeader {
    FrameHeader {
        width: 2,
        height: 2,
        pixel_format: PixelFormat::Gray8.code(),
        ..FrameHeader::new(5)
    }
}

#[test]
fn frame_flags_and_seqs_are_checked() {
    assert_eq!(good_frame().validate(4, 100), Ok(PixelFormat::Gray8));
    assert_eq!(field_of(FrameHeader { flags: 0x40, ..good_frame() }.validate(4, 100)), "flags");
    assert_eq!(field_of(FrameHeader::end_of_stream(5).validate(0, 100)), "flags");
    assert_eq!(field_of(FrameHeader { prev_seq: 5, ..good_frame() }.validate(4, 100)), "prev_seq");
    assert_eq!(
        FrameHeader { prev_seq: 4, ..good_frame() }.validate(4, 100),
        Ok(PixelFormat::Gray8)
    );
    assert_eq!(field_of(FrameHeader { seq: NO_SEQ, ..good_frame() }.validate(4, 100)), "seq");
    let e = FrameHeader { flags: 0x42, ..good_frame() }.validate(4, 100).expect_err("flags");
    assert_eq!(e.to_string(), "frame seq 5: flags: unknown bits 0x42 (known 0x1)");
    // the end of stream
    let eos = FrameHeader { prev_seq: 3, ..FrameHeader::end_of_stream(4) };
    assert_eq!(eos.validate_end_of_stream(0), Ok(()));
    assert_eq!(field_of(eos.validate_end_of_stream(1)), "payload");
    assert_eq!(field_of(good_frame().validate_end_of_stream(0)), "flags");
    assert_eq!(field_of(FrameHeader { prev_seq: 9, ..eos }.validate_end_of_stream(0)), "prev_seq");
}

fn good_descriptor() -> DescriptorHeader {
    DescriptorHeader {
        dim: 2,
        model: Name::new("squeezenet").expect("fits"),
        layer: Name::new("pool5").expect("fits"),
        layer_index: 1,
        layer_count: 2,
        prev_seq: 0,
        ..DescriptorHeader::new(1)
    }
}

#[test]
fn descriptor_indices_names_and_flags_are_checked() {
    let d = [0.5f32, 0.5];
    assert_eq!(good_descriptor().validate(&d, Some(2)), Ok(()));
    let bad = |h: DescriptorHeader| field_of(h.validate(&d, Some(2)));
    assert_eq!(bad(DescriptorHeader { layer_index: 2, ..good_descriptor() }), "layer_index");
    assert_eq!(
        bad(DescriptorHeader { layer_count: 0, layer_index: 0, ..good_descriptor() }),
        "layer_index"
    );
    assert_eq!(bad(DescriptorHeader { flags: 2, ..good_descriptor() }), "flags");
    assert_eq!(bad(DescriptorHeader { flags: FLAG_END_OF_STREAM, ..good_descriptor() }), "flags");
    assert_eq!(bad(DescriptorHeader { prev_seq: 1, ..good_descriptor() }), "prev_seq");
    let mut model = good_descriptor();
    model.model = Name { len: 100, ..Name::default() };
    assert_eq!(bad(model), "model");
    let mut layer = good_descriptor();
    layer.layer = Name { len: 1, bytes: [0x80; 48] };
    let e = layer.validate(&d, Some(2)).expect_err("not UTF-8");
    assert_eq!(e.to_string(), "descriptor seq 1: layer: not UTF-8 (valid up to byte 0)");
    // a wrong size is refused as such before the names and indices
    let both = DescriptorHeader { layer_index: 9, ..good_descriptor() };
    assert!(matches!(both.validate(&[0.5], Some(2)), Err(ProtocolError::DescriptorDim { .. })));
}

#[test]
fn acks_closures_queries_and_responses_are_checked() {
    let ack = MapAck {
        version: PROTOCOL_VERSION,
        flags: ACK_DURABLE | ACK_DUPLICATE,
        ..Default::default()
    };
    assert_eq!(ack.validate(), Ok(()));
    assert_eq!(field_of(MapAck { flags: 64, ..ack }.validate()), "flags");
    assert_eq!(field_of(MapAck { flags: ACK_GAP | ACK_RESET, ..ack }.validate()), "flags");
    assert!(matches!(
        MapAck { version: 3, ..ack }.validate(),
        Err(ProtocolError::VersionMismatch { .. })
    ));

    let c =
        LoopClosure { version: PROTOCOL_VERSION, matcher: matcher::SINGLE, ..Default::default() };
    assert_eq!(c.validate(), Ok(()));
    assert_eq!(field_of(LoopClosure { status: 6, ..c }.validate()), "status");
    assert_eq!(field_of(LoopClosure { matcher: 0, ..c }.validate()), "matcher");
    assert_eq!(
        field_of(LoopClosure { layer: Name { len: 60, ..Name::default() }, ..c }.validate()),
        "layer"
    );

    let q = QueryHeader::new(QueryKind::ByDescriptor, 0, 5, 3);
    assert_eq!(q.validate(3, 64), Ok(QueryKind::ByDescriptor));
    assert_eq!(field_of(q.validate(4, 64)), "dim");
    assert_eq!(field_of(QueryHeader { k: 0, ..q }.validate(3, 64)), "k");
    assert_eq!(field_of(QueryHeader { k: u32::MAX, ..q }.validate(3, 64)), "k");
    assert_eq!(field_of(QueryHeader { kind: 0, ..q }.validate(3, 64)), "kind");
    let stats = QueryHeader::new(QueryKind::Stats, 0, 0, 0);
    assert_eq!(stats.validate(0, 64), Ok(QueryKind::Stats));
    assert_eq!(QueryHeader::new(QueryKind::BySeq, 7, 64, 0).validate(0, 64), Ok(QueryKind::BySeq));

    let mut r = ResponseHeader::ok();
    r.stage_count = 1;
    r.stages[0].stage = dejavu_telemetry::Stage::Decode as u32;
    assert_eq!(r.validate(), Ok(()));
    assert_eq!(r.try_stages().map(<[StageStat]>::len), Ok(1));
    let over = ResponseHeader { stage_count: MAX_STAGES as u32 + 1, ..r };
    assert_eq!(field_of(over.try_stages()), "stage_count");
    assert_eq!(over.stages().len(), MAX_STAGES, "the safe accessor reads the whole array");
    assert_eq!(field_of(over.validate()), "stage_count");
    let mut unknown = r;
    unknown.stages[0].stage = 999;
    assert_eq!(field_of(unknown.validate()), "stages");
    assert_eq!(field_of(ResponseHeader { status: 77, ..r }.validate()), "status");
    let mut msg = r;
    msg.message = Text { len: 201, ..Text::default() };
    assert_eq!(field_of(msg.validate()), "message");
    let mut model = r;
    model.stats.model = Name { len: 1, bytes: [0xc3; 48] };
    assert_eq!(field_of(model.validate()), "stats.model");
}
