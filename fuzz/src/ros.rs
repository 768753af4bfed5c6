//! The ROS 2 bag targets, over `dejavu_ingest`: `bag` (an MCAP file read as the bag source
//! reads it: summary or scan, the image topics, each topic's messages, each message decoded
//! into a frame, a compressed one as far as its size) and `cdr` (one message, `sensor_msgs/msg/Image` and `CompressedImage`, through
//! the CDR reader and the pixel writers). A finding is a panic, an abort (an allocation past the
//! memory cap), a hang, or an error that does not name the file.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use dejavu_ingest::bag::{Bag, BagError, ImageKind};
use dejavu_ingest::ros::{CompressedImage, RawImage, RosError};

/// A frame larger than this is refused before its pixels are written (as the ingest link
/// refuses one past `transport.max_frame_width/height`).
const MAX_FRAME_BYTES: usize = 1 << 22;
/// Messages read per topic, and topics read per bag.
const MAX_MESSAGES: usize = 64;
const MAX_TOPICS: usize = 4;

/// The bag file each input is written to (its name contains `targets::FILE`).
pub struct Scratch {
    _dir: tempfile::TempDir,
    pub path: PathBuf,
}

impl Scratch {
    /// A folder in `/dev/shm` where there is one (a write per input), else the temp folder.
    pub fn new() -> anyhow::Result<Scratch> {
        let shm = Path::new("/dev/shm");
        let dir = if shm.is_dir() { tempfile::tempdir_in(shm) } else { tempfile::tempdir() }
            .or_else(|_| tempfile::tempdir())?;
        let path = dir.path().join(format!("{}.mcap", crate::targets::FILE));
        Ok(Scratch { _dir: dir, path })
    }
}

/// Decodes one message of `kind` into a frame, as `bag_source` does; the error, if any. With
/// `pixels` false a compressed image stops at its decoder's size (the `bag` target, whose inputs
/// are about the container: the `cdr` target decodes the pixels).
fn decode(kind: ImageKind, data: &[u8], pixels: bool) -> Result<(), RosError> {
    match kind {
        ImageKind::Raw => {
            let img = RawImage::parse(data)?;
            let n = img.frame_len();
            if n <= MAX_FRAME_BYTES {
                img.write_into(&mut vec![0u8; n])?;
            }
        }
        ImageKind::Compressed => {
            let img = CompressedImage::parse(data)?;
            let dec = img.decoder()?;
            let (w, h) = dec.dimensions();
            let n = (w as usize)
                .checked_mul(h as usize)
                .and_then(|p| p.checked_mul(dec.pixel_format().channels()))
                .unwrap_or(usize::MAX);
            if pixels && n > 0 && n <= MAX_FRAME_BYTES {
                dec.write_into(&mut vec![0u8; n])?;
            }
        }
    }
    Ok(())
}

/// The `bag` entry point: every error must name `path`.
pub fn bag(input: &[u8], path: &Path) -> Option<String> {
    if let Err(e) = std::fs::write(path, input) {
        return Some(format!("{}: cannot write the input: {e}", path.display()));
    }
    let bag = match Bag::open(path) {
        Ok(b) => b,
        Err(e) => return Some(e.to_string()),
    };
    let _ = bag.image_topic(None).map_err(|e| e.to_string());
    let topics: Vec<_> = bag.topics.iter().filter(|t| t.image.is_some()).take(MAX_TOPICS).collect();
    for t in topics {
        if let Err(e) = bag.image_topic(Some(&t.topic)) {
            return Some(e.to_string());
        }
        let frames = match bag.frames(t) {
            Ok(f) => f,
            Err(e) => return Some(e.to_string()),
        };
        let kind = t.image.unwrap_or(ImageKind::Raw);
        for m in frames.take(MAX_MESSAGES) {
            let m = match m {
                Ok(m) => m,
                Err(e) => return Some(e.to_string()),
            };
            if let Err(source) = decode(kind, &m.data, false) {
                let e = BagError::Message {
                    path: bag.path.clone(),
                    topic: t.topic.clone(),
                    index: m.index,
                    source: Box::new(source),
                };
                return Some(e.to_string());
            }
        }
    }
    None
}

/// The `cdr` entry point: the message as either image type (errors are about the message; the
/// bag source names the file around them).
pub fn cdr(input: &[u8]) -> Option<String> {
    let raw = decode(ImageKind::Raw, input, true).err();
    let compressed = decode(ImageKind::Compressed, input, true).err();
    raw.or(compressed).map(|e| format!("{}: {e}", crate::targets::FILE))
}

