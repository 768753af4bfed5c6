//! ROS 2 bags (MCAP files, the `mcap` crate): the image topics with their message counts, and
//! the messages of one topic in file order. The summary section gives the topics without a scan;
//! a bag without one (a writer that did not write it) is scanned. A file that is not an MCAP
//! file or ends in the middle (a recording cut short) is an error naming the file. No record
//! (a message, a chunk compressed or decompressed, a summary record) longer than
//! [`MAX_RECORD_BYTES`] is read: the `mcap` crate refuses it before allocating for it. Inside a
//! record, every string and map is checked against the record's bytes before the crate parses
//! it ([`crate::mcap_check`]: the crate would reserve a string's declared length first), so a
//! length field of the file never sizes an allocation past what the file holds
//! (docs/LIMITS.md). The records are read through the crate's linear reader, not its summary or
//! message readers, which parse records without that check.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::mcap_check::{self, RecordError};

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
    #[error("bag {path}: {section}: corrupt (the mcap reader stopped on it: {message})")]
    Corrupt { path: PathBuf, section: &'static str, message: String },
    #[error("bag {path}: {section}: record {record}: {source}")]
    Record { path: PathBuf, section: &'static str, record: u64, source: RecordError },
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

/// A bag's summary section, as far as the topics need it.
struct Summary {
    channels: Vec<Arc<mcap::Channel<'static>>>,
    stats: Option<mcap::records::Statistics>,
}

/// The footer record and end magic: opcode, length, summary start, summary offset start, CRC.
const FOOTER_AND_MAGIC: usize = 1 + 8 + 8 + 8 + 4 + 8;

/// Reads the summary section (`None`: the bag has none), every record checked before it is
/// parsed ([`crate::mcap_check`]).
fn summary(path: &Path) -> Result<Option<Summary>, BagError> {
    let open = |source| BagError::Open { path: path.to_owned(), source };
    let bad = |e: mcap::McapError| BagError::Summary { path: path.to_owned(), source: Box::new(e) };
    let mut file = File::open(path).map_err(open)?;
    let size = file.metadata().map_err(open)?.len();
    if size < (FOOTER_AND_MAGIC + mcap::MAGIC.len()) as u64 {
        return Err(bad(mcap::McapError::UnexpectedEof));
    }
    let mut tail = [0u8; FOOTER_AND_MAGIC];
    file.seek(SeekFrom::Start(size - FOOTER_AND_MAGIC as u64))
        .and_then(|_| file.read_exact(&mut tail))
        .map_err(|e| bad(e.into()))?;
    if tail[FOOTER_AND_MAGIC - 8..] != mcap::MAGIC[..] {
        return Err(bad(mcap::McapError::BadMagic));
    }
    if tail[0] != mcap::records::op::FOOTER {
        return Err(bad(mcap::McapError::BadFooter));
    }
    let start = u64::from_le_bytes(tail[9..17].try_into().unwrap_or_default());
    if start == 0 {
        return Ok(None);
    }
    if start >= size - FOOTER_AND_MAGIC as u64 {
        return Err(bad(mcap::McapError::UnexpectedEof));
    }
    file.seek(SeekFrom::Start(start)).map_err(|e| bad(e.into()))?;
    // summary records are not compressed: none is longer than what follows its start
    let left = usize::try_from(size - start).unwrap_or(usize::MAX);
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_record_length_limit(MAX_RECORD_BYTES.min(left));
    let mut records = Records::new(BufReader::new(file), options);
    let mut channels = mcap::read::ChannelAccumulator::default();
    let mut ids = Vec::new();
    let mut stats = None;
    while let Some(r) = records.next_record() {
        match r.map_err(|e| e.in_summary(path))? {
            Record::Schema { header, data } => channels.add_schema(header, data).map_err(bad)?,
            Record::Channel(c) => {
                ids.push(c.id);
                channels.add_channel(c).map_err(bad)?;
            }
            Record::Statistics(s) => stats = Some(s),
            _ => {}
        }
    }
    ids.sort_unstable();
    ids.dedup();
    let channels = ids.into_iter().filter_map(|id| channels.get(id)).collect();
    Ok(Some(Summary { channels, stats }))
}

/// Why reading records stopped: the `mcap` crate's error, a record [`crate::mcap_check`]
/// refused (its number among the records read, from 0), or a panic of the crate's reader (a
/// record running past its chunk's end underflows its chunk arithmetic: 0.26's
/// `linear_reader.rs`, caught and reported as the file's corruption).
enum ReadError {
    Mcap(mcap::McapError),
    Record(u64, RecordError),
    Panic(String),
}

impl ReadError {
    fn in_summary(self, path: &Path) -> BagError {
        match self {
            Self::Mcap(e) => BagError::Summary { path: path.to_owned(), source: Box::new(e) },
            Self::Record(record, source) => BagError::Record {
                path: path.to_owned(),
                section: "summary section",
                record,
                source,
            },
            Self::Panic(message) => {
                BagError::Corrupt { path: path.to_owned(), section: "summary section", message }
            }
        }
    }

    fn in_topic(self, path: &Path, topic: &str, after: u64) -> BagError {
        match self {
            Self::Mcap(e) => BagError::Read {
                path: path.to_owned(),
                topic: topic.to_owned(),
                after,
                source: Box::new(e),
            },
            Self::Record(record, source) => {
                BagError::Record { path: path.to_owned(), section: "data section", record, source }
            }
            Self::Panic(message) => {
                BagError::Corrupt { path: path.to_owned(), section: "data section", message }
            }
        }
    }
}

/// The records of a bag in file order (chunks decompressed into theirs) through the `mcap`
/// crate's linear reader, each checked ([`crate::mcap_check`]) before the crate parses it.
struct Records<R> {
    source: R,
    reader: LinearReader,
    /// Records yielded so far.
    count: u64,
    done: bool,
}

impl<R: Read> Records<R> {
    fn new(source: R, options: LinearReaderOptions) -> Self {
        Self { source, reader: LinearReader::new_with_options(options), count: 0, done: false }
    }

    /// The next record, owned; nothing after the first error.
    fn next_record(&mut self) -> Option<Result<Record<'static>, ReadError>> {
        if self.done {
            return None;
        }
        let r = self.next_inner();
        if !matches!(r, Some(Ok(_))) {
            self.done = true;
        }
        r
    }

    fn next_inner(&mut self) -> Option<Result<Record<'static>, ReadError>> {
        loop {
            let (reader, count) = (&mut self.reader, &mut self.count);
            let step = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                match reader.next_event() {
                    None => Step::End,
                    Some(Err(e)) => Step::Done(Err(ReadError::Mcap(e))),
                    Some(Ok(LinearReadEvent::ReadRequest(need))) => Step::Read(need),
                    Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                        let index = *count;
                        *count += 1;
                        Step::Done(match mcap_check::check(opcode, data) {
                            Err(e) => Err(ReadError::Record(index, e)),
                            Ok(()) => mcap::parse_record(opcode, data)
                                .map(Record::into_owned)
                                .map_err(ReadError::Mcap),
                        })
                    }
                }
            }));
            let need = match step {
                Err(p) => {
                    let text = p
                        .downcast_ref::<&str>()
                        .map(|s| (*s).to_owned())
                        .or_else(|| p.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "a panic".to_owned());
                    return Some(Err(ReadError::Panic(text)));
                }
                Ok(Step::End) => return None,
                Ok(Step::Done(r)) => return Some(r),
                Ok(Step::Read(need)) => need,
            };
            let n = loop {
                match self.source.read(self.reader.insert(need)) {
                    Ok(n) => break n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => return Some(Err(ReadError::Mcap(e.into()))),
                }
            };
            self.reader.notify_read(n);
        }
    }
}

