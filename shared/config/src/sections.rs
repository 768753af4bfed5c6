//! The sections of a pipeline config, one struct per TOML table, with their defaults.

use std::path::PathBuf;

use dejavu_protocol::{SystemConfig, TransportConfig};
use serde::{Deserialize, Serialize};

use crate::Backend;
use crate::cpu::CpuConfig;

/// A whole pipeline's configuration: one TOML file, one field per table.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// `[system]`: names, logging, the supervisor's restarts.
    #[serde(default)]
    pub system: SystemConfig,
    /// `[source]`: where the frames come from.
    pub source: SourceConfig,
    /// `[model]`: the network, its layers and its backend.
    #[serde(default)]
    pub model: ModelConfig,
    /// `[mapper]`: the map and the loop-closure decision.
    pub mapper: MapperConfig,
    /// `[transport]`: the iceoryx2 service settings.
    #[serde(default)]
    pub transport: TransportConfig,
    /// `[cpu]`: where each service's threads run.
    #[serde(default)]
    pub cpu: CpuConfig,
    /// The file this was read from (empty for [`Config::parse`] without a file).
    #[serde(skip)]
    pub path: PathBuf,
}

/// `[source]`: exactly one of `folders`, `manifest`, `mcap`, `gstreamer`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SourceConfig {
    /// Image folders, read one after the other, each in file-name order (e.g. a reference run
    /// then a query run).
    #[serde(default)]
    pub folders: Vec<PathBuf>,
    /// Each folder of `folders`, or each traversal of a two-run `manifest` (its reference,
    /// then its query), is a traversal of its own, stored as a map session of its own: `dejavu
    /// up` runs the pipeline over one at a time, in order, each run in the session
    /// `<session>.<folder name>` (docs/MAPFILE.md, Sessions), so the exclusion window applies
    /// within a run and every frame of a later run is judged against the whole of the earlier
    /// ones. A traversal whose session the map already holds, not as its newest, is skipped (it
    /// was stored in full). Default false: the folders (the manifest's traversals) are one
    /// stream.
    #[serde(default)]
    pub session_per_folder: bool,
    /// A dataset manifest (`configs/datasets/*.toml`): its traversal (single-run `images`, or
    /// `reference` then `query`). Exclusive with `folders`.
    #[serde(default)]
    pub manifest: Option<PathBuf>,
    /// With a two-run `manifest`: which of its traversals ingest plays ("all", the default:
    /// the reference then the query; "reference"; "query"). `dejavu up` sets it for each run
    /// of `session_per_folder`.
    #[serde(default)]
    pub traversal: TraversalPart,
    /// Frames per second; 0 = as fast as the pipeline takes them (back-pressure).
    #[serde(default)]
    pub fps: f64,
    /// Start again from the first image when the last was sent (never ends).
    #[serde(default, rename = "loop")]
    pub repeat: bool,
    /// Stop before seq `max_frames` (0 = no limit). A frame's seq is its traversal position,
    /// `pass * images + index`, so this is "the first max_frames positions" (an unreadable image
    /// uses its seq without a frame).
    #[serde(default)]
    pub max_frames: u64,
    /// Frames published but not yet consumed by the extractor before ingest waits.
    #[serde(default = "default_in_flight")]
    pub in_flight: u32,
    /// A ROS 2 bag (MCAP file): the `sensor_msgs/msg/Image` or `CompressedImage` messages of
    /// `topic`, in file order; each message's header stamp is its frame's stamp.
    #[serde(default)]
    pub mcap: Option<PathBuf>,
    /// The bag's image topic (with `mcap`; absent: the bag's only image topic).
    #[serde(default)]
    pub topic: Option<String>,
    /// A GStreamer pipeline description; dejavu appends an appsink taking RGB or GRAY8
    /// (end it with `videoconvert`). Needs dejavu-ingest built with `--features gstreamer`.
    #[serde(default)]
    pub gstreamer: Option<String>,
    /// With `gstreamer`, what a live source does when the extractor lags: "latest" (default:
    /// keep only the newest frame, the replaced ones counted as dropped) or "block" (wait for
    /// the extractor). A non-live pipeline (a file) always waits.
    #[serde(default)]
    pub live_policy: Option<LivePolicy>,
}

