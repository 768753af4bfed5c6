//! Map file tests: round trip, recovery rules, header validation, flush policies.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::Path;

mod common;

use common::{desc, spec};
use dejavu_index::{
    DurableMap, FlushPolicy, InsertError, Link, MapError, MapFile, MapFileError, UNNAMED_SESSION,
    record_len,
};

/// Creates a map file with `n` records (seqs 0..n) and closes it.
fn write_map(path: &Path, dim: usize, n: u64, policy: FlushPolicy) {
    let (mut m, report) = DurableMap::open(path, &spec(dim), policy).expect("open");
    assert!(report.created);
    for s in 0..n {
        m.insert(s, 1000 + s, &desc(s, dim)).expect("insert");
    }
}

fn header_len(path: &Path, dim: usize, n: u64) -> u64 {
    std::fs::metadata(path).expect("stat").len() - n * record_len(dim) as u64
}

#[test]
fn round_trip_every_policy() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (i, policy) in ["every_record", "every_n:3", "interval:5ms", "never"].iter().enumerate() {
        let policy: FlushPolicy = policy.parse().expect("policy");
        let path = dir.path().join(format!("map{i}.djv"));
        write_map(&path, 7, 10, policy);
        let (reopened, report) = DurableMap::open(&path, &spec(7), policy).expect("reopen");
        let map = reopened.map();
        assert!(!report.created);
        assert_eq!(report.records, 10);
        assert_eq!(report.torn_tail, None);
        assert_eq!(map.len(), 10);
        for (s, rec) in map.records().enumerate() {
            assert_eq!(rec.seq, s as u64);
            assert_eq!(rec.timestamp_ns, 1000 + s as u64);
            assert_eq!(rec.descriptor, desc(s as u64, 7).as_slice());
        }
        drop(reopened);
        let (ro, ro_report) = MapFile::load(&path).expect("load");
        assert_eq!(ro.len(), 10);
        assert_eq!(ro_report.created_unix_ns, report.created_unix_ns);
        assert_eq!(ro.spec(), &spec(7));
    }
}

#[test]
fn appending_after_reopen_continues_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    write_map(&path, 4, 3, FlushPolicy::EveryRecord);
    let (mut m, _) = DurableMap::open(&path, &spec(4), FlushPolicy::EveryRecord).expect("reopen");
    assert!(matches!(
        m.insert(2, 0, &desc(2, 4)),
        Err(InsertError::Rejected(MapError::DuplicateSeq { seq: 2, .. }))
    ));
    m.insert(3, 1003, &desc(3, 4)).expect("insert");
    drop(m);
    let (map, _) = MapFile::load(&path).expect("load");
    assert_eq!(map.records().map(|r| r.seq).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
}

#[test]
fn torn_tail_is_reported_saved_and_cut() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let dim = 5;
    write_map(&path, dim, 4, FlushPolicy::EveryRecord);
    let full = std::fs::metadata(&path).expect("stat").len();
    // A crash in the middle of writing record 4: only part of it reached the file.
    let partial = &[0xAB; 13];
    OpenOptions::new().append(true).open(&path).expect("open").write_all(partial).expect("write");
    let before = std::fs::read(&path).expect("read");

    // Read-only load reports the tail and leaves the file alone.
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!(map.len(), 4);
    let tail = report.torn_tail.clone().expect("torn tail");
    assert_eq!((tail.offset, tail.bytes, tail.saved_to.clone()), (full, 13, None));
    assert_eq!(std::fs::read(&path).expect("read"), before);

    // Opening for writing saves the tail beside the file, then truncates to the last good record.
    let (mut m, report) =
        DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect("open");
    let tail = report.torn_tail.expect("torn tail");
    assert_eq!(tail.bytes, 13);
    let saved = tail.saved_to.expect("saved");
    assert_eq!(std::fs::read(&saved).expect("read saved"), partial);
    assert_eq!(std::fs::metadata(&path).expect("stat").len(), full);
    m.insert(4, 1004, &desc(4, dim)).expect("insert");
    drop(m);
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!(map.len(), 5);
    assert_eq!(report.torn_tail, None);
}

#[test]
fn bad_checksum_on_last_records_is_a_torn_tail() {
    // Power loss with unsynced records: whole-sized but garbage (zeroed) records at the end.
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let dim = 3;
    write_map(&path, dim, 3, FlushPolicy::Never);
    let full = std::fs::metadata(&path).expect("stat").len();
    let zeros = vec![0u8; 2 * record_len(dim)];
    OpenOptions::new().append(true).open(&path).expect("open").write_all(&zeros).expect("write");
    let (m, report) = DurableMap::open(&path, &spec(dim), FlushPolicy::Never).expect("open");
    assert_eq!(m.map().len(), 3);
    assert_eq!(report.torn_tail.map(|t| (t.offset, t.bytes)), Some((full, zeros.len() as u64)));
    assert_eq!(std::fs::metadata(&path).expect("stat").len(), full);
}

#[test]
fn flipped_byte_in_the_middle_refuses_and_leaves_file_untouched() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let dim = 6;
    write_map(&path, dim, 5, FlushPolicy::EveryRecord);
    let h = header_len(&path, dim, 5);
    // Flip one bit inside record 2's descriptor.
    let at = h + 2 * record_len(dim) as u64 + 20;
    let mut bytes = std::fs::read(&path).expect("read");
    bytes[at as usize] ^= 0x10;
    std::fs::write(&path, &bytes).expect("write");
    for result in [
        DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).map(|_| ()),
        MapFile::load(&path).map(|_| ()),
    ] {
        match result {
            Err(e @ MapFileError::Corrupt { index: 2, valid_before: 2, .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("map.djv") && msg.contains("record 2"), "{msg}");
            }
            other => panic!("expected Corrupt at record 2, got {other:?}"),
        }
    }
    assert_eq!(std::fs::read(&path).expect("read"), bytes, "file must not be modified");
}

