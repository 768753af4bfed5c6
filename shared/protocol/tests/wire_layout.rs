//! The wire layout other languages mirror: every message type's iceoryx2 type name, size,
//! alignment and fields (name, offset, size), the protocol's constants, code names and service
//! names, as JSON. The JSON must equal the checked-in
//! `clients/python/dejavu_client/wire_layout.json`, which the Python client's ctypes mirrors are
//! checked against (`clients/python/tests/test_layout.py`, run by
//! `tests/tests/python_client.rs`). With `DEJAVU_WIRE_LAYOUT_OUT=PATH` the JSON is also written
//! to `PATH` (to regenerate the file after a deliberate layout change, together with the mirrors).
//!
//! Each type's field list is a struct pattern without `..`, so a field added on the Rust side
//! without being listed here does not compile.

use std::fmt::Write as _;
use std::mem::{align_of, offset_of, size_of, size_of_val};
use std::path::{Path, PathBuf};

use dejavu_protocol::names::Names;
use dejavu_protocol::*;
use iceoryx2::prelude::ZeroCopySend;

/// One field: name, offset, size.
type Field = (&'static str, usize, usize);

struct TypeLayout {
    name: &'static str,
    type_name: Option<&'static str>,
    size: usize,
    align: usize,
    fields: Vec<Field>,
}

fn type_name<T: ZeroCopySend>() -> &'static str {
    // SAFETY: reads the name the type declares (`#[type_name]`); no memory is touched.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// The layout of a `#[repr(C)]` wire struct; the pattern lists every field (or fails to compile).
macro_rules! layout {
    ($t:ident { $($f:ident),* $(,)? }) => {{
        let v = <$t>::default();
        let $t { $($f: _),* } = v;
        TypeLayout {
            name: stringify!($t),
            type_name: Some(type_name::<$t>()),
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$((stringify!($f), offset_of!($t, $f), size_of_val(&v.$f))),*],
        }
    }};
}

/// `FixedStr<N>` keeps its fields private: its layout (`len: u32` at 0, then `[u8; N]`) is read
/// back from the bytes of a value.
fn fixed_str<const N: usize>(name: &'static str) -> TypeLayout {
    let s = FixedStr::<N>::new("abc").expect("'abc' fits");
    let size = size_of::<FixedStr<N>>();
    // SAFETY: `FixedStr<N>` is repr(C) `{ u32, [u8; N] }`, plain old data; `size` bytes of a
    // live value are read (the assertions below fail if padding ever appeared).
    let bytes =
        unsafe { std::slice::from_raw_parts((&s as *const FixedStr<N>).cast::<u8>(), size) };
    assert_eq!(size, 4 + N, "{name}: FixedStr<{N}> is no longer {{ u32, [u8; {N}] }}");
    assert_eq!(bytes[..4], 3u32.to_ne_bytes(), "{name}: the length is the first u32");
    assert_eq!(&bytes[4..7], b"abc", "{name}: the bytes follow the length");
    TypeLayout {
        name,
        type_name: None,
        size,
        align: align_of::<FixedStr<N>>(),
        fields: vec![("len", 0, 4), ("bytes", 4, N)],
    }
}