/// `source.traversal`: the part of a two-run manifest played.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TraversalPart {
    /// The whole manifest: the reference traversal, then the query traversal.
    #[default]
    All,
    /// The reference traversal only.
    Reference,
    /// The query traversal only.
    Query,
}

impl TraversalPart {
    /// The config value.
    pub fn name(self) -> &'static str {
        match self {
            Self::All => "all",
            Self::Reference => "reference",
            Self::Query => "query",
        }
    }
}

/// `source.live_policy`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LivePolicy {
    /// Keep only the newest frame; the replaced ones are counted as dropped.
    #[default]
    Latest,
    /// Wait for the extractor.
    Block,
}

fn default_in_flight() -> u32 {
    2
}

/// `[model]`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// A model name from the registry (`dejavu models`), or a path.
    pub name: String,
    /// Layers whose descriptors the extractor publishes.
    pub layers: Vec<String>,
    /// Which backend runs the network: "cpu", "gpu" (a hardware GPU through wgpu), "auto" (gpu
    /// if present, else cpu) or "software" (wgpu on Mesa lavapipe / llvmpipe: slow, for tests and
    /// machines without a GPU); any other value is refused.
    pub backend: Backend,
    /// CPU threads (0 = all cores).
    pub threads: usize,
    /// A compact-descriptor projection (`dejavu train-projection`, docs/algorithms/projection.md)
    /// applied by the extractor to the layer it names, which must be one of `layers`: that
    /// layer's descriptors then carry its D values. Checked against the model and layer at
    /// the extractor's start.
    pub projection: Option<PathBuf>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            name: "squeezenet".into(),
            layers: vec!["pool5".into()],
            backend: Backend::Cpu,
            threads: 0,
            projection: None,
        }
    }
}