#[test]
fn header_problems_refuse_and_leave_file_untouched() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dim = 4;
    let good = dir.path().join("good.djv");
    write_map(&good, dim, 2, FlushPolicy::EveryRecord);
    let original = std::fs::read(&good).expect("read");

    type Corruption = Box<dyn Fn(&mut Vec<u8>)>;
    let cases: Vec<(&str, Corruption)> = vec![
        ("magic", Box::new(|b: &mut Vec<u8>| b[0] = b'X')),
        ("version", Box::new(|b: &mut Vec<u8>| b[8] = 9)),
        ("checksum", Box::new(|b: &mut Vec<u8>| b[40] ^= 1)),
        ("short", Box::new(|b: &mut Vec<u8>| b.truncate(20))),
        ("empty", Box::new(|b: &mut Vec<u8>| b.clear())),
    ];
    for (name, corrupt) in cases {
        let path = dir.path().join(format!("{name}.djv"));
        let mut bytes = original.clone();
        corrupt(&mut bytes);
        std::fs::write(&path, &bytes).expect("write");
        let err = DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect_err(name);
        let ok = match name {
            "magic" => matches!(err, MapFileError::NotAMapFile { .. }),
            "version" => matches!(err, MapFileError::UnsupportedVersion { found: 9, .. }),
            _ => matches!(err, MapFileError::BadHeader { .. }),
        };
        assert!(ok, "{name}: {err:?}");
        assert!(err.to_string().contains(&format!("{name}.djv")), "{name}: {err}");
        assert_eq!(std::fs::read(&path).expect("read"), bytes, "{name}: file must not be modified");
    }
}

#[test]
fn config_mismatch_names_file_and_both_values() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    write_map(&path, 4, 2, FlushPolicy::EveryRecord);
    let before = std::fs::read(&path).expect("read");
    let mut other_layer = spec(4);
    other_layer.layer = "fire9".into();
    let mut other_model = spec(4);
    other_model.model = "googlenet".into();
    for (want, field, a, b) in [
        (spec(8), "dim", "4", "8"),
        (other_layer, "layer", "pool5", "fire9"),
        (other_model, "model", "squeezenet1_1", "googlenet"),
    ] {
        match DurableMap::open(&path, &want, FlushPolicy::EveryRecord) {
            Err(e @ MapFileError::Mismatch { .. }) => {
                let msg = e.to_string();
                assert!(
                    msg.contains("map.djv")
                        && msg.contains(field)
                        && msg.contains(a)
                        && msg.contains(b),
                    "{msg}"
                );
            }
            other => panic!("expected Mismatch on {field}, got {other:?}"),
        }
    }
    assert_eq!(std::fs::read(&path).expect("read"), before);
}

#[test]
fn wrong_dim_and_nan_inserts_are_rejected_and_not_written() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let (mut m, _) = DurableMap::open(&path, &spec(3), FlushPolicy::EveryRecord).expect("open");
    m.start_session("s", 0).expect("session");
    let len0 = m.file().len_bytes();
    assert!(matches!(
        m.insert(0, 0, &[1.0, 2.0]),
        Err(InsertError::Rejected(MapError::WrongDim { got: 2, expected: 3, .. }))
    ));
    assert!(matches!(
        m.insert(0, 0, &[1.0, f32::NAN, 2.0]),
        Err(InsertError::Rejected(MapError::NonFinite { position: 1, .. }))
    ));
    assert!(matches!(
        m.insert(0, 0, &[f32::INFINITY, 0.0, 2.0]),
        Err(InsertError::Rejected(MapError::NonFinite { position: 0, .. }))
    ));
    m.insert(5, 0, &[1.0, 0.0, 0.0]).expect("insert");
    assert!(matches!(
        m.insert(4, 0, &[1.0, 0.0, 0.0]),
        Err(InsertError::Rejected(MapError::OutOfOrder { seq: 4, last: 5 }))
    ));
    assert_eq!(m.file().len_bytes(), len0 + record_len(3) as u64);
    assert_eq!(std::fs::metadata(&path).expect("stat").len(), len0 + record_len(3) as u64);
}

#[test]
fn duplicate_seqs_in_a_file_refuse_to_load() {
    // A file with two records of the same seq (not something dejavu writes: e.g. two files
    // concatenated by hand) is refused, naming the record.
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let dim = 2;
    write_map(&path, dim, 3, FlushPolicy::EveryRecord);
    let h = header_len(&path, dim, 3) as usize;
    let mut bytes = std::fs::read(&path).expect("read");
    let rec1 = bytes[h + record_len(dim)..h + 2 * record_len(dim)].to_vec();
    bytes.extend_from_slice(&rec1);
    std::fs::write(&path, &bytes).expect("write");
    match DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord) {
        Err(e @ MapFileError::Corrupt { index: 3, valid_before: 3, .. }) => {
            assert!(e.to_string().contains("seq 1"), "{e}")
        }
        other => panic!("expected Corrupt at record 3, got {other:?}"),
    }
    assert_eq!(std::fs::read(&path).expect("read"), bytes);
}

