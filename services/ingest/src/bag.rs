//! ROS 2 bags (MCAP files, the `mcap` crate): the image topics with their message counts, and
//! the messages of one topic in file order. The summary section gives the topics without a scan;
//! a bag without one (a writer that did not write it) is scanned. A file that is not an MCAP
//! file or ends in the middle (a recording cut short) is an error naming the file. No record
//! (a message, a chunk compressed or decompressed, a summary record) longer than
//! [`MAX_RECORD_BYTES`] is read: the `mcap` crate refuses it before allocating for it, so a
//! length field of the file never sizes an allocation past that (docs/LIMITS.md).

use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

use mcap::sans_io::linear_reader::LinearReaderOptions;
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

/// Longest record read from a bag: a message (a 4K RGB image is 25 MB), a chunk (compressed
/// and decompressed) or a summary record.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

use crate::ros;

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("bag {path}: cannot open: {source}")]
    Open { path: PathBuf, source: std::io::Error },
    #[error(
        "bag {path}: cannot read its summary: not an MCAP file, or truncated (a recording cut short ends without its footer)"
    )]
    Summary { path: PathBuf, source: Box<mcap::McapError> },
    #[error("bag {path}: topic {topic}: truncated or corrupt after {after} messages: {source}")]
    Read { path: PathBuf, topic: String, after: u64, source: Box<mcap::McapError> },
    #[error("bag {path}: {message}")]
    Topic { path: PathBuf, message: String },
    #[error("bag {path}: topic {topic}: message {index}: {source}")]
    Message { path: PathBuf, topic: String, index: u64, source: Box<ros::RosError> },
}

/// The two image message types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageKind {
    Raw,
    Compressed,
}

impl ImageKind {
    pub fn type_name(self) -> &'static str {
        match self {
            Self::Raw => ros::IMAGE,
            Self::Compressed => ros::COMPRESSED_IMAGE,
        }
    }
}

/// One topic of a bag.
#[derive(Clone, Debug)]
pub struct TopicInfo {
    pub topic: String,
    /// The schema name (ROS 2 type), empty without a schema.
    pub schema: String,
    /// The channel's message encoding ("cdr" for ROS 2).
    pub encoding: String,
    /// An image type dejavu reads (a CDR channel of Image or CompressedImage).
    pub image: Option<ImageKind>,
    pub count: u64,
}

/// An opened bag: its topics.
pub struct Bag {
    pub path: PathBuf,
    pub topics: Vec<TopicInfo>,
}

fn image_kind(schema: &str, encoding: &str) -> Option<ImageKind> {
    if encoding != "cdr" {
        return None;
    }
    match schema {
        "sensor_msgs/msg/Image" | "sensor_msgs/Image" => Some(ImageKind::Raw),
        "sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage" => {
            Some(ImageKind::Compressed)
        }
        _ => None,
    }
}

fn summary(path: &Path) -> Result<Option<mcap::Summary>, BagError> {
    let open = |source| BagError::Open { path: path.to_owned(), source };
    let bad = |e: mcap::McapError| BagError::Summary { path: path.to_owned(), source: Box::new(e) };
    let mut file = File::open(path).map_err(open)?;
    let size = file.metadata().map_err(open)?.len();
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(size)
            .with_record_length_limit(MAX_RECORD_BYTES),
    );
    while let Some(event) = reader.next_event() {
        match event.map_err(bad)? {
            SummaryReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).map_err(|e| bad(e.into()))?;
                reader.notify_read(n);
            }
            SummaryReadEvent::SeekRequest(to) => {
                reader.notify_seeked(file.seek(to).map_err(|e| bad(e.into()))?);
            }
        }
    }
    Ok(reader.finish())
}

fn add(topics: &mut Vec<TopicInfo>, ch: &mcap::Channel<'_>, count: u64) {
    let schema = ch.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
    if let Some(t) = topics.iter_mut().find(|t| t.topic == ch.topic && t.schema == schema) {
        t.count += count;
        return;
    }
    topics.push(TopicInfo {
        topic: ch.topic.clone(),
        image: image_kind(&schema, &ch.message_encoding),
        schema,
        encoding: ch.message_encoding.clone(),
        count,
    });
}