/// `[mapper]` (and `[mapper.sequence]`).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MapperConfig {
    /// The layer stored in the map and used for loop closure (one of `model.layers`).
    pub layer: String,
    /// The durable map file (created when absent, reloaded on restart).
    pub map_file: PathBuf,
    /// Flush (fsync) policy of the map file: "every_record", "every_n:N", "interval:MSms" or
    /// "never" (dejavu-index `FlushPolicy`; guarantees in docs/MAPFILE.md).
    #[serde(default = "default_flush")]
    pub flush: dejavu_index::FlushPolicy,
    /// Which search answers the map's queries: "exact" (every answer the true nearest),
    /// "approximate" (an HNSW graph, candidates re-ranked exactly, saved beside the map file as
    /// `<map_file>.index`) or "auto" (exact below dejavu-index `AUTO_MIN_PLACES` places or
    /// above `AUTO_MAX_DIM` values, approximate beyond). docs/algorithms/search.md.
    #[serde(default)]
    pub index: dejavu_index::IndexKind,
    /// The approximate index's graph (`[mapper.graph]`), when `index` searches approximately.
    #[serde(default)]
    pub graph: GraphConfig,
    /// Precision of the stored descriptor values: "f32" or "f16" (half the memory and disk;
    /// distances computed exactly on the stored codes). Only for a new map file: an existing
    /// one keeps its own, and one of another precision is refused naming the file.
    #[serde(default)]
    pub codes: dejavu_index::Precision,
    /// Identity of the projection the descriptors are made with (e.g. the projection file's
    /// content id), recorded in a new map file's header; a map file recording another is
    /// refused naming the file. Absent: the layer's raw output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub projection: Option<String>,
    /// Frames just before the query that may not be matched (the same rule as `dejavu eval`),
    /// within the query's own session: a place of another session is always a candidate.
    pub exclude_window: u64,
    /// The map session the mapper stores this run's frames in (docs/MAPFILE.md, Sessions): the
    /// map's newest session when it has this name (a restart continues it), else a new one; the
    /// name of an older map session is refused. Absent: the map's newest session, or a new one
    /// named `unnamed` in a map that has none. `dejavu up` sets it (`--session`, default the start
    /// time in UTC). 1-64 bytes of ASCII letters, digits and `-_.:+@`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<String>,
    /// Which rule decides loop closures: "sequence" (the online sequence matcher, decisions
    /// calibrated on the map itself; `[mapper.sequence]`) or "single" (a frame's nearest
    /// neighbour under `threshold`).
    #[serde(default)]
    pub matcher: MatcherKind,
    /// `matcher = "single"` only: a nearest neighbour at this Euclidean distance or closer is
    /// a loop closure. The sequence matcher needs no threshold (and ignores this one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f32>,
    /// `matcher = "sequence"`: frames at the end of the map a restarted mapper replays through
    /// the matcher before it serves, to rebuild the matcher's state (absent: 25 ×
    /// `sequence.length`, after which the state before the replay weighs e^-25; the whole map
    /// when it is shorter, which rebuilds the state exactly).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_frames: Option<u64>,
    /// `matcher = "sequence"`: which implementation runs: "dense" (every place of the map
    /// every frame, O(map) per frame), "sparse" (each frame's 32 nearest places from the
    /// map's index, line hypotheses re-scored exactly on the stored codes and a sample of the
    /// map as the null: a per-frame cost and state bounded whatever the map's size;
    /// docs/algorithms/sequence.md, "At a million places") or "auto" (dense below
    /// dejavu-sequence `AUTO_SPARSE_FROM` = 100 000 places, sparse from there).
    #[serde(default)]
    pub sequence_matcher: SequenceMatcherKind,
    /// Largest k a query may ask for.
    #[serde(default = "default_k_max")]
    pub k_max: u32,
    /// Threads of the map search (0 = all cores). The search over the whole map runs for every
    /// frame; on a small machine one thread leaves the other cores to the CNN.
    #[serde(default)]
    pub threads: usize,
    /// Stored frames tested for loops in one pass over the map (at most). A pass reads the map
    /// once for the whole batch (4 frames cost ~2.2 single ones at 1000 × 50176); between passes
    /// the mapper stores and acks newly arrived descriptors and answers queries, so a backlog
    /// delays neither (docs/algorithms/pipeline.md). Larger: fewer, longer passes, which acks and
    /// queries wait for.
    #[serde(default = "default_search_batch")]
    pub search_batch: usize,
    /// Stored frames whose loop test has not run yet before the mapper stops taking
    /// descriptors (they then wait in its queue, unacknowledged, and the extractor's
    /// `transport.descriptor_in_flight` window stops it): bounds how late a closure can be.
    #[serde(default = "default_max_backlog")]
    pub max_backlog: usize,
    /// Which frames become places (docs/algorithms/keyframes.md): "auto" (a frame is stored
    /// when its distance to the last stored place reaches 0.25 × the median recent step between
    /// stored places: a robot that stands still adds nothing, a moving camera stores every
    /// frame) or "off" (every frame is stored). Every frame is loop-tested either way; one not
    /// stored is acknowledged with `ACK_NOT_STORED`.
    #[serde(default)]
    pub keyframes: KeyframeMode,
    /// `keyframes = "auto"` only: a fixed distance to the last stored place from which a frame
    /// is stored, in place of the rule's own (a finite distance > 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keyframe_distance: Option<f64>,
    /// Whether the sequence matcher is told the frames dropped before each stored frame:
    /// "off" (every frame is the next one) or "stamps" (from the gaps between the stored frames'
    /// timestamps, for a source whose stamps are capture times: a bag, a video; needs
    /// `keyframes = "off"`; docs/algorithms/sequence.md, "Frames known to be dropped").
    #[serde(default)]
    pub frame_gaps: FrameGaps,
    /// The sequence matcher's settings (`[mapper.sequence]`; dejavu-sequence `Params`, every key
    /// optional, unknown keys refused).
    #[serde(default)]
    pub sequence: dejavu_sequence::Params,
}