#[test]
fn a_second_writer_is_locked_out() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let (_m, _) = DurableMap::open(&path, &spec(2), FlushPolicy::EveryRecord).expect("open");
    assert!(matches!(
        DurableMap::open(&path, &spec(2), FlushPolicy::EveryRecord),
        Err(MapFileError::Locked { .. })
    ));
    // Read-only inspection is still possible.
    assert!(MapFile::load(&path).is_ok());
}

#[test]
fn flush_policy_text() {
    for (text, p) in [
        ("every_record", FlushPolicy::EveryRecord),
        ("every_n:32", FlushPolicy::EveryN(32)),
        ("interval:250ms", FlushPolicy::Interval(std::time::Duration::from_millis(250))),
        ("never", FlushPolicy::Never),
    ] {
        assert_eq!(text.parse::<FlushPolicy>(), Ok(p));
        assert_eq!(p.to_string(), text);
    }
    assert_eq!(
        "interval:250".parse::<FlushPolicy>(),
        Ok(FlushPolicy::Interval(std::time::Duration::from_millis(250)))
    );
    for bad in ["every_n:0", "interval:0ms", "sometimes", "every_n:x"] {
        let e = bad.parse::<FlushPolicy>().expect_err(bad);
        assert!(e.to_string().contains(bad));
    }
}

/// A header of format `version` (2, 3 or 4) written by hand, exactly as docs/MAPFILE.md lays it
/// out: f32 values, no projection.
fn handmade_header(version: u32, model: &str, layer: &str, dim: u32) -> Vec<u8> {
    let len = 46 + model.len() + layer.len();
    let rec = if version >= 3 { 28 + 4 * dim } else { 20 + 4 * dim };
    let mut h = Vec::new();
    h.extend_from_slice(b"DJVUMAP\0");
    h.extend_from_slice(&version.to_le_bytes());
    h.extend_from_slice(&(len as u32).to_le_bytes());
    h.extend_from_slice(&dim.to_le_bytes());
    h.extend_from_slice(&rec.to_le_bytes());
    h.extend_from_slice(&42u64.to_le_bytes());
    h.extend_from_slice(&1u32.to_le_bytes());
    h.extend_from_slice(&(model.len() as u16).to_le_bytes());
    h.extend_from_slice(model.as_bytes());
    h.extend_from_slice(&(layer.len() as u16).to_le_bytes());
    h.extend_from_slice(layer.as_bytes());
    h.extend_from_slice(&0u16.to_le_bytes());
    let crc = crc32c::crc32c(&h);
    h.extend_from_slice(&crc.to_le_bytes());
    h
}

#[test]
fn documented_layout_is_what_is_read() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("hand.djv");
    let mut bytes = handmade_header(4, "squeezenet1_1", "pool5", 2);
    // the session entry: tag, id, start, first seq, name length, name, CRC
    let mut entry = Vec::new();
    entry.extend_from_slice(b"DJSS");
    entry.extend_from_slice(&0u32.to_le_bytes());
    entry.extend_from_slice(&55u64.to_le_bytes());
    entry.extend_from_slice(&7u64.to_le_bytes());
    entry.extend_from_slice(&(UNNAMED_SESSION.len() as u16).to_le_bytes());
    entry.extend_from_slice(UNNAMED_SESSION.as_bytes());
    let crc = crc32c::crc32c(&entry);
    entry.extend_from_slice(&crc.to_le_bytes());
    bytes.extend_from_slice(&entry);
    // the record: tag, session, seq, time stamp, values, CRC
    let mut rec = Vec::new();
    rec.extend_from_slice(b"DJPL");
    rec.extend_from_slice(&0u32.to_le_bytes());
    rec.extend_from_slice(&7u64.to_le_bytes());
    rec.extend_from_slice(&99u64.to_le_bytes());
    rec.extend_from_slice(&0.5f32.to_le_bytes());
    rec.extend_from_slice(&(-0.25f32).to_le_bytes());
    let crc = crc32c::crc32c(&rec);
    rec.extend_from_slice(&crc.to_le_bytes());
    // a second record, seq 8, and the link entry joining it to 7: tag, seq, to, CRC
    let mut rec8 = rec.clone();
    rec8[8..16].copy_from_slice(&8u64.to_le_bytes());
    let n = rec8.len();
    let crc = crc32c::crc32c(&rec8[..n - 4]);
    rec8[n - 4..].copy_from_slice(&crc.to_le_bytes());
    rec.extend_from_slice(&rec8);
    let mut link = Vec::new();
    link.extend_from_slice(b"DJLK");
    link.extend_from_slice(&8u64.to_le_bytes());
    link.extend_from_slice(&7u64.to_le_bytes());
    let crc = crc32c::crc32c(&link);
    link.extend_from_slice(&crc.to_le_bytes());
    assert_eq!(link.len(), 24);
    rec.extend_from_slice(&link);
    bytes.extend_from_slice(&rec);
    std::fs::write(&path, &bytes).expect("write");
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!(map.links(), [Link { seq: 8, to: 7 }]);
    assert_eq!((report.records, report.links, report.version), (2, 1, 4));
    assert_eq!(report.created_unix_ns, 42);
    assert_eq!(map.spec(), &spec(2));
    let r = map.get(7).expect("record 7");
    assert_eq!((r.timestamp_ns, r.descriptor, r.session), (99, &[0.5f32, -0.25][..], 0));
    let s = &map.sessions()[0];
    assert_eq!((s.id, s.name.as_str(), s.start_unix_ns, s.seq_base), (0, UNNAMED_SESSION, 55, 7));
    // And what dejavu writes has that layout: same header fields, same entry and record bytes.
    let path2 = dir.path().join("written.djv");
    let (mut m, _) = DurableMap::open(&path2, &spec(2), FlushPolicy::EveryRecord).expect("open");
    m.start_session(UNNAMED_SESSION, 55).expect("session");
    m.insert(7, 99, &[0.5, -0.25]).expect("insert");
    m.insert(8, 99, &[0.5, -0.25]).expect("insert");
    m.add_links(&[Link { seq: 8, to: 7 }]).expect("link");
    drop(m);
    let written = std::fs::read(&path2).expect("read");
    let h = written.len() - rec.len() - entry.len();
    assert_eq!(&written[h + entry.len()..], &rec[..]);
    // the first seq is the seq after the map's last: 0 in an empty map
    let mut entry0 = entry.clone();
    entry0[16..24].copy_from_slice(&0u64.to_le_bytes());
    let crc = crc32c::crc32c(&entry0[..entry0.len() - 4]);
    let n = entry0.len();
    entry0[n - 4..].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(&written[h..h + entry.len()], &entry0[..]);
    assert_eq!(&written[..24], &bytes[..24]);
    assert_eq!(&written[32..h - 4], &bytes[32..h - 4], "precision, names, projection");
}

