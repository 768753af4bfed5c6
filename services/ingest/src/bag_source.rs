//! `[source] mcap = "FILE"`: the image messages of one topic of a ROS 2 bag, in file order.
//! A frame's seq is the message's position among the topic's messages (so `--resume-after`
//! restarts right after a given message) and its stamp is the message's header stamp. Pacing:
//! `source.fps`, or back-pressure. An encoding or compressed format dejavu does not read stops
//! the source with an error naming file, topic and encoding; a message that cannot be decoded
//! otherwise is skipped with a warning (its seq left as a gap).

use std::path::Path;

use anyhow::Result;
use dejavu_config::Config;
use dejavu_protocol::now_ns;
use tracing::{info, warn};

use crate::bag::{Bag, BagError, ImageKind};
use crate::link::{Frame, Link};
use crate::ros::{CompressedImage, RawImage, RosError};

/// Opens the bag and its topic (errors before any port is created).
pub fn open(cfg: &Config, file: &Path) -> Result<(Bag, usize)> {
    let bag = Bag::open(file)?;
    let topic = bag.image_topic(cfg.source.topic.as_deref())?;
    let i = bag.topics.iter().position(|t| t.topic == topic.topic && t.schema == topic.schema);
    Ok((bag, i.unwrap_or(0)))
}

/// Publishes the topic's frames from seq `first`; returns the next seq.
pub fn run(cfg: &Config, bag: &Bag, topic: usize, link: &mut Link<'_>, first: u64) -> Result<u64> {
    let Some(t) = bag.topics.get(topic) else { anyhow::bail!("bag topic index {topic}") };
    let kind = t.image.unwrap_or(ImageKind::Raw);
    info!(bag = %bag.path.display(), topic = %t.topic, kind = kind.type_name(), messages = t.count, first_seq = first, "bag source");
    let period_ns = if cfg.source.fps > 0.0 { (1e9 / cfg.source.fps) as u64 } else { 0 };
    let t_start = now_ns();
    let mut seq = first;
    let mut errors = 0u64;
    for m in bag.frames(t)? {
        let m = m?;
        if m.index < first {
            continue;
        }
        if cfg.source.max_frames > 0 && m.index >= cfg.source.max_frames {
            break;
        }
        seq = m.index;
        // at a fixed rate too, never more frames outstanding than the extractor's queue holds
        let stop = (period_ns > 0 && link.wait_until(t_start + (seq - first) * period_ns)?)
            || link.wait_credit(Link::window(cfg))?;
        if stop {
            break;
        }
        let read_ns = now_ns();
        let bad = |source: RosError| BagError::Message {
            path: bag.path.clone(),
            topic: t.topic.clone(),
            index: m.index,
            source: Box::new(source),
        };
        let frame = match kind {
            ImageKind::Raw => RawImage::parse(&m.data).map(|img| Frame {
                width: img.width,
                height: img.height,
                format: img.encoding.format(),
                stamp_ns: img.stamp_ns,
                source_index: m.index as u32,
                write: Box::new(move |dst| Ok(img.write_into(dst)?)),
            }),
            ImageKind::Compressed => CompressedImage::parse(&m.data).and_then(|img| {
                let dec = img.decoder()?;
                let (width, height) = dec.dimensions();
                Ok(Frame {
                    width,
                    height,
                    format: dec.pixel_format(),
                    stamp_ns: img.stamp_ns,
                    source_index: m.index as u32,
                    write: Box::new(move |dst| Ok(dec.write_into(dst)?)),
                })
            }),
        };
        // an encoding or format dejavu does not read is the topic's, not one message's
        let frame = match frame {
            Err(e @ (RosError::Encoding(_) | RosError::Format(_))) => return Err(bad(e).into()),
            f => f,
        };
        let sent = frame
            .map_err(|e| anyhow::Error::from(bad(e)))
            .and_then(|f| link.publish(seq, read_ns, f));
        if let Err(e) = sent {
            errors += 1;
            warn!("skipping seq {seq}: {e:#}");
        }
        seq += 1;
    }
    info!(frames = link.published, next_seq = seq, errors, "bag done");
    Ok(seq)
}
