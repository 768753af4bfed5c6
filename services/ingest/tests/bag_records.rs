//! Bag records whose strings declare more bytes than the record holds are refused before the
//! `mcap` crate parses them (it would reserve the declared length, up to 4 GiB, first), with an
//! error naming the file, the section and the record. This test binary's allocator refuses any
//! allocation above 512 MiB (the process aborts), so a reader that sized an allocation by such
//! a length fails the test; a well-formed bag written by the `mcap` crate's writer still reads
//! in full (summary and scan).

use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::BTreeMap;
use std::path::Path;

use dejavu_ingest::bag::{Bag, BagError, ImageKind};

/// The system allocator, refusing (null: the process aborts) anything above [`CAP`].
struct Capped;

const CAP: usize = 512 << 20;

// SAFETY: forwards to the system allocator; a refused request returns null as the trait allows.
unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > CAP {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's layout, as GlobalAlloc::alloc requires.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: ptr was allocated by System with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > CAP {
            return std::ptr::null_mut();
        }
        // SAFETY: as GlobalAlloc::realloc requires.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Capped = Capped;

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

fn record(op: u8, body: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(body.len() as u64).to_le_bytes());
    r.extend_from_slice(body);
    r
}

fn string(s: &str) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(s.as_bytes());
    v
}

/// A channel record whose topic declares `u32::MAX` bytes (the record holds a few).
fn bad_channel() -> Vec<u8> {
    let mut body = vec![1, 0, 0, 0];
    body.extend_from_slice(&u32::MAX.to_le_bytes());
    body.extend_from_slice(b"/camera");
    body.extend_from_slice(&string("cdr"));
    body.extend_from_slice(&0u32.to_le_bytes());
    record(0x04, &body)
}

/// magic, header, `data` records, data end, then `summary` records (the footer points at them
/// when there are any), footer, magic.
fn bag(data: &[Vec<u8>], summary: &[Vec<u8>]) -> Vec<u8> {
    let mut f = MAGIC.to_vec();
    f.extend(record(0x01, &[string("ros2"), string("handmade")].concat()));
    for r in data {
        f.extend_from_slice(r);
    }
    f.extend(record(0x0F, &0u32.to_le_bytes()));
    let summary_start = if summary.is_empty() { 0 } else { f.len() as u64 };
    for r in summary {
        f.extend_from_slice(r);
    }
    let footer = [&summary_start.to_le_bytes()[..], &0u64.to_le_bytes(), &0u32.to_le_bytes()];
    f.extend(record(0x02, &footer.concat()));
    f.extend_from_slice(MAGIC);
    f
}

fn refused(name: &str, bytes: &[u8]) -> (String, BagError) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).expect("write bag");
    let e =
        Bag::open(&path).err().unwrap_or_else(|| panic!("{name}: a corrupt channel is refused"));
    (path.display().to_string(), e)
}

#[test]
fn a_channel_string_longer_than_its_record_is_refused_in_the_data_section() {
    let (path, e) = refused("data.mcap", &bag(&[bad_channel()], &[]));
    let text = e.to_string();
    assert!(matches!(e, BagError::Record { record: 1, .. }), "{text}");
    assert!(text.contains(&path), "names the file: {text}");
    assert!(
        text.contains("data section: record 1: channel record: topic declares 4294967295 bytes"),
        "{text}"
    );
}

#[test]
fn a_channel_string_longer_than_its_record_is_refused_in_the_summary() {
    let (path, e) = refused("summary.mcap", &bag(&[], &[bad_channel()]));
    let text = e.to_string();
    assert!(text.contains(&path), "names the file: {text}");
    assert!(
        text.contains("summary section: record 0: channel record: topic declares 4294967295 bytes"),
        "{text}"
    );
}

/// A bag of `n` messages on an Image topic (and one on a JSON topic), written by the crate.
fn good_bag(path: &Path, n: u32, summary: bool) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let opts = mcap::WriteOptions::new()
        .use_chunks(true)
        .emit_summary_records(summary)
        .emit_summary_offsets(summary)
        .emit_statistics(summary);
    let mut w = opts.create(file).expect("writer");
    let image = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"").expect("schema");
    let cam = w.add_channel(image, "/camera", "cdr", &BTreeMap::new()).expect("channel");
    let json = w.add_channel(0, "/notes", "json", &BTreeMap::new()).expect("channel");
    for i in 0..n {
        let h = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: i,
            log_time: u64::from(i),
            publish_time: u64::from(i),
        };
        w.write_to_known_channel(&h(cam), &[i as u8; 8]).expect("message");
        if i == 0 {
            w.write_to_known_channel(&h(json), b"{}").expect("message");
        }
    }
    w.finish().expect("finish");
}

#[test]
fn a_well_formed_bag_reads_in_full_with_and_without_a_summary() {
    let dir = tempfile::tempdir().expect("temp dir");
    for summary in [true, false] {
        let path = dir.path().join(format!("good-{summary}.mcap"));
        good_bag(&path, 5, summary);
        let bag = Bag::open(&path).expect("the bag opens");
        let t = bag.image_topic(None).expect("the bag has one image topic");
        assert_eq!((t.topic.as_str(), t.image, t.count), ("/camera", Some(ImageKind::Raw), 5));
        let frames: Vec<_> = bag
            .frames(t)
            .expect("the bag's frames iterate")
            .map(|m| m.expect("the frame reads"))
            .collect();
        let got: Vec<(u64, u8)> = frames.iter().map(|m| (m.index, m.data[0])).collect();
        assert_eq!(got, (0..5).map(|i| (i, i as u8)).collect::<Vec<_>>(), "summary {summary}");
    }
}

/// A bag (found by the `bag` fuzz target) whose chunk holds a record running past the chunk's
/// end: the `mcap` crate's reader underflows its chunk arithmetic (a panic in a build with
/// overflow checks, as tests are); the bag is refused as corrupt, naming the file, and nothing
/// panics out of the reader.
#[test]
fn a_record_past_its_chunk_is_a_corrupt_bag_not_a_panic() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/record-past-its-chunk.mcap");
    let e = Bag::open(&path).err().expect("refused");
    let text = e.to_string();
    assert!(matches!(e, BagError::Corrupt { .. }), "{text}");
    assert!(text.contains(&path.display().to_string()) && text.contains("corrupt"), "{text}");
}
