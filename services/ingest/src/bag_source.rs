//! `[source] mcap = "FILE"`: the image messages of one topic of a ROS 2 bag, in file order, as a
//! [`Source`] of the rewinding traversal ([`crate::traversal`]). A frame's seq is the message's
//! position among the topic's messages (so `--resume-after` restarts right after a given
//! message, and a rewind after a restart downstream reads the bag again from its start up to
//! the frame after the map's end: the messages before it are read, not decoded) and its stamp
//! is the message's header stamp. An encoding or compressed format dejavu does not read stops
//! the source with an error naming file, topic and encoding; a message that cannot be decoded
//! otherwise is skipped with a warning (its seq left as a gap).

use std::path::Path;

use anyhow::Result;
use dejavu_config::Config;
use tracing::info;

use crate::bag::{Bag, BagError, BagMessage, Frames, ImageKind, TopicInfo};
use crate::link::Frame;
use crate::ros::{CompressedImage, RawImage, RosError};
use crate::traversal::Source;

/// One topic of an opened bag, read in order from a position.
pub struct BagSource {
    bag: Bag,
    topic: TopicInfo,
    kind: ImageKind,
    /// The topic's messages from `next`.
    frames: Frames,
    next: u64,
    /// The message of the last frame handed out (its writer borrows the data).
    current: Option<BagMessage>,
}

impl BagSource {
    /// Opens the bag and its topic (errors before any port is created).
    pub fn open(cfg: &Config, file: &Path) -> Result<Self> {
        let bag = Bag::open(file)?;
        let topic = bag.image_topic(cfg.source.topic.as_deref())?.clone();
        let kind = topic.image.unwrap_or(ImageKind::Raw);
        let frames = bag.frames(&topic)?;
        info!(bag = %bag.path.display(), topic = %topic.topic, kind = kind.type_name(), messages = topic.count, "bag source");
        Ok(Self { bag, topic, kind, frames, next: 0, current: None })
    }

    /// The topic's message `seq`, reading the bag again from its start for an earlier one;
    /// `None` past the topic's last message.
    fn seek(&mut self, seq: u64) -> Result<Option<BagMessage>, BagError> {
        if seq < self.next {
            self.frames = self.bag.frames(&self.topic)?;
            self.next = 0;
        }
        for m in self.frames.by_ref() {
            let m = m?;
            self.next = m.index + 1;
            if m.index == seq {
                return Ok(Some(m));
            }
        }
        Ok(None)
    }
}

impl Source for BagSource {
    fn frame(&mut self, seq: u64) -> Result<Option<Result<Frame<'_>>>> {
        self.current = self.seek(seq)?;
        let Some(m) = &self.current else { return Ok(None) };
        let index = m.index;
        let bad = |source: RosError| BagError::Message {
            path: self.bag.path.clone(),
            topic: self.topic.topic.clone(),
            index,
            source: Box::new(source),
        };
        let frame = match self.kind {
            ImageKind::Raw => RawImage::parse(&m.data).map(|img| Frame {
                width: img.width,
                height: img.height,
                format: img.encoding.format(),
                stamp_ns: img.stamp_ns,
                source_index: index as u32,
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
                    source_index: index as u32,
                    write: Box::new(move |dst| Ok(dec.write_into(dst)?)),
                })
            }),
        };
        match frame {
            Ok(f) => Ok(Some(Ok(f))),
            // an encoding or format dejavu does not read is the topic's, not one message's
            Err(e @ (RosError::Encoding(_) | RosError::Format(_))) => Err(bad(e).into()),
            Err(e) => Ok(Some(Err(bad(e).into()))),
        }
    }

    fn describe(&self, seq: u64) -> String {
        format!("bag {} topic {} message {seq}", self.bag.path.display(), self.topic.topic)
    }
}