/// One step of the linear reader, owned (taken out of the panic guard).
enum Step {
    Read(usize),
    Done(Result<Record<'static>, ReadError>),
    End,
}

/// The messages of a bag in file order, with their channels (as the `mcap` crate's message
/// reader links them), every record checked first.
struct Messages {
    records: Records<BufReader<File>>,
    channels: mcap::read::ChannelAccumulator<'static>,
    /// Past the data end record: the summary repeats schemas and channels; read on to the end
    /// magic (a truncated file is an error) without taking them again.
    past_data_end: bool,
}

/// One message: its channel and data.
struct Message {
    channel: Arc<mcap::Channel<'static>>,
    data: Vec<u8>,
}

impl Messages {
    fn next_message(&mut self) -> Option<Result<Message, ReadError>> {
        loop {
            let record = match self.records.next_record()? {
                Ok(r) => r,
                Err(e) => return Some(Err(e)),
            };
            if self.past_data_end {
                continue;
            }
            let linked = match record {
                Record::DataEnd(_) => {
                    self.past_data_end = true;
                    Ok(None)
                }
                Record::Schema { header, data } => {
                    self.channels.add_schema(header, data).map(|_| None)
                }
                Record::Channel(c) => self.channels.add_channel(c).map(|_| None),
                Record::Message { header, data } => match self.channels.get(header.channel_id) {
                    Some(channel) => Ok(Some(Message { channel, data: data.into_owned() })),
                    None => {
                        Err(mcap::McapError::UnknownChannel(header.sequence, header.channel_id))
                    }
                },
                _ => Ok(None),
            };
            match linked {
                Ok(Some(m)) => return Some(Ok(m)),
                Ok(None) => {}
                Err(e) => {
                    self.records.done = true;
                    return Some(Err(ReadError::Mcap(e)));
                }
            }
        }
    }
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
                for ch in &s.channels {
                    add(&mut topics, ch, counts.get(&ch.id).copied().unwrap_or(0));
                }
            }
            _ => {
                let mut all = messages(path)?;
                let mut n = 0u64;
                while let Some(m) = all.next_message() {
                    let m = m.map_err(|e| e.in_topic(path, "(any)", n))?;
                    add(&mut topics, &m.channel, 1);
                    n += 1;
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

fn messages(path: &Path) -> Result<Messages, BagError> {
    let f = File::open(path).map_err(|source| BagError::Open { path: path.to_owned(), source })?;
    let options = LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES);
    Ok(Messages {
        records: Records::new(BufReader::with_capacity(1 << 20, f), options),
        channels: mcap::read::ChannelAccumulator::default(),
        past_data_end: false,
    })
}

/// The messages of one topic.
pub struct Frames {
    path: PathBuf,
    topic: String,
    schema: String,
    reader: Messages,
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
            let m = match self.reader.next_message()? {
                Ok(m) => m,
                Err(e) => return Some(Err(e.in_topic(&self.path, &self.topic, self.read))),
            };
            let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
            if m.channel.topic != self.topic || schema != self.schema {
                continue;
            }
            let index = self.read;
            self.read += 1;
            return Some(Ok(BagMessage { index, data: m.data }));
        }
    }
}
