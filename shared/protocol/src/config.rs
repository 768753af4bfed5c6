//! The configuration of a whole pipeline, one TOML file read by every process
//! (`configs/default.toml` documents every key). Unknown keys are rejected by serde
//! (`deny_unknown_fields`), bad values by [`Config::validate`], both naming the key.
//! Relative paths are resolved against the directory of the config file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config {path}: cannot read: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path}: key `{key}`: {message}")]
    Invalid { path: PathBuf, key: &'static str, message: String },
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub system: SystemConfig,
    pub source: SourceConfig,
    #[serde(default)]
    pub model: ModelConfig,
    pub mapper: MapperConfig,
    #[serde(default)]
    pub transport: TransportConfig,
    #[serde(default)]
    pub cpu: CpuConfig,
    /// The file this was read from (empty for [`Config::parse`] without a file).
    #[serde(skip)]
    pub path: PathBuf,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// Prefix of every service name: pipelines with different prefixes never see each other.
    pub prefix: String,
    /// The iceoryx2 configuration file (loaded explicitly by path).
    pub iceoryx2_config: PathBuf,
    /// `tracing` filter for the services (RUST_LOG syntax), overridden by `RUST_LOG`.
    pub log: String,
    /// Supervisor: restarts of one service before `dejavu up` gives up.
    pub max_restarts: u32,
    /// Supervisor: first restart delay; doubles on each consecutive crash.
    pub restart_backoff_ms: u64,
    pub restart_backoff_max_ms: u64,
}

impl Default for SystemConfig {
    fn default() -> Self {
        Self {
            prefix: "dejavu".into(),
            iceoryx2_config: "iceoryx2.toml".into(),
            log: "info".into(),
            max_restarts: 5,
            restart_backoff_ms: 200,
            restart_backoff_max_ms: 5000,
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SourceConfig {
    /// Image folders, read one after the other, each in file-name order (e.g. a reference run
    /// then a query run).
    #[serde(default)]
    pub folders: Vec<PathBuf>,
    /// A dataset manifest (`configs/datasets/*.toml`): its traversal (single-run `images`, or
    /// `reference` then `query`). Exclusive with `folders`.
    #[serde(default)]
    pub manifest: Option<PathBuf>,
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

/// `source.live_policy`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LivePolicy {
    #[default]
    Latest,
    Block,
}

fn default_in_flight() -> u32 {
    2
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// A model name from the registry (`dejavu models`), or a path.
    pub name: String,
    /// Layers whose descriptors the extractor publishes.
    pub layers: Vec<String>,
    /// "cpu", "gpu" (a hardware GPU through wgpu), "auto" (gpu if present, else cpu) or
    /// "software" (wgpu on Mesa lavapipe / llvmpipe: slow, for tests and machines without a GPU).
    pub backend: String,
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
            backend: "cpu".into(),
            threads: 0,
            projection: None,
        }
    }
}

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
    /// Frames just before the query that may not be matched (the same rule as `dejavu eval`).
    pub exclude_window: u64,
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
    /// The sequence matcher's settings (`[mapper.sequence]`; dejavu-sequence `Params`, every key
    /// optional, unknown keys refused).
    #[serde(default)]
    pub sequence: dejavu_sequence::Params,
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

impl MapperConfig {
    /// Frames a restarted mapper replays through the sequence matcher (`replay_frames`, or 25 ×
    /// `sequence.length`).
    pub fn replay_frames(&self) -> u64 {
        self.replay_frames.unwrap_or_else(|| 25 * self.sequence.length as u64)
    }
}

/// The config key of a `[mapper.sequence]` setting named by `dejavu_sequence::ParamError`
/// (`mapper.sequence.KEY`). Leaked: made once, for the error that stops the process.
fn sequence_key(key: &str) -> &'static str {
    Box::leak(format!("mapper.sequence.{key}").into_boxed_str())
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

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportConfig {
    /// Largest frame a publisher can loan: max_frame_width * max_frame_height * 3 bytes.
    pub max_frame_width: u32,
    pub max_frame_height: u32,
    /// Frames a subscriber buffers (the oldest is overwritten when full).
    pub frame_buffer: usize,
    /// Descriptors the mapper buffers.
    pub descriptor_buffer: usize,
    /// Descriptors kept for a late-joining or restarted mapper (it skips seqs it already has).
    pub descriptor_history: usize,
    /// Frames the extractor may have published but the mapper not yet acknowledged before the
    /// extractor waits (back-pressure from the mapper; at most `descriptor_buffer`, and at most
    /// `descriptor_history` so that a restarted mapper is replayed every unacknowledged one).
    pub descriptor_in_flight: usize,
    /// Largest descriptor (f32 values).
    pub max_descriptor_dim: usize,
    /// Closures and acks a client buffers.
    pub client_buffer: usize,
    /// Closures and acks replayed to a newly connected client.
    pub client_history: usize,
    /// Clients (watch, query, stats, tests) connected at once.
    pub max_clients: usize,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            max_frame_width: 1920,
            max_frame_height: 1080,
            frame_buffer: 4,
            descriptor_buffer: 64,
            descriptor_history: 64,
            descriptor_in_flight: 16,
            max_descriptor_dim: 65536,
            client_buffer: 1024,
            client_history: 0,
            max_clients: 16,
        }
    }
}