/// A CDR_LE `sensor_msgs/msg/Image` (the layout rclpy writes).
fn image_msg(enc: &str, w: u32, h: u32, step: u32, data: &[u8]) -> Vec<u8> {
    let mut m = vec![0, 1, 0, 0];
    m.extend(7i32.to_le_bytes());
    m.extend(5u32.to_le_bytes());
    m.extend(4u32.to_le_bytes()); // frame_id "cam" + NUL
    m.extend(b"cam\0");
    m.extend(h.to_le_bytes());
    m.extend(w.to_le_bytes());
    m.extend((enc.len() as u32 + 1).to_le_bytes());
    m.extend(enc.as_bytes());
    m.push(0);
    m.push(0); // is_bigendian
    while (m.len() - 4) % 4 != 0 {
        m.push(0);
    }
    m.extend(step.to_le_bytes());
    m.extend((data.len() as u32).to_le_bytes());
    m.extend(data);
    m
}

/// A CDR_BE `sensor_msgs/msg/CompressedImage`.
fn compressed_msg(format: &str, data: &[u8]) -> Vec<u8> {
    let mut m = vec![0, 0, 0, 0];
    m.extend(1_700_000_000i32.to_be_bytes());
    m.extend(9u32.to_be_bytes());
    m.extend(1u32.to_be_bytes()); // frame_id "" + NUL
    m.push(0);
    while (m.len() - 4) % 4 != 0 {
        m.push(0);
    }
    m.extend((format.len() as u32 + 1).to_be_bytes());
    m.extend(format.as_bytes());
    m.push(0);
    while (m.len() - 4) % 4 != 0 {
        m.push(0);
    }
    m.extend((data.len() as u32).to_be_bytes());
    m.extend(data);
    m
}

/// A small JPEG (a bundled Corridor frame).
const JPEG: &[u8] = include_bytes!("../../data/corridor/ref/0000000.jpg");

/// Image messages: raw in four encodings (one with a padded step), compressed JPEG.
pub fn cdr_seeds() -> Vec<Vec<u8>> {
    let px: Vec<u8> = (0..48).map(|i| i as u8).collect();
    vec![
        image_msg("rgb8", 4, 3, 12, &px[..36]),
        image_msg("mono8", 4, 3, 6, &px[..18]),
        image_msg("bgra8", 2, 2, 10, &px[..18]),
        image_msg("bgr8", 1, 1, 3, &px[..3]),
        compressed_msg("jpeg", JPEG),
        compressed_msg("bgr8; jpeg compressed bgr8", JPEG),
    ]
}

/// One bag: a raw topic with three messages and a compressed one with one, written with the
/// given options.
fn write_bag(opts: mcap::WriteOptions) -> anyhow::Result<Vec<u8>> {
    let mut w = opts.create(Cursor::new(Vec::new()))?;
    let raw = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"")?;
    let comp = w.add_schema("sensor_msgs/msg/CompressedImage", "ros2msg", b"")?;
    let meta = BTreeMap::new();
    let cam = w.add_channel(raw, "/camera/image_raw", "cdr", &meta)?;
    let jpg = w.add_channel(comp, "/camera/image_raw/compressed", "cdr", &meta)?;
    let other = w.add_channel(0, "/imu", "json", &meta)?;
    let seeds = cdr_seeds();
    let mut sequence = 0u32;
    let mut put = |w: &mut mcap::Writer<Cursor<Vec<u8>>>, channel_id: u16, data: &[u8]| {
        sequence += 1;
        let h = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: u64::from(sequence) * 1000,
            publish_time: u64::from(sequence) * 1000,
        };
        w.write_to_known_channel(&h, data)
    };
    for s in &seeds[..3] {
        put(&mut w, cam, s)?;
    }
    put(&mut w, other, b"{}")?;
    put(&mut w, jpg, &seeds[4])?;
    w.finish()?;
    Ok(w.into_inner().into_inner())
}

/// Bags written four ways: chunks without compression, no chunks, zstd chunks, no summary
/// (read by a scan).
pub fn bag_seeds() -> anyhow::Result<Vec<Vec<u8>>> {
    let base = || mcap::WriteOptions::new().compression(None);
    Ok(vec![
        write_bag(base())?,
        write_bag(base().use_chunks(false))?,
        write_bag(mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)))?,
        write_bag(base().emit_summary_records(false).emit_statistics(false))?,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_seeds_are_read_whole() {
        for (i, s) in cdr_seeds().iter().enumerate() {
            let kind = if i < 4 { ImageKind::Raw } else { ImageKind::Compressed };
            assert!(decode(kind, s, true).is_ok(), "cdr seed {i}");
            assert!(cdr(s).is_some_and(|e| e.contains(crate::targets::FILE)), "cdr seed {i}");
        }
        let scratch = Scratch::new().expect("scratch");
        for (i, s) in bag_seeds().expect("bags").iter().enumerate() {
            assert_eq!(bag(s, &scratch.path), None, "bag seed {i}");
            let b = Bag::open(&scratch.path).expect("opens");
            let counts: Vec<u64> =
                b.topics.iter().filter(|t| t.image.is_some()).map(|t| t.count).collect();
            assert_eq!(counts, [3, 1], "bag seed {i}: the image topics' messages");
        }
    }
}
