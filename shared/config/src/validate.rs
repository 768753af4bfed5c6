//! [`Config::validate`]: every value checked, the error naming the key.

use crate::cpu::MAX_CPU;
use crate::{Config, ConfigError, FrameGaps, KeyframeMode, MatcherKind};

/// The config key of a `[mapper.sequence]` setting named by `dejavu_sequence::ParamError`
/// (`mapper.sequence.KEY`). Leaked: made once, for the error that stops the process.
fn sequence_key(key: &str) -> &'static str {
    Box::leak(format!("mapper.sequence.{key}").into_boxed_str())
}

impl Config {
    fn invalid(&self, key: &'static str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { path: self.path.clone(), key, message: message.into() }
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for checked in [self.system.validate(), self.transport.validate()] {
            checked.map_err(|e| self.invalid(e.key, e.message))?;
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
        if s.session_per_folder && ((s.folders.is_empty() && s.manifest.is_none()) || s.repeat) {
            return Err(self.invalid(
                "source.session_per_folder",
                "makes each of `source.folders` (or each traversal of `source.manifest`) a session: only with folders or a manifest, played once (not `loop`)",
            ));
        }
        if s.traversal != crate::TraversalPart::All && s.manifest.is_none() {
            return Err(self.invalid(
                "source.traversal",
                "picks a traversal of a two-run manifest: only with `source.manifest`",
            ));
        }
        if s.traversal != crate::TraversalPart::All && s.session_per_folder {
            return Err(self.invalid(
                "source.traversal",
                "is chosen for each run by `source.session_per_folder = true`: give one of them",
            ));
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
        for (key, v) in [
            ("mapper.graph.effort", Some(mp.graph.effort)),
            ("mapper.graph.candidates", Some(mp.graph.candidates)),
            ("mapper.graph.leading_values", mp.graph.leading_values),
        ] {
            if v == Some(0) {
                return Err(self.invalid(key, "must be >= 1"));
            }
        }
        if let Err(e) = mp.sequence.validate() {
            return Err(self.invalid(sequence_key(e.key), e.to_string()));
        }
        // a decision waits for up to 2 x lookahead frames; a mapper killed meanwhile publishes
        // it after its restart only if the extractor's history sends the frame again
        let waits = 2 * mp.sequence.lookahead;
        if mp.matcher == MatcherKind::Sequence && waits > self.transport.descriptor_history {
            return Err(self.invalid(
                "mapper.sequence.lookahead",
                format!(
                    "{} lets a decision wait {waits} frames, more than transport.descriptor_history                      = {} (a mapper killed meanwhile could not publish it after its restart)",
                    mp.sequence.lookahead, self.transport.descriptor_history
                ),
            ));
        }
        if let Some(Err(e)) = mp.session.as_deref().map(dejavu_index::validate_session_name) {
            return Err(self.invalid("mapper.session", e.to_string()));
        }
        if mp.frame_gaps == FrameGaps::Stamps && mp.keyframes != KeyframeMode::Off {
            return Err(self.invalid(
                "mapper.frame_gaps",
                "\"stamps\" needs mapper.keyframes = \"off\": a keyframe stands for a stretch of \
                 appearance, not a frame period",
            ));
        }
        if let Some(d) = mp.keyframe_distance {
            if !(d.is_finite() && d > 0.0) {
                return Err(self.invalid(
                    "mapper.keyframe_distance",
                    format!("{d} must be a finite distance > 0"),
                ));
            }
            if mp.keyframes == KeyframeMode::Off {
                return Err(self.invalid(
                    "mapper.keyframe_distance",
                    "is set but mapper.keyframes = \"off\" stores every frame: remove one of them",
                ));
            }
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
    use std::path::Path;

    use crate::Config;
    use crate::load::tests::MIN;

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
            ("threshold = 1.0", "keyframe_distance = 0.0", "mapper.keyframe_distance"),
            ("threshold = 1.0", "keyframe_distance = -0.5", "mapper.keyframe_distance"),
            ("threshold = 1.0", "keyframe_distance = nan", "mapper.keyframe_distance"),
            (
                "threshold = 1.0",
                "keyframes = \"off\"\nkeyframe_distance = 0.2",
                "mapper.keyframe_distance",
            ),
            ("threshold = 1.0", "keyframes = \"sometimes\"", "keyframes"),
            ("threshold = 1.0", "threshold = 1.0\nframe_gaps = \"stamps\"", "mapper.frame_gaps"),
            ("threshold = 1.0", "threshold = 1.0\nframe_gaps = \"pts\"", "frame_gaps"),
            ("threshold = 1.0", "threshold = 1.0\nsession = \"a b\"", "mapper.session"),
            ("threshold = 1.0", "threshold = 1.0\nsession = \"\"", "mapper.session"),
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
            ("threshold = 1.0", "[mapper.graph]\neffort = 0", "mapper.graph.effort"),
            ("threshold = 1.0", "[mapper.graph]\ncandidates = 0", "mapper.graph.candidates"),
            (
                "threshold = 1.0",
                "[mapper.graph]\nleading_values = 0",
                "mapper.graph.leading_values",
            ),
            ("threshold = 1.0", "[mapper.graph]\nef = 64", "ef"),
            ("threshold = 1.0", "[mapper.sequence]\nlookahead = 40", "mapper.sequence.lookahead"),
            (
                "threshold = 1.0",
                "[mapper.sequence]\nmin_length = 20000",
                "mapper.sequence.min_length",
            ),
            ("threshold = 1.0", "[mapper.sequence]\nlength = \"ten\"", "length"),
            ("layer = \"pool5\"", "layer = \"fc7\"", "mapper.layer"),
            ("folders = [\"imgs\"]", "folders = []", "source.folders"),
            ("[mapper]", "[model]\nbackend = \"tpu\"\n[mapper]", "backend"),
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
            (
                "folders = [\"imgs\"]",
                "mcap = \"a.mcap\"\nsession_per_folder = true",
                "source.session_per_folder",
            ),
            (
                "folders = [\"imgs\"]",
                "folders = [\"imgs\"]\nloop = true\nsession_per_folder = true",
                "source.session_per_folder",
            ),
            (
                "folders = [\"imgs\"]",
                "folders = [\"imgs\"]\ntraversal = \"query\"",
                "source.traversal",
            ),
            ("folders = [\"imgs\"]", "manifest = \"m.toml\"\ntraversal = \"queries\"", "traversal"),
            (
                "folders = [\"imgs\"]",
                "manifest = \"m.toml\"\ntraversal = \"query\"\nsession_per_folder = true",
                "source.traversal",
            ),
            ("folders = [\"imgs\"]", "gstreamer = \"videotestsrc\"\nfps = 5.0", "source.fps"),
        ] {
            let e = Config::parse(&MIN.replace(from, to), Path::new("a.toml"))
                .expect_err(key)
                .to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
    }
}