/// Where each service's threads run (CPU numbers; an empty list leaves them to the kernel), or
/// `split`: the layout derived from the CPUs the process may use ([`CpuConfig::resolved`]).
/// Applied by each service at start (dejavu-sched); `dejavu up` refuses CPUs it may not use.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CpuConfig {
    /// With 2 or more CPUs: ingest and the extractor's main thread on the last one, the
    /// extractor's workers and the mapper on the others (with the lists below empty).
    pub split: bool,
    /// Every thread of the ingest process.
    pub ingest: Vec<usize>,
    /// The extractor's main thread: it waits for frames and runs its share of each forward pass.
    /// On the CPU of `ingest`, a frame's wake-up is a switch on the sender's CPU instead of
    /// waking an idle one (docs/algorithms/pipeline.md, "CPU layout").
    pub extractor: Vec<usize>,
    /// The extractor's other threads (the engine's workers).
    pub extractor_workers: Vec<usize>,
    /// Every thread of the mapper process (its search pool included).
    pub mapper: Vec<usize>,
    /// Scheduler slice requested for the extractor's main thread, in µs (Linux >= 6.12; 0 = the
    /// kernel's default): shorter than the running task's, a woken extractor preempts it at once.
    pub extractor_slice_us: u64,
}

/// The CPUs each service's threads are given (empty: left to the kernel).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CpuLayout {
    pub ingest: Vec<usize>,
    pub extractor: Vec<usize>,
    pub extractor_workers: Vec<usize>,
    pub mapper: Vec<usize>,
}

impl CpuLayout {
    /// Each list with its config key.
    pub fn keyed(&self) -> [(&'static str, &[usize]); 4] {
        [
            ("cpu.ingest", &self.ingest),
            ("cpu.extractor", &self.extractor),
            ("cpu.extractor_workers", &self.extractor_workers),
            ("cpu.mapper", &self.mapper),
        ]
    }
}

impl CpuConfig {
    /// The CPU lists as written.
    pub fn lists(&self) -> CpuLayout {
        CpuLayout {
            ingest: self.ingest.clone(),
            extractor: self.extractor.clone(),
            extractor_workers: self.extractor_workers.clone(),
            mapper: self.mapper.clone(),
        }
    }