#[test]
fn a_record_before_any_session_entry_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("nosession.djv");
    let mut bytes = handmade_header(3, "squeezenet1_1", "pool5", 2);
    let mut rec = Vec::new();
    rec.extend_from_slice(b"DJPL");
    rec.extend_from_slice(&0u32.to_le_bytes());
    rec.extend_from_slice(&7u64.to_le_bytes());
    rec.extend_from_slice(&99u64.to_le_bytes());
    rec.extend_from_slice(&0.5f32.to_le_bytes());
    rec.extend_from_slice(&(-0.25f32).to_le_bytes());
    let crc = crc32c::crc32c(&rec);
    rec.extend_from_slice(&crc.to_le_bytes());
    bytes.extend_from_slice(&rec);
    std::fs::write(&path, &bytes).expect("write");
    let e = MapFile::load(&path).expect_err("no session");
    assert!(matches!(e, MapFileError::Corrupt { index: 0, .. }), "{e}");
    assert!(e.to_string().contains("before any session entry"), "{e}");
}

#[test]
fn a_version_2_map_is_read_as_one_session_refused_for_appending_and_compacted() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("v2.djv");
    let mut bytes = handmade_header(2, "squeezenet1_1", "pool5", 2);
    for seq in [3u64, 4, 9] {
        let mut rec = Vec::new();
        rec.extend_from_slice(&seq.to_le_bytes());
        rec.extend_from_slice(&(seq * 10).to_le_bytes());
        rec.extend_from_slice(&0.5f32.to_le_bytes());
        rec.extend_from_slice(&(seq as f32).to_le_bytes());
        let crc = crc32c::crc32c(&rec);
        rec.extend_from_slice(&crc.to_le_bytes());
        bytes.extend_from_slice(&rec);
    }
    std::fs::write(&path, &bytes).expect("write");
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!((report.version, map.len()), (2, 3));
    assert_eq!(map.sessions().len(), 1);
    assert_eq!(
        (map.sessions()[0].name.as_str(), map.sessions()[0].start_unix_ns),
        (UNNAMED_SESSION, 42)
    );
    assert!(map.records().all(|r| r.session == 0));
    let e = DurableMap::open(&path, &spec(2), FlushPolicy::Never).expect_err("v2");
    let msg = e.to_string();
    assert!(matches!(e, MapFileError::OldVersion { found: 2, .. }), "{msg}");
    assert!(msg.contains("v2.djv") && msg.contains("dejavu map compact"), "{msg}");
    assert_eq!(std::fs::read(&path).expect("read"), bytes, "the file is not modified");
    let new = dir.path().join("v4.djv");
    let (n, _) = MapFile::compact(&path, &new, &[]).expect("compact");
    assert_eq!(n, 3);
    let (m3, r3) = MapFile::load(&new).expect("load v4");
    assert_eq!(r3.version, dejavu_index::FORMAT_VERSION);
    assert_eq!(m3.sessions(), map.sessions());
    let rows = |m: &dejavu_index::Map| -> Vec<(u64, u64, Vec<f32>, u32)> {
        m.records().map(|r| (r.seq, r.timestamp_ns, r.descriptor.to_vec(), r.session)).collect()
    };
    assert_eq!(rows(&m3), rows(&map));
    let (mut dm, _) = DurableMap::open(&new, &spec(2), FlushPolicy::Never).expect("v4 appends");
    dm.insert(10, 0, &[0.0, 1.0]).expect("insert");
}

#[test]
fn a_huge_dim_in_a_short_file_does_not_allocate_a_record() {
    // dim 2^28 means 1 GiB records; the file holds 10 bytes after the header: a torn tail,
    // found without allocating a record buffer.
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("huge.djv");
    let mut bytes = handmade_header(3, "m", "l", 1 << 28);
    let h = bytes.len() as u64;
    bytes.extend_from_slice(&[1u8; 10]);
    std::fs::write(&path, &bytes).expect("write");
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!(map.len(), 0);
    assert_eq!(report.torn_tail.map(|t| (t.offset, t.bytes)), Some((h, 10)));
}