fn layouts() -> Vec<TypeLayout> {
    vec![
        fixed_str::<48>("Name"),
        fixed_str::<200>("Text"),
        layout!(FrameHeader {
            version,
            flags,
            seq,
            stamp_ns,
            decode_ns,
            sent_ns,
            prev_publish_ns,
            width,
            height,
            pixel_format,
            source_index,
            prev_seq,
            generation,
            _reserved,
        }),
        layout!(DescriptorHeader {
            version,
            flags,
            seq,
            stamp_ns,
            model,
            layer,
            dim,
            layer_index,
            layer_count,
            decode_ns,
            frame_publish_ns,
            frame_sent_ns,
            extractor_idle_ns,
            frame_received_ns,
            preprocess_ns,
            forward_ns,
            prev_publish_ns,
            sent_ns,
            prev_seq,
            generation,
            _reserved,
        }),
        layout!(LoopClosure {
            version,
            status,
            query_seq,
            match_seq,
            distance,
            score,
            confidence,
            log_expected_false,
            velocity,
            length,
            z,
            support_z,
            matcher,
            query_session,
            query_stamp_ns,
            match_stamp_ns,
            frame_sent_ns,
            sent_ns,
            layer,
            match_session,
        }),
        layout!(MapAck { version, flags, seq, map_len, last_seq, generation, _reserved }),
        layout!(QueryHeader { version, kind, seq, k, dim }),
        layout!(Match { seq, stamp_ns, distance, _pad }),
        layout!(StageStat {
            stage,
            reserved,
            count,
            min_ns,
            p50_ns,
            p90_ns,
            p99_ns,
            max_ns,
            mean_ns
        }),
        layout!(MapStats {
            frames,
            closures,
            rejected,
            received,
            dim,
            flags,
            first_seq,
            last_seq,
            frames_per_s,
            model,
            layer,
            duplicates,
            gaps,
            skipped,
            not_stored,
        }),
        layout!(ResponseHeader { version, status, message, stats, stage_count, _pad, stages }),
    ]
}

fn constants() -> Vec<(&'static str, u64)> {
    vec![
        ("PROTOCOL_VERSION", u64::from(PROTOCOL_VERSION)),
        ("NO_SEQ", NO_SEQ),
        ("NO_SESSION", u64::from(NO_SESSION)),
        ("FLAG_END_OF_STREAM", u64::from(FLAG_END_OF_STREAM)),
        ("ACK_DURABLE", u64::from(ACK_DURABLE)),
        ("ACK_DUPLICATE", u64::from(ACK_DUPLICATE)),
        ("ACK_GAP", u64::from(ACK_GAP)),
        ("ACK_RESET", u64::from(ACK_RESET)),
        ("ACK_NOT_STORED", u64::from(ACK_NOT_STORED)),
        ("MAX_STAGES", MAX_STAGES as u64),
        ("QUERY_BY_SEQ", u64::from(QueryKind::BySeq.code())),
        ("QUERY_BY_DESCRIPTOR", u64::from(QueryKind::ByDescriptor.code())),
        ("QUERY_STATS", u64::from(QueryKind::Stats.code())),
        ("UPDATE_CLOSURE", update_event::CLOSURE as u64),
        ("UPDATE_ACK", update_event::ACK as u64),
        ("UPDATE_RESPONSE", update_event::RESPONSE as u64),
        ("UPDATE_CANDIDATE", update_event::CANDIDATE as u64),
    ]
}

/// Code -> name tables: response status, decision, matcher, telemetry stage.
fn names() -> Vec<(&'static str, Vec<(u32, &'static str)>)> {
    let known = |name: &str| name != "unknown" && name != "unknown status";
    let table = |f: fn(u32) -> &'static str| -> Vec<(u32, &'static str)> {
        (0..64).map(|c| (c, f(c))).filter(|&(_, n)| known(n)).collect()
    };
    let stages = dejavu_telemetry::Stage::ALL.iter().map(|&s| (s as u32, s.name())).collect();
    vec![
        ("status", table(status::name)),
        ("decision", table(decision::name)),
        ("matcher", table(matcher::name)),
        ("stage", stages),
    ]
}

/// Service names below `{prefix}/`.
fn services() -> Vec<(&'static str, String)> {
    let n = Names::new("P");
    let all = [
        ("frames", n.frames()),
        ("frames_ready", n.frames_ready()),
        ("frames_done", n.frames_done()),
        ("descriptors", n.descriptors()),
        ("descriptors_ready", n.descriptors_ready()),
        ("closures", n.closures()),
        ("candidates", n.candidates()),
        ("acks", n.acks()),
        ("map_updates", n.map_updates()),
        ("query", n.query()),
        ("query_ready", n.query_ready()),
    ];
    all.into_iter()
        .map(|(k, v)| {
            let Some(s) = v.strip_prefix("P/") else {
                panic!("{k}: '{v}' is not below the prefix")
            };
            (k, s.to_owned())
        })
        .collect()
}

