//! The timed stages of the pipeline and their names.

use std::fmt;
use std::str::FromStr;

/// A timed stage of the pipeline.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum Stage {
    /// Image file read and decoded into the frame buffer (ingest).
    Decode = 0,
    /// Frame sample published (ingest).
    FramePublish = 1,
    /// A published frame waiting in the extractor's queue while the extractor was still busy
    /// with an earlier frame: `max(0, extractor idle − frame sent)` (extractor).
    QueueWait = 2,
    /// Frame publish → receipt in another process (extractor), across shared memory, from the
    /// later of "frame sent" and "extractor idle" to "received": the shared-memory hop and, for
    /// a frame that found the extractor idle, its event wake-up. Never includes queueing.
    Transport = 3,
    /// Resize, crop, mean subtraction (extractor).
    Preprocess = 4,
    /// CNN forward pass (extractor).
    Forward = 5,
    /// Descriptor sample published (extractor).
    DescriptorPublish = 6,
    /// Descriptor appended to the map and its file, with its share of the approximate index's
    /// batch insert (mapper).
    IndexInsert = 7,
    /// Loop-closure / query search (mapper).
    Search = 8,
    /// Frame published → loop-closure decision published (mapper): the frame's whole latency,
    /// queue wait included.
    EndToEnd = 9,
    /// Loop test → decision published (mapper): the wait for the sequence matcher's look-ahead
    /// (`mapper.sequence.lookahead` frames), part of the end-to-end latency.
    Lookahead = 10,
}

impl Stage {
    /// Number of stages.
    pub const COUNT: usize = 11;
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; Stage::COUNT] = [
        Stage::Decode,
        Stage::FramePublish,
        Stage::QueueWait,
        Stage::Transport,
        Stage::Preprocess,
        Stage::Forward,
        Stage::DescriptorPublish,
        Stage::IndexInsert,
        Stage::Search,
        Stage::EndToEnd,
        Stage::Lookahead,
    ];

    /// Machine name (`frame_publish`), as in configs and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::FramePublish => "frame_publish",
            Stage::QueueWait => "queue_wait",
            Stage::Transport => "transport",
            Stage::Preprocess => "preprocess",
            Stage::Forward => "forward",
            Stage::DescriptorPublish => "descriptor_publish",
            Stage::IndexInsert => "index_insert",
            Stage::Search => "search",
            Stage::EndToEnd => "end_to_end",
            Stage::Lookahead => "lookahead",
        }
    }

    /// Human name (`frame publish`), as in tables.
    pub fn display_name(self) -> &'static str {
        match self {
            Stage::Decode => "decode",
            Stage::FramePublish => "frame publish",
            Stage::QueueWait => "queue wait",
            Stage::Transport => "transport",
            Stage::Preprocess => "preprocess",
            Stage::Forward => "CNN forward",
            Stage::DescriptorPublish => "descriptor publish",
            Stage::IndexInsert => "index insert",
            Stage::Search => "search",
            Stage::EndToEnd => "end-to-end",
            Stage::Lookahead => "look-ahead wait",
        }
    }

    /// Position in [`Stage::ALL`] (= the `repr(u32)` value).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The stage with this `repr(u32)` value.
    pub fn from_u32(v: u32) -> Option<Stage> {
        Stage::ALL.get(usize::try_from(v).ok()?).copied()
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.display_name())
    }
}

/// A stage name that is not one of [`Stage::ALL`].
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "unknown stage {0:?}; stages are decode, frame_publish, queue_wait, transport, preprocess, forward, descriptor_publish, index_insert, search, end_to_end"
)]
pub struct UnknownStage(pub String);

impl FromStr for Stage {
    type Err = UnknownStage;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Stage::ALL
            .into_iter()
            .find(|st| st.name() == s || st.display_name() == s)
            .ok_or_else(|| UnknownStage(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_names_round_trip() {
        for st in Stage::ALL {
            assert_eq!(st.name().parse::<Stage>(), Ok(st));
            assert_eq!(st.display_name().parse::<Stage>(), Ok(st));
            assert_eq!(Stage::from_u32(st as u32), Some(st));
        }
        assert!("warp".parse::<Stage>().is_err());
        assert_eq!(Stage::from_u32(Stage::COUNT as u32), None);
    }
}