#[test]
fn loading_bytes_reads_what_loading_the_file_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("m.djv");
    write_map(&path, 5, 4, FlushPolicy::Never);
    let mut bytes = std::fs::read(&path).expect("read");
    bytes.extend_from_slice(&[7u8; 9]); // a torn tail
    std::fs::write(&path, &bytes).expect("write");
    let (from_file, file_report) = MapFile::load(&path).expect("load");
    let (from_bytes, bytes_report) = MapFile::load_bytes(&bytes, &path).expect("load bytes");
    assert_eq!(file_report, bytes_report);
    assert_eq!(from_file.len(), 4);
    let rows = |m: &dejavu_index::Map| -> Vec<(u64, u64, Vec<f32>)> {
        m.records().map(|r| (r.seq, r.timestamp_ns, r.descriptor.to_vec())).collect()
    };
    assert_eq!(rows(&from_file), rows(&from_bytes));
}

/// A header with every field as given (the CRC made to match), for hostile values.
fn raw_header(len: u32, dim: u32, rec: u32, model_len: u16, names: &[u8]) -> Vec<u8> {
    let mut h = Vec::new();
    h.extend_from_slice(b"DJVUMAP\0");
    h.extend_from_slice(&1u32.to_le_bytes());
    h.extend_from_slice(&len.to_le_bytes());
    h.extend_from_slice(&dim.to_le_bytes());
    h.extend_from_slice(&rec.to_le_bytes());
    h.extend_from_slice(&42u64.to_le_bytes());
    h.extend_from_slice(&model_len.to_le_bytes());
    h.extend_from_slice(names);
    let crc = crc32c::crc32c(&h);
    h.extend_from_slice(&crc.to_le_bytes());
    h
}

#[test]
fn hostile_header_sizes_are_refused_naming_the_file() {
    let f = Path::new("hostile.djv");
    let bad = |bytes: &[u8]| {
        let e = MapFile::load_bytes(bytes, f).expect_err("hostile header accepted");
        assert!(e.to_string().contains("hostile.djv"), "{e}");
        e.to_string()
    };
    // header length past the largest possible header, or past the end of the file
    let mut h = handmade_header(3, "m", "l", 2);
    h[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(bad(&h).contains("out of range"));
    h[12..16].copy_from_slice(&60_000u32.to_le_bytes());
    assert!(bad(&h).contains("ends inside"));
    // a name length past the end of the header (the CRC matches, the length lies)
    let e = bad(&raw_header(42, 2, 28, u16::MAX, b"m\x01\x00l"));
    assert!(e.contains("ends inside the model name"), "{e}");
    // dim and record length that only agree modulo 2^32
    let e = bad(&raw_header(42, 1 << 30, 20, 1, b"m\x01\x00l"));
    assert!(e.contains("disagree"), "{e}");
    let e = bad(&raw_header(42, 0, 20, 1, b"m\x01\x00l"));
    assert!(e.contains("disagree"), "{e}");
    // the largest dim whose record length fits in 32 bits, in a file of one header: no
    // allocation of its 4 GiB record
    let dim = (u32::MAX - 20) / 4;
    let (map, report) =
        MapFile::load_bytes(&raw_header(42, dim, 20 + 4 * dim, 1, b"m\x01\x00l"), f)
            .expect("empty map");
    assert_eq!((map.len(), report.torn_tail), (0, None));
}

/// A map of three sessions: "a" (seqs 0..5), "b" (frames 0..4 stored as 5..9), "c" (2 frames).
fn three_sessions(path: &Path, dim: usize) {
    let (mut m, _) = DurableMap::open(path, &spec(dim), FlushPolicy::Never).expect("open");
    for (name, n) in [("a", 5u64), ("b", 4), ("c", 2)] {
        let s = m.start_session(name, 1000 + n).expect("session");
        for i in 0..n {
            m.insert(s.seq_base + i, i, &desc(s.seq_base + i, dim)).expect("insert");
        }
    }
}

#[test]
fn sessions_are_stored_reloaded_and_survive_a_torn_tail() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.djv");
    three_sessions(&path, 4);
    let (map, _) = MapFile::load(&path).expect("load");
    let names: Vec<(&str, u64)> =
        map.sessions().iter().map(|s| (s.name.as_str(), s.seq_base)).collect();
    assert_eq!(names, [("a", 0), ("b", 5), ("c", 9)]);
    let of: Vec<u32> = map.records().map(|r| r.session).collect();
    assert_eq!(of, [0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2]);
    assert_eq!(map.session_range(1), Some(5..9));
    assert_eq!(map.session_of(7).map(|s| s.name.as_str()), Some("b"));
    // a session entry torn by a crash is a torn tail like a record
    let full = std::fs::metadata(&path).expect("stat").len();
    {
        let (mut m, _) = DurableMap::open(&path, &spec(4), FlushPolicy::Never).expect("open");
        m.start_session("d", 5).expect("session");
    }
    let with_d = std::fs::metadata(&path).expect("stat").len();
    OpenOptions::new().write(true).open(&path).expect("open").set_len(with_d - 3).expect("cut");
    let (m, report) = DurableMap::open(&path, &spec(4), FlushPolicy::Never).expect("reopen");
    assert_eq!(report.torn_tail.map(|t| t.offset), Some(full));
    assert_eq!(m.map().sessions().len(), 3);
    assert_eq!(m.map().len(), 11);
}