    /// The layout for a process that may use `allowed` (sorted CPU numbers): the lists as
    /// given, or with `split` and 2+ CPUs, ingest and the extractor's main thread on the last
    /// CPU and the rest on the others; with one CPU, `split` leaves everything to the kernel.
    pub fn resolved(&self, allowed: &[usize]) -> CpuLayout {
        match (self.split, allowed.split_last()) {
            (true, Some((&last, rest))) if !rest.is_empty() => CpuLayout {
                ingest: vec![last],
                extractor: vec![last],
                extractor_workers: rest.to_vec(),
                mapper: rest.to_vec(),
            },
            (true, _) => CpuLayout::default(),
            (false, _) => self.lists(),
        }
    }
}

/// Largest CPU number a `[cpu]` list may name (the kernel's CPU set size).
pub const MAX_CPU: usize = 1024;

impl TransportConfig {
    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_width as usize * self.max_frame_height as usize * 3
    }
}

impl Config {
    /// Reads, parses and validates `path`; relative paths inside become relative to its folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.to_owned(), source })?;
        let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_owned());
        Self::parse(&text, &abs)
    }

    /// Parses `text` as if read from `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut c: Config = toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: path.to_owned(), message: e.to_string() })?;
        c.path = path.to_owned();
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        fix(&mut c.system.iceoryx2_config);
        c.source.folders.iter_mut().for_each(fix);
        if let Some(m) = c.source.manifest.as_mut() {
            fix(m);
        }
        if let Some(m) = c.source.mcap.as_mut() {
            fix(m);
        }
        fix(&mut c.mapper.map_file);
        if let Some(p) = c.model.projection.as_mut() {
            fix(p);
        }
        c.validate()?;
        Ok(c)
    }

    /// The config as TOML (paths as resolved): what `dejavu up` hands to its services.
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Parse {
            path: self.path.clone(),
            message: format!("cannot serialise: {e}"),
        })
    }

    fn invalid(&self, key: &'static str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { path: self.path.clone(), key, message: message.into() }
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.system.prefix;
        if p.is_empty()
            || p.len() > 100
            || !p.chars().all(|c| c.is_ascii_alphanumeric() || "_-/.".contains(c))
        {
            return Err(self.invalid(
                "system.prefix",
                format!("'{p}' must be 1-100 characters of [A-Za-z0-9_-/.]"),
            ));
        }
        if self.system.restart_backoff_ms == 0
            || self.system.restart_backoff_max_ms < self.system.restart_backoff_ms
        {
            return Err(self.invalid(
                "system.restart_backoff_ms",
                "must be > 0 and <= system.restart_backoff_max_ms",
            ));
        }
        let s = &self.source;
        let given: Vec<&'static str> = [
            ("source.folders", !s.folders.is_empty()),
            ("source.manifest", s.manifest.is_some()),
            ("source.mcap", s.mcap.is_some()),
            ("source.gstreamer", s.gstreamer.is_some()),
        ]
        .into_iter()
        .filter_map(|(k, on)| on.then_some(k))
        .collect();
        match given.as_slice() {
            [] => {
                return Err(self.invalid(
                    "source.folders",
                    "give one of `source.folders`, `source.manifest`, `source.mcap`, `source.gstreamer`",
                ));
            }
            [_] => {}
            [_, second, ..] => {
                return Err(self.invalid(
                    second,
                    format!("give one source, not several ({})", given.join(", ")),
                ));
            }
        }
        if s.topic.is_some() && s.mcap.is_none() {
            return Err(
                self.invalid("source.topic", "is a topic of a bag: only with `source.mcap`")
            );
        }
        if let Some(t) = &s.topic
            && !t.starts_with('/')
        {
            return Err(self.invalid("source.topic", format!("'{t}' must start with '/'")));
        }
        if s.gstreamer.as_deref().is_some_and(|p| p.trim().is_empty()) {
            return Err(self.invalid("source.gstreamer", "the pipeline description is empty"));
        }
        if s.live_policy.is_some() && s.gstreamer.is_none() {
            return Err(
                self.invalid("source.live_policy", "applies to `source.gstreamer` pipelines only")
            );
        }
        if (s.mcap.is_some() || s.gstreamer.is_some()) && s.repeat {
            return Err(self.invalid("source.loop", "a bag or a GStreamer stream plays once"));
        }
        if s.gstreamer.is_some() && s.fps != 0.0 {
            return Err(self.invalid(
                "source.fps",
                "a GStreamer pipeline sets its own rate (add `videorate ! video/x-raw,framerate=N/1`)",
            ));
        }
        if !s.fps.is_finite() || s.fps < 0.0 {
            return Err(self.invalid(
                "source.fps",
                format!("{} must be a number >= 0 (0 = as fast as the pipeline takes)", s.fps),
            ));
        }
        if s.in_flight == 0 {
            return Err(self.invalid("source.in_flight", "must be >= 1"));
        }
        let m = &self.model;
        if m.name.is_empty() {
            return Err(self.invalid("model.name", "must not be empty"));
        }
        if m.layers.is_empty() || m.layers.len() > u16::MAX as usize {
            return Err(self.invalid("model.layers", "give at least one layer"));
        }
        if !["cpu", "gpu", "auto", "software"].contains(&m.backend.as_str()) {
            return Err(self.invalid(
                "model.backend",
                format!("'{}' is not one of cpu, gpu, auto, software", m.backend),
            ));
        }
        let mp = &self.mapper;
        if !m.layers.contains(&mp.layer) {
            return Err(self.invalid(
                "mapper.layer",
                format!("'{}' is not in model.layers {:?}", mp.layer, m.layers),
            ));
        }
        match (mp.matcher, mp.threshold) {
            (_, Some(t)) if !t.is_finite() || t <= 0.0 => {
                return Err(
                    self.invalid("mapper.threshold", format!("{t} must be a finite distance > 0"))
                );
            }
            (MatcherKind::Single, None) => {
                return Err(self.invalid(
                    "mapper.threshold",
                    "matcher = \"single\" needs a distance threshold (or use matcher = \"sequence\", which needs none)",
                ));
            }
            _ => {}
        }
        if let Err(e) = mp.sequence.validate() {
            return Err(self.invalid(sequence_key(e.key), e.to_string()));
        }
        if mp.replay_frames == Some(0) {
            return Err(self.invalid(
                "mapper.replay_frames",
                "must be >= 1 (leave it out for 25 × mapper.sequence.length)",
            ));
        }
        if mp.k_max == 0 {
            return Err(self.invalid("mapper.k_max", "must be >= 1"));
        }
        if mp.search_batch == 0 {
            return Err(self.invalid("mapper.search_batch", "must be >= 1"));
        }
        if mp.max_backlog < mp.search_batch {
            return Err(self.invalid(
                "mapper.max_backlog",
                format!("{} must be >= mapper.search_batch ({})", mp.max_backlog, mp.search_batch),
            ));
        }
        let t = &self.transport;
        if t.max_frame_width == 0 || t.max_frame_height == 0 || t.max_frame_bytes() > 1 << 30 {
            return Err(self.invalid(
                "transport.max_frame_width",
                "frame limits must be > 0 and at most 1 GiB per frame",
            ));
        }
        for (key, v) in [
            ("transport.frame_buffer", t.frame_buffer),
            ("transport.descriptor_buffer", t.descriptor_buffer),
            ("transport.max_descriptor_dim", t.max_descriptor_dim),
            ("transport.client_buffer", t.client_buffer),
            ("transport.max_clients", t.max_clients),
        ] {
            if v == 0 {
                return Err(self.invalid(key, "must be >= 1"));
            }
        }
        if t.descriptor_in_flight == 0
            || t.descriptor_in_flight > t.descriptor_buffer
            || (t.descriptor_history > 0 && t.descriptor_in_flight > t.descriptor_history)
        {
            return Err(self.invalid(
                "transport.descriptor_in_flight",
                format!(
                    "{} must be 1..=descriptor_buffer and <= descriptor_history",
                    t.descriptor_in_flight
                ),
            ));
        }
        if t.descriptor_history > t.descriptor_buffer || t.client_history > t.client_buffer {
            return Err(self.invalid(
                "transport.descriptor_history",
                "a history may not exceed its buffer (descriptor_buffer / client_buffer)",
            ));
        }
        let c = &self.cpu;
        let lists = c.lists();
        for (key, cpus) in lists.keyed() {
            if let Some(bad) = cpus.iter().find(|&&n| n >= MAX_CPU) {
                return Err(
                    self.invalid(key, format!("CPU {bad} is beyond the {MAX_CPU} a set can name"))
                );
            }
        }
        if c.split && lists.keyed().iter().any(|(_, l)| !l.is_empty()) {
            return Err(
                self.invalid("cpu.split", "give either `split = true` or the CPU lists, not both")
            );
        }
        if c.extractor_slice_us != 0 && !(100..=100_000).contains(&c.extractor_slice_us) {
            return Err(self.invalid(
                "cpu.extractor_slice_us",
                format!(
                    "{} must be 0 (the kernel's default) or 100-100000 µs",
                    c.extractor_slice_us
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = r#"
[source]
folders = ["imgs"]
[mapper]
layer = "pool5"
map_file = "run/map.djm"
exclude_window = 10
threshold = 1.0
"#;

    #[test]
    fn minimal_config_resolves_paths() {
        let c = Config::parse(MIN, Path::new("/x/configs/a.toml")).expect("valid");
        let again =
            Config::parse(&c.to_toml().expect("serialises"), Path::new("/elsewhere/b.toml"))
                .expect("round trip");
        assert_eq!(again.mapper.map_file, c.mapper.map_file);
        assert_eq!(c.source.folders, vec![PathBuf::from("/x/configs/imgs")]);
        assert_eq!(c.mapper.map_file, PathBuf::from("/x/configs/run/map.djm"));
        assert_eq!(c.system.iceoryx2_config, PathBuf::from("/x/configs/iceoryx2.toml"));
        assert_eq!(c.system.prefix, "dejavu");
    }

    #[test]
    fn the_cpu_layout_is_optional_and_round_trips() {
        let c = Config::parse(MIN, Path::new("a.toml")).expect("valid");
        assert!(c.cpu.ingest.is_empty() && c.cpu.extractor_slice_us == 0, "no layout unless asked");
        let text = format!(
            "[cpu]\ningest = [1]\nextractor = [1]\nextractor_workers = [0]\nmapper = [0]\nextractor_slice_us = 100\n{MIN}"
        );
        let c = Config::parse(&text, Path::new("a.toml")).expect("valid");
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(
            (again.cpu.ingest, again.cpu.extractor, again.cpu.extractor_workers, again.cpu.mapper),
            (vec![1], vec![1], vec![0], vec![0])
        );
        assert_eq!(again.cpu.extractor_slice_us, 100);
    }

    #[test]
    fn split_puts_ingest_and_the_receiver_on_the_last_cpu() {
        let split = CpuConfig { split: true, ..CpuConfig::default() };
        let l = split.resolved(&[0, 1]);
        assert_eq!(
            (l.ingest, l.extractor, l.extractor_workers, l.mapper),
            (vec![1], vec![1], vec![0], vec![0])
        );
        let l = split.resolved(&[2, 3, 5, 7]);
        assert_eq!(
            (l.ingest, l.extractor, l.extractor_workers.clone(), l.mapper),
            (vec![7], vec![7], vec![2, 3, 5], vec![2, 3, 5])
        );
        assert_eq!(split.resolved(&[0]), CpuLayout::default(), "one CPU: nothing to split");
        let lists = CpuConfig { mapper: vec![3], ..CpuConfig::default() };
        assert_eq!(lists.resolved(&[0, 1]).mapper, vec![3], "the lists as given");
        assert_eq!(
            CpuConfig::default().resolved(&[0, 1]),
            CpuLayout::default(),
            "no layout unless asked"
        );
    }

    #[test]
    fn the_shipped_configs_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in ["default.toml", "lip6.toml", "gardens-point.toml"] {
            let c = Config::load(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
            // A layout that runs on any machine: derived from its CPUs, not numbers of one machine.
            assert!(
                c.cpu.split && c.cpu.ingest.is_empty() && c.cpu.mapper.is_empty(),
                "{name}: the split layout"
            );
        }
    }

    #[test]
    fn the_documented_sequence_defaults_are_the_matchers() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/default.toml");
        let text = std::fs::read_to_string(&path).expect("configs/default.toml");
        let Some((_, section)) = text.split_once("[mapper.sequence]\n") else {
            panic!("configs/default.toml documents [mapper.sequence]")
        };
        let end = section.find("\n[").unwrap_or(section.len());
        // "# key = value   # what it is": the commented defaults, as TOML
        let doc: String = section[..end]
            .lines()
            .filter_map(|l| l.strip_prefix("# "))
            .filter_map(|l| l.split_once(" #").map(|(kv, _)| format!("{}\n", kv.trim())))
            .collect();
        let documented: dejavu_sequence::Params = toml::from_str(&doc).expect("documented keys");
        assert_eq!(documented, dejavu_sequence::Params::default(), "documented:\n{doc}");
        let keys = toml::to_string(&dejavu_sequence::Params::default()).expect("serialises");
        assert_eq!(doc.lines().count(), keys.lines().count(), "every key documented:\n{doc}");
        let c = Config::load(&path).expect("valid");
        assert!(text.contains(&format!("# replay_frames = {}", c.mapper.replay_frames())));
        assert_eq!((c.mapper.matcher, c.mapper.threshold), (MatcherKind::Sequence, None));
    }

    #[test]
    fn bag_and_gstreamer_sources_parse() {
        let bag = MIN.replace("folders = [\"imgs\"]", "mcap = \"run.mcap\"\ntopic = \"/cam\"");
        let c = Config::parse(&bag, Path::new("/x/a.toml")).expect("valid");
        assert_eq!(c.source.mcap, Some(PathBuf::from("/x/run.mcap")));
        assert_eq!(c.source.topic.as_deref(), Some("/cam"));
        let gst = MIN.replace(
            "folders = [\"imgs\"]",
            "gstreamer = \"videotestsrc ! videoconvert\"\nlive_policy = \"block\"",
        );
        let c = Config::parse(&gst, Path::new("a.toml")).expect("valid");
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(again.source.live_policy, Some(LivePolicy::Block));
        assert_eq!(again.source.gstreamer.as_deref(), Some("videotestsrc ! videoconvert"));
    }

    #[test]
    fn the_sequence_matcher_is_the_default_and_round_trips() {
        let text = MIN.replace("threshold = 1.0", "[mapper.sequence]\nlength = 7");
        let c = Config::parse(&text, Path::new("a.toml")).expect("valid");
        assert_eq!((c.mapper.matcher, c.mapper.threshold), (MatcherKind::Sequence, None));
        assert_eq!(c.mapper.sequence.length, 7);
        assert_eq!(c.mapper.sequence.min_null, dejavu_sequence::Params::default().min_null);
        assert_eq!(c.mapper.replay_frames(), 175);
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(again.mapper.sequence, c.mapper.sequence);
        assert_eq!(again.mapper.threshold, None);
        let single = MIN.replace("threshold = 1.0", "matcher = \"single\"\nthreshold = 0.7");
        let c = Config::parse(&single, Path::new("a.toml")).expect("valid");
        assert_eq!((c.mapper.matcher, c.mapper.threshold), (MatcherKind::Single, Some(0.7)));
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(
            (again.mapper.matcher, again.mapper.threshold),
            (MatcherKind::Single, Some(0.7))
        );
    }

    #[test]
    fn unknown_key_is_named() {
        let text = MIN.replace("threshold = 1.0", "threshold = 1.0\nthreshhold = 2");
        let e = Config::parse(&text, Path::new("a.toml")).expect_err("unknown key").to_string();
        assert!(e.contains("threshhold"), "{e}");
    }

    #[test]
    fn bad_values_are_named() {
        for (from, to, key) in [
            ("threshold = 1.0", "threshold = -1.0", "mapper.threshold"),
            ("threshold = 1.0", "matcher = \"single\"", "mapper.threshold"),
            ("threshold = 1.0", "matcher = \"seqslam\"", "matcher"),
            ("threshold = 1.0", "replay_frames = 0", "mapper.replay_frames"),
            ("threshold = 1.0", "[mapper.sequence]\nlength = 0", "mapper.sequence.length"),
            (
                "threshold = 1.0",
                "[mapper.sequence]\nmax_velocity = 99",
                "mapper.sequence.max_velocity",
            ),
            (
                "threshold = 1.0",
                "[mapper.sequence]\nmin_confidence = 1.5",
                "mapper.sequence.min_confidence",
            ),
            ("threshold = 1.0", "[mapper.sequence]\nmin_null = 1", "mapper.sequence.min_null"),
            ("threshold = 1.0", "[mapper.sequence]\nlenght = 5", "lenght"),
            ("threshold = 1.0", "[mapper.sequence]\nlength = \"ten\"", "length"),
            ("layer = \"pool5\"", "layer = \"fc7\"", "mapper.layer"),
            ("folders = [\"imgs\"]", "folders = []", "source.folders"),
            ("[mapper]", "[model]\nbackend = \"tpu\"\n[mapper]", "model.backend"),
            ("[source]", "[transport]\nframe_buffer = 0\n[source]", "transport.frame_buffer"),
            ("threshold = 1.0", "threshold = 1.0\nflush = \"sometimes\"", "flush"),
            ("threshold = 1.0", "threshold = 1.0\nindex = \"hnsw\"", "index"),
            ("threshold = 1.0", "threshold = 1.0\ncodes = \"int4\"", "codes"),
            ("threshold = 1.0", "threshold = 1.0\nsearch_batch = 0", "mapper.search_batch"),
            (
                "threshold = 1.0",
                "threshold = 1.0\nsearch_batch = 8\nmax_backlog = 4",
                "mapper.max_backlog",
            ),
            ("[source]", "[cpu]\ningest = [1, 4096]\n[source]", "cpu.ingest"),
            ("[source]", "[cpu]\nextractor_slice_us = 50\n[source]", "cpu.extractor_slice_us"),
            ("[source]", "[cpu]\nextractor = [-1]\n[source]", "extractor"),
            ("[source]", "[cpu]\nsplit = true\nmapper = [0]\n[source]", "cpu.split"),
            ("folders = [\"imgs\"]", "folders = [\"imgs\"]\nmcap = \"a.mcap\"", "source.mcap"),
            (
                "folders = [\"imgs\"]",
                "gstreamer = \"videotestsrc\"\nmcap = \"a.mcap\"",
                "source.gstreamer",
            ),
            ("folders = [\"imgs\"]", "mcap = \"a.mcap\"\ntopic = \"camera\"", "source.topic"),
            ("folders = [\"imgs\"]", "folders = [\"imgs\"]\ntopic = \"/camera\"", "source.topic"),
            ("folders = [\"imgs\"]", "gstreamer = \" \"", "source.gstreamer"),
            (
                "folders = [\"imgs\"]",
                "gstreamer = \"videotestsrc\"\nlive_policy = \"newest\"",
                "live_policy",
            ),
            (
                "folders = [\"imgs\"]",
                "folders = [\"imgs\"]\nlive_policy = \"block\"",
                "source.live_policy",
            ),
            ("folders = [\"imgs\"]", "mcap = \"a.mcap\"\nloop = true", "source.loop"),
            ("folders = [\"imgs\"]", "gstreamer = \"videotestsrc\"\nfps = 5.0", "source.fps"),
        ] {
            let e = Config::parse(&MIN.replace(from, to), Path::new("a.toml"))
                .expect_err(key)
                .to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
    }
}