/// `[mapper.graph]`: how the approximate index's graph searches and what it holds
/// (dejavu-index `AnnParams`; docs/algorithms/search.md). Every key optional, unknown keys refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Candidate list of a graph search (HNSW `ef`): recall against query time, no rebuild.
    pub effort: usize,
    /// Candidates taken from the graph and re-ranked exactly on the stored values, per query.
    pub candidates: usize,
    /// The graph holds each place's first N values only (absent, or N at least the places'
    /// values: all of them); its candidates are re-ranked on all of them. For a PCA projection
    /// without whitening (values ordered by variance) 128 of 256 about halves the query time at
    /// equal recall at 10^6 places; for whitened (nearly isotropic) values it loses recall
    /// (docs/algorithms/search.md, "The graph's values"). Another value than the saved graph's
    /// rebuilds it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub leading_values: Option<usize>,
}

impl Default for GraphConfig {
    fn default() -> Self {
        let p = dejavu_index::AnnParams::default();
        Self { effort: p.expansion_search, candidates: p.candidates, leading_values: None }
    }
}

impl GraphConfig {
    /// The graph's parameters: these keys over dejavu-index's defaults.
    pub fn params(&self) -> dejavu_index::AnnParams {
        dejavu_index::AnnParams {
            expansion_search: self.effort,
            candidates: self.candidates,
            leading_values: self.leading_values,
            ..dejavu_index::AnnParams::default()
        }
    }
}

/// `mapper.frame_gaps`: where the sequence matcher's frames elapsed come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameGaps {
    /// Every stored frame comes one frame after the last.
    #[default]
    Off,
    /// From the stored frames' timestamps: each gap in periods of the session's recent frames.
    Stamps,
}

/// `mapper.matcher`: the loop-closure rule.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MatcherKind {
    /// The online sequence matcher (dejavu-sequence).
    #[default]
    Sequence,
    /// The nearest earlier frame under `mapper.threshold`.
    Single,
}

/// `mapper.sequence_matcher`: the sequence matcher's implementation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SequenceMatcherKind {
    /// `SequenceMatcher`: the map's every place every frame.
    Dense,
    /// `SparseMatcher`: the index's candidates and a sample of the map.
    Sparse,
    /// Dense while the map holds fewer than dejavu-sequence `AUTO_SPARSE_FROM` places, sparse
    /// from then on (the switch is made once, between two frames).
    #[default]
    Auto,
}

/// `mapper.keyframes`: whether the mapper stores only keyframes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KeyframeMode {
    /// A frame is stored when it differs enough from the last stored place.
    #[default]
    Auto,
    /// Every frame is stored.
    Off,
}

impl MapperConfig {
    /// The keyframe rule of `keyframes` and `keyframe_distance`.
    pub fn keyframe_rule(&self) -> dejavu_sequence::KeyframeRule {
        use dejavu_sequence::KeyframeRule;
        match (self.keyframes, self.keyframe_distance) {
            (KeyframeMode::Off, _) => KeyframeRule::Off,
            (KeyframeMode::Auto, Some(d)) => KeyframeRule::Distance(d),
            (KeyframeMode::Auto, None) => KeyframeRule::Auto,
        }
    }

    /// Frames a restarted mapper replays through the sequence matcher (`replay_frames`, or 25 ×
    /// `sequence.length`).
    pub fn replay_frames(&self) -> u64 {
        self.replay_frames.unwrap_or_else(|| 25 * self.sequence.length as u64)
    }
}

fn default_search_batch() -> usize {
    4
}
fn default_max_backlog() -> usize {
    16
}
fn default_flush() -> dejavu_index::FlushPolicy {
    dejavu_index::FlushPolicy::EveryRecord
}
fn default_k_max() -> u32 {
    64
}