#[test]
fn a_corrupt_session_entry_before_records_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.djv");
    three_sessions(&path, 4);
    let mut bytes = std::fs::read(&path).expect("read");
    // the entry of session "b" starts right after session a's five records
    let (map, _) = MapFile::load(&path).expect("load");
    let h = header_len(&path, 4, map.len() as u64) as usize - 3 * (30 + 1);
    let at = h + (30 + 1) + 5 * record_len(4) + 8;
    bytes[at] ^= 0x40;
    std::fs::write(&path, &bytes).expect("write");
    let e = MapFile::load(&path).expect_err("corrupt");
    assert!(matches!(e, MapFileError::Corrupt { index: 5, valid_before: 5, .. }), "{e}");
    let e = DurableMap::open(&path, &spec(4), FlushPolicy::Never).expect_err("corrupt");
    assert!(e.to_string().contains("s.djv"), "{e}");
    assert_eq!(std::fs::read(&path).expect("read"), bytes, "the file is not modified");
}

#[test]
fn session_names_are_validated_and_unique() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.djv");
    let (mut m, _) = DurableMap::open(&path, &spec(4), FlushPolicy::Never).expect("open");
    let e = m.start_session("no spaces", 0).expect_err("bad name");
    assert!(e.to_string().contains("no spaces"), "{e}");
    let e = m.start_session(&"x".repeat(65), 0).expect_err("long name");
    assert!(e.to_string().contains("at most 64"), "{e}");
    m.start_session("a", 0).expect("a");
    m.insert(0, 0, &desc(0, 4)).expect("insert");
    let e = m.start_session("a", 0).expect_err("twice");
    assert!(matches!(e, InsertError::Rejected(MapError::DuplicateSession { id: 0, .. })), "{e}");
    let b = m.start_session("b", 0).expect("b");
    assert_eq!((b.id, b.seq_base), (1, 1));
    // nothing of the refused sessions reached the file
    drop(m);
    let (map, _) = MapFile::load(&path).expect("load");
    assert_eq!(map.sessions().len(), 2);
}

#[test]
fn compact_drops_only_what_it_is_asked_and_merge_keeps_sessions_unique() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = dir.path().join("a.djv");
    three_sessions(&a, 4);
    // links: b's places to a's, c's to b's and a's
    let links = [(5, 0), (6, 1), (8, 3), (9, 5), (10, 4)].map(|(seq, to)| Link { seq, to });
    DurableMap::open(&a, &spec(4), FlushPolicy::Never)
        .expect("open")
        .0
        .add_links(&links)
        .expect("links");
    let mut bytes = std::fs::read(&a).expect("read");
    bytes.extend_from_slice(&[9u8; 11]); // a torn tail
    std::fs::write(&a, &bytes).expect("write");
    let (orig, _) = MapFile::load(&a).expect("load");
    let c = dir.path().join("c.djv");
    let (n, report) = MapFile::compact(&a, &c, &[]).expect("compact");
    assert_eq!((n, report.torn_tail.map(|t| t.bytes)), (11, Some(11)));
    let (cm, _) = MapFile::load(&c).expect("load");
    let rows = |m: &dejavu_index::Map| -> Vec<(u64, u64, Vec<f32>, u32)> {
        m.records().map(|r| (r.seq, r.timestamp_ns, r.descriptor.to_vec(), r.session)).collect()
    };
    assert_eq!(rows(&cm), rows(&orig));
    assert_eq!(cm.sessions(), orig.sessions());
    assert_eq!((cm.links(), orig.links()), (&links[..], &links[..]), "every link kept");
    assert_eq!(std::fs::read(&a).expect("read"), bytes, "the input is not modified");
    let d = dir.path().join("d.djv");
    let (n, _) = MapFile::compact(&a, &d, &["b".to_owned()]).expect("drop b");
    assert_eq!(n, 7);
    let (dm, _) = MapFile::load(&d).expect("load");
    let names: Vec<&str> = dm.sessions().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["a", "c"]);
    assert_eq!(dm.records().map(|r| r.seq).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 9, 10]);
    assert_eq!(dm.links(), [Link { seq: 10, to: 4 }], "the links touching b's places dropped");
    let e = MapFile::compact(&a, dir.path().join("e.djv"), &["zz".to_owned()]).expect_err("zz");
    assert!(e.to_string().contains("zz") && e.to_string().contains("a.djv"), "{e}");
    // merge: a then d; d's names collide and are renamed, its seqs shifted after a's
    let m = dir.path().join("m.djv");
    let merged = MapFile::merge(&a, &d, &m).expect("merge");
    assert_eq!((merged.records, merged.seq_shift), (18, 11));
    assert_eq!(merged.renamed, [("a".to_owned(), "a-2".to_owned()), ("c".into(), "c-2".into())]);
    let (mm, _) = MapFile::load(&m).expect("load");
    let names: Vec<(&str, u64)> =
        mm.sessions().iter().map(|s| (s.name.as_str(), s.seq_base)).collect();
    assert_eq!(names, [("a", 0), ("b", 5), ("c", 9), ("a-2", 11), ("c-2", 20)]);
    assert_eq!(mm.get(20).map(|r| r.descriptor.to_vec()), dm.get(9).map(|r| r.descriptor.to_vec()));
    let mut both = links.to_vec();
    both.push(Link { seq: 21, to: 15 });
    assert_eq!(mm.links(), both, "both maps' links, the second's shifted with its seqs");
    // another dim: refused naming both files
    let other = dir.path().join("o.djv");
    write_map(&other, 5, 2, FlushPolicy::Never);
    let e = MapFile::merge(&a, &other, dir.path().join("x.djv")).expect_err("dims");
    let msg = e.to_string();
    assert!(msg.contains("a.djv") && msg.contains("o.djv") && msg.contains("dim"), "{msg}");
    assert!(MapFile::merge(&a, &d, &m).is_err(), "never overwrites");
}