impl Bag {
    /// Reads the topics from the summary (or a scan of a bag without one).
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let mut topics = Vec::new();
        match summary(path)? {
            Some(s) if s.stats.is_some() => {
                let counts = s.stats.map(|st| st.channel_message_counts).unwrap_or_default();
                let mut chans: Vec<_> = s.channels.values().collect();
                chans.sort_by_key(|c| c.id);
                for ch in chans {
                    add(&mut topics, ch, counts.get(&ch.id).copied().unwrap_or(0));
                }
            }
            _ => {
                for (n, m) in messages(path)?.enumerate() {
                    let m = m.map_err(|source| BagError::Read {
                        path: path.to_owned(),
                        topic: "(any)".into(),
                        after: n as u64,
                        source: Box::new(source),
                    })?;
                    add(&mut topics, &m.channel, 1);
                }
            }
        }
        topics.sort_by(|a, b| a.topic.cmp(&b.topic));
        Ok(Self { path: path.to_owned(), topics })
    }

    fn err(&self, message: String) -> BagError {
        BagError::Topic { path: self.path.clone(), message }
    }

    fn image_topic_list(&self) -> String {
        let v: Vec<String> = self
            .topics
            .iter()
            .filter_map(|t| t.image.map(|k| format!("{} ({})", t.topic, k.type_name())))
            .collect();
        if v.is_empty() { "none".into() } else { v.join(", ") }
    }

    /// The image topic `want`, or with `None` the bag's only image topic.
    pub fn image_topic(&self, want: Option<&str>) -> Result<&TopicInfo, BagError> {
        let images: Vec<&TopicInfo> = self.topics.iter().filter(|t| t.image.is_some()).collect();
        let Some(want) = want else {
            return match images.as_slice() {
                [one] => Ok(one),
                _ => Err(self.err(format!(
                    "give `source.topic`: the bag's image topics are {}",
                    self.image_topic_list()
                ))),
            };
        };
        let same: Vec<&TopicInfo> = self.topics.iter().filter(|t| t.topic == want).collect();
        match (same.iter().find(|t| t.image.is_some()), same.first()) {
            (Some(t), _) => Ok(t),
            (None, Some(t)) => Err(self.err(format!(
                "topic {want} is {} ({} encoding), not {} or {} in CDR; image topics: {}",
                if t.schema.is_empty() { "schemaless" } else { &t.schema },
                t.encoding,
                ros::IMAGE,
                ros::COMPRESSED_IMAGE,
                self.image_topic_list()
            ))),
            (None, None) => Err(self.err(format!(
                "no topic {want} in the bag; image topics: {}",
                self.image_topic_list()
            ))),
        }
    }

    /// The messages of `topic` (its image schema), in file order.
    pub fn frames(&self, topic: &TopicInfo) -> Result<Frames, BagError> {
        Ok(Frames {
            path: self.path.clone(),
            topic: topic.topic.clone(),
            schema: topic.schema.clone(),
            reader: messages(&self.path)?,
            read: 0,
        })
    }
}

fn messages(path: &Path) -> Result<mcap::io::MessageReader<BufReader<File>>, BagError> {
    let f = File::open(path).map_err(|source| BagError::Open { path: path.to_owned(), source })?;
    Ok(mcap::io::MessageReader::new_with_options(
        BufReader::with_capacity(1 << 20, f),
        LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES),
    ))
}

/// The messages of one topic.
pub struct Frames {
    path: PathBuf,
    topic: String,
    schema: String,
    reader: mcap::io::MessageReader<BufReader<File>>,
    read: u64,
}

/// One message of the topic: its position among the topic's messages, and its CDR data.
pub struct BagMessage {
    pub index: u64,
    pub data: Vec<u8>,
}

impl Frames {
    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn topic(&self) -> &str {
        &self.topic
    }
}

impl Iterator for Frames {
    type Item = Result<BagMessage, BagError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let m = match self.reader.next()? {
                Ok(m) => m,
                Err(source) => {
                    return Some(Err(BagError::Read {
                        path: self.path.clone(),
                        topic: self.topic.clone(),
                        after: self.read,
                        source: Box::new(source),
                    }));
                }
            };
            let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
            if m.channel.topic != self.topic || schema != self.schema {
                continue;
            }
            let index = self.read;
            self.read += 1;
            return Some(Ok(BagMessage { index, data: m.data.into_owned() }));
        }
    }
}