/// The JSON, written by hand (no JSON crate in this crate's dependencies), stable and sorted
/// as declared.
fn to_json() -> String {
    let mut j = String::from("{\n  \"constants\": {\n");
    let c = constants();
    for (i, (k, v)) in c.iter().enumerate() {
        let comma = if i + 1 < c.len() { "," } else { "" };
        let _ = writeln!(j, "    \"{k}\": {v}{comma}");
    }
    j.push_str("  },\n  \"names\": {\n");
    let n = names();
    for (i, (k, table)) in n.iter().enumerate() {
        let entries: Vec<String> = table.iter().map(|(c, s)| format!("\"{c}\": \"{s}\"")).collect();
        let comma = if i + 1 < n.len() { "," } else { "" };
        let _ = writeln!(j, "    \"{k}\": {{{}}}{comma}", entries.join(", "));
    }
    j.push_str("  },\n  \"services\": {\n");
    let s = services();
    for (i, (k, v)) in s.iter().enumerate() {
        let comma = if i + 1 < s.len() { "," } else { "" };
        let _ = writeln!(j, "    \"{k}\": \"{v}\"{comma}");
    }
    j.push_str("  },\n  \"types\": {\n");
    let t = layouts();
    for (i, l) in t.iter().enumerate() {
        let _ = writeln!(j, "    \"{}\": {{", l.name);
        if let Some(tn) = l.type_name {
            let _ = writeln!(j, "      \"type_name\": \"{tn}\",");
        }
        let _ = writeln!(j, "      \"size\": {},\n      \"align\": {},", l.size, l.align);
        j.push_str("      \"fields\": [\n");
        for (k, (f, off, size)) in l.fields.iter().enumerate() {
            let comma = if k + 1 < l.fields.len() { "," } else { "" };
            let _ = writeln!(
                j,
                "        {{\"name\": \"{f}\", \"offset\": {off}, \"size\": {size}}}{comma}"
            );
        }
        let comma = if i + 1 < t.len() { "," } else { "" };
        let _ = writeln!(j, "      ]\n    }}{comma}");
    }
    j.push_str("  }\n}\n");
    j
}

fn checked_in() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../clients/python/dejavu_client/wire_layout.json")
}

#[test]
fn fields_are_in_declaration_order_and_inside_their_type() {
    for l in layouts() {
        let mut end = 0;
        for &(f, off, size) in &l.fields {
            assert!(
                off >= end,
                "{}.{f} at {off} overlaps the field before (ends at {end})",
                l.name
            );
            end = off + size;
        }
        assert!(end <= l.size, "{}: fields end at {end}, past its size {}", l.name, l.size);
        assert_eq!(
            l.size % l.align,
            0,
            "{}: size {} not a multiple of align {}",
            l.name,
            l.size,
            l.align
        );
    }
}

#[test]
fn the_layout_equals_the_checked_in_json() {
    let json = to_json();
    if let Some(out) = std::env::var_os("DEJAVU_WIRE_LAYOUT_OUT") {
        std::fs::write(&out, &json).unwrap_or_else(|e| {
            panic!("DEJAVU_WIRE_LAYOUT_OUT {}: {e}", Path::new(&out).display())
        });
    }
    let path = checked_in();
    let want = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (the checked-in wire layout)", path.display()));
    if json != want {
        let first = json
            .lines()
            .zip(want.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(json.lines().count().min(want.lines().count()));
        panic!(
            "the wire layout differs from {} at line {}:\n  Rust:       {}\n  checked in: {}\n\
             After a deliberate layout change: bump PROTOCOL_VERSION, regenerate the file with \
             DEJAVU_WIRE_LAYOUT_OUT={} cargo test -p dejavu-protocol --test wire_layout, and \
             update the ctypes mirrors in clients/python/dejavu_client/wire.py.",
            path.display(),
            first + 1,
            json.lines().nth(first).unwrap_or("<end>"),
            want.lines().nth(first).unwrap_or("<end>"),
            path.display()
        );
    }
}