/// A session entry as docs/MAPFILE.md lays it out.
fn session_entry(id: u32, start: u64, first: u64, name: &str) -> Vec<u8> {
    let mut e = Vec::new();
    e.extend_from_slice(b"DJSS");
    e.extend_from_slice(&id.to_le_bytes());
    e.extend_from_slice(&start.to_le_bytes());
    e.extend_from_slice(&first.to_le_bytes());
    e.extend_from_slice(&(name.len() as u16).to_le_bytes());
    e.extend_from_slice(name.as_bytes());
    let crc = crc32c::crc32c(&e);
    e.extend_from_slice(&crc.to_le_bytes());
    e
}

/// A place record (version 3 and 4) of f32 values as docs/MAPFILE.md lays it out.
fn place_record(session: u32, seq: u64, ts: u64, values: &[f32]) -> Vec<u8> {
    let mut r = Vec::new();
    r.extend_from_slice(b"DJPL");
    r.extend_from_slice(&session.to_le_bytes());
    r.extend_from_slice(&seq.to_le_bytes());
    r.extend_from_slice(&ts.to_le_bytes());
    for v in values {
        r.extend_from_slice(&v.to_le_bytes());
    }
    let crc = crc32c::crc32c(&r);
    r.extend_from_slice(&crc.to_le_bytes());
    r
}

/// A link entry as docs/MAPFILE.md lays it out.
fn link_entry(seq: u64, to: u64) -> Vec<u8> {
    let mut e = Vec::new();
    e.extend_from_slice(b"DJLK");
    e.extend_from_slice(&seq.to_le_bytes());
    e.extend_from_slice(&to.to_le_bytes());
    let crc = crc32c::crc32c(&e);
    e.extend_from_slice(&crc.to_le_bytes());
    e
}

fn links(pairs: &[(u64, u64)]) -> Vec<Link> {
    pairs.iter().map(|&(seq, to)| Link { seq, to }).collect()
}

#[test]
fn links_are_stored_with_every_policy_reloaded_and_a_torn_link_is_cut() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dim = 3;
    let want = links(&[(3, 0), (6, 1), (7, 2)]);
    for (i, policy) in ["every_record", "every_n:3", "interval:5ms", "never"].iter().enumerate() {
        let policy: FlushPolicy = policy.parse().expect("policy");
        let path = dir.path().join(format!("l{i}.djv"));
        {
            // as the mapper writes them: a batch's records, then its closures' links
            let (mut m, _) = DurableMap::open(&path, &spec(dim), policy).expect("open");
            for s in 0..6 {
                m.insert(s, s, &desc(s, dim)).expect("insert");
            }
            m.add_links(&want[..1]).expect("link");
            for s in 6..8 {
                m.insert(s, s, &desc(s, dim)).expect("insert");
            }
            m.add_links(&want[1..]).expect("links");
            assert_eq!(m.map().links(), want);
        }
        let (map, report) = MapFile::load(&path).expect("load");
        assert_eq!((map.links(), report.links, report.records), (&want[..], 3, 8), "{policy}");
        let (m, report) = DurableMap::open(&path, &spec(dim), policy).expect("reopen");
        assert_eq!((m.map().links(), &report.torn_tail), (&want[..], &None), "{policy}");
        assert!(report.to_string().contains("8 records and 3 links"), "{report}");
    }
    // a crash in the middle of writing the last link entry: a torn tail, cut and kept aside
    let path = dir.path().join("l0.djv");
    let full = std::fs::metadata(&path).expect("stat").len();
    OpenOptions::new().write(true).open(&path).expect("open").set_len(full - 5).expect("cut");
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!(map.links(), &want[..2]);
    assert_eq!(report.torn_tail.map(|t| (t.offset, t.bytes)), Some((full - 24, 19)));
    let (mut m, report) =
        DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect("open");
    let tail = report.torn_tail.expect("torn tail");
    let saved = std::fs::read(tail.saved_to.expect("saved")).expect("read the saved tail");
    assert_eq!(saved, link_entry(7, 2)[..19]);
    assert_eq!(std::fs::metadata(&path).expect("stat").len(), full - 24);
    assert_eq!(m.map().links(), &want[..2]);
    m.add_links(&want[2..]).expect("the link again");
    drop(m);
    assert_eq!(std::fs::metadata(&path).expect("stat").len(), full);
    assert_eq!(MapFile::load(&path).expect("load").0.links(), want);
}

#[test]
fn a_corrupt_link_entry_is_refused_naming_its_offset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("m.djv");
    let dim = 4;
    {
        let (mut m, _) = DurableMap::open(&path, &spec(dim), FlushPolicy::Never).expect("open");
        for s in 0..4 {
            m.insert(s, s, &desc(s, dim)).expect("insert");
        }
        m.add_links(&links(&[(2, 0)])).expect("link");
        m.insert(4, 4, &desc(4, dim)).expect("insert");
    }
    let good = std::fs::read(&path).expect("read");
    let at = good.len() - record_len(dim) - 24;
    assert_eq!(&good[at..at + 24], &link_entry(2, 0)[..], "the link entry, before record 4");
    // a flipped bit inside it, a valid record after it: corruption, not a torn tail
    let mut bytes = good.clone();
    bytes[at + 10] ^= 0x04;
    std::fs::write(&path, &bytes).expect("write");
    let e = MapFile::load(&path).expect_err("corrupt");
    let msg = e.to_string();
    assert!(
        matches!(e, MapFileError::Corrupt { index: 4, valid_before: 4, offset, .. }
            if offset == at as u64),
        "{msg}"
    );
    assert!(msg.contains("m.djv") && msg.contains(&format!("byte {at}")), "{msg}");
    assert!(msg.contains("link entry checksum mismatch"), "{msg}");
    let e = DurableMap::open(&path, &spec(dim), FlushPolicy::Never).expect_err("corrupt");
    assert!(matches!(e, MapFileError::Corrupt { .. }), "{e}");
    assert_eq!(std::fs::read(&path).expect("read"), bytes, "the file is not modified");
    // a right checksum around a link to a place the map does not hold: not written by dejavu
    for (seq, to, says) in [(9, 1, "seq 9 is not a place"), (1, 2, "to an older one")] {
        let mut bytes = good.clone();
        bytes[at..at + 24].copy_from_slice(&link_entry(seq, to));
        std::fs::write(&path, &bytes).expect("write");
        let e = MapFile::load(&path).expect_err("invalid link");
        let msg = e.to_string();
        assert!(matches!(e, MapFileError::Corrupt { offset, .. } if offset == at as u64), "{msg}");
        assert!(msg.contains("link entry") && msg.contains(says), "{msg}");
    }
    // a bad record followed only by a valid link entry: corruption too (the link is an entry)
    let mut bytes = good[..at].to_vec();
    let rec = bytes.len() - record_len(dim);
    bytes.extend_from_slice(&link_entry(3, 1));
    bytes[rec + 20] ^= 0x01;
    std::fs::write(&path, &bytes).expect("write");
    let e = MapFile::load(&path).expect_err("corrupt");
    assert!(
        matches!(e, MapFileError::Corrupt { index: 3, offset, .. } if offset == rec as u64),
        "{e}"
    );
}

#[test]
fn invalid_links_are_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("m.djv");
    let dim = 2;
    let (mut m, _) = DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect("open");
    for s in 0..5 {
        m.insert(s, s, &desc(s, dim)).expect("insert");
    }
    m.add_links(&links(&[(3, 1)])).expect("link");
    let len = std::fs::metadata(&path).expect("stat").len();
    for (bad, says) in [
        (vec![(9, 1)], "seq 9 is not a place"),
        (vec![(1, 3)], "older"),
        (vec![(2, 2)], "older"),
        (vec![(2, 0)], "order"),
        (vec![(3, 1)], "in the map already"),
        (vec![(3, 0)], "order"),
        (vec![(4, 0), (4, 2), (4, 0)], "order"),
        (vec![(4, 0), (4, 0)], "in the map already"),
        (vec![(4, 0), (3, 0)], "order"),
    ] {
        let e = m.add_links(&links(&bad)).expect_err("refused");
        assert!(matches!(e, InsertError::Rejected(MapError::BadLink { .. })), "{bad:?}: {e}");
        assert!(e.to_string().contains(says), "{bad:?}: {e}");
        assert_eq!(std::fs::metadata(&path).expect("stat").len(), len, "{bad:?}: not written");
    }
    m.add_links(&links(&[(3, 2), (4, 0), (4, 2)])).expect("another link of 3, two of 4");
    drop(m);
    assert_eq!(
        MapFile::load(&path).expect("load").0.links(),
        links(&[(3, 1), (3, 2), (4, 0), (4, 2)])
    );
}

#[test]
fn a_version_3_map_is_read_refused_for_appending_and_compacted_into_version_4() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("v3.djv");
    let mut bytes = handmade_header(3, "squeezenet1_1", "pool5", 2);
    bytes.extend_from_slice(&session_entry(0, 5, 0, "a"));
    for seq in 0..3 {
        bytes.extend_from_slice(&place_record(0, seq, seq, &[0.5, seq as f32]));
    }
    std::fs::write(&path, &bytes).expect("write");
    let (map, report) = MapFile::load(&path).expect("load");
    assert_eq!((report.version, report.records, report.links, report.torn_tail), (3, 3, 0, None));
    let e = DurableMap::open(&path, &spec(2), FlushPolicy::Never).expect_err("v3");
    let msg = e.to_string();
    assert!(matches!(e, MapFileError::OldVersion { found: 3, .. }), "{msg}");
    assert!(msg.contains("v3.djv") && msg.contains("dejavu map compact"), "{msg}");
    assert_eq!(std::fs::read(&path).expect("read"), bytes, "the file is not modified");
    // version 3 has no link entries: one is not an entry of that version (here: a torn tail)
    let mut with_link = bytes.clone();
    with_link.extend_from_slice(&link_entry(2, 0));
    std::fs::write(&path, &with_link).expect("write");
    let (_, report) = MapFile::load(&path).expect("load");
    assert_eq!(report.torn_tail.map(|t| t.bytes), Some(24));
    std::fs::write(&path, &bytes).expect("write");
    let new = dir.path().join("v4.djv");
    MapFile::compact(&path, &new, &[]).expect("compact");
    let (m4, r4) = MapFile::load(&new).expect("load v4");
    assert_eq!((r4.version, m4.sessions()), (dejavu_index::FORMAT_VERSION, map.sessions()));
    let (mut dm, _) = DurableMap::open(&new, &spec(2), FlushPolicy::Never).expect("v4 appends");
    dm.add_links(&links(&[(2, 0)])).expect("and links");
}
