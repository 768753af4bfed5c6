//! Reading a config file: parse, resolve relative paths against the file's folder, validate;
//! and writing it back as TOML.

use std::path::{Path, PathBuf};

use dejavu_protocol::Endpoint;

use crate::{Config, ConfigError};

impl Config {
    /// Reads, parses and validates `path`; relative paths inside become relative to its folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let (text, abs) = dejavu_protocol::read_config_file(path)?;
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
        c.system.resolve_paths(&base);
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

    /// The pipeline this config's processes connect to: `system.prefix`,
    /// `system.iceoryx2_config` and `[transport]`, what `Endpoint::load` of the file gives.
    pub fn endpoint(&self) -> Endpoint {
        Endpoint::new(&self.system, &self.transport)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::path::{Path, PathBuf};

    use crate::{Config, LivePolicy, MatcherKind};

    /// A minimal valid config (single-frame matcher with a threshold).
    pub(crate) const MIN: &str = r#"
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
    fn the_shipped_configs_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in ["default.toml", "lip6.toml", "gardens-point.toml"] {
            let c = Config::load(&dir.join(name)).expect("a shipped config is valid");
            // A layout that runs on any machine: derived from its CPUs, not numbers of one machine.
            assert!(
                c.cpu.split && c.cpu.ingest.is_empty() && c.cpu.mapper.is_empty(),
                "{name}: the split layout"
            );
        }
    }

    #[test]
    fn the_default_config_states_the_transport_defaults_and_gives_its_endpoint() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/default.toml");
        let c = Config::load(&path).expect("valid");
        // the protocol's benchmark opens its ports with the defaults, as this file's
        assert_eq!(c.transport, dejavu_protocol::TransportConfig::default());
        let e = c.endpoint();
        assert_eq!((e.prefix.as_str(), &e.transport), ("dejavu", &c.transport));
        assert!(
            e.iceoryx2_config.ends_with("configs/iceoryx2.toml") && e.iceoryx2_config.is_absolute()
        );
    }

    #[test]
    fn a_client_reads_the_same_endpoint_from_every_shipped_config() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).expect("configs/ lists") {
            let path = entry.expect("configs/ lists").path();
            if path.extension().is_none_or(|x| x != "toml") || path.ends_with("iceoryx2.toml") {
                continue;
            }
            let c = Config::load(&path).expect("a shipped config is valid");
            let e = dejavu_protocol::Endpoint::load(&path).expect("its endpoint loads");
            assert_eq!(e, c.endpoint(), "{}", path.display());
            seen += 1;
        }
        assert!(seen >= 3, "default.toml, lip6.toml and gardens-point.toml at least: {seen}");
    }

    #[test]
    fn a_config_and_an_endpoint_refuse_the_same_transport_value_naming_it() {
        let text = MIN.replace("[source]", "[transport]\nclient_history = 2000\n[source]");
        let c = Config::parse(&text, Path::new("a.toml")).expect_err("history past its buffer");
        let e = dejavu_protocol::Endpoint::parse(&text, Path::new("a.toml"))
            .expect_err("history past its buffer");
        assert!(c.to_string().contains("transport.descriptor_history"), "{c}");
        assert_eq!(c.to_string(), e.to_string());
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
        // and [mapper.graph]'s, its example of leading_values aside
        let graph = crate::GraphConfig::default();
        for (key, v) in [("effort", graph.effort), ("candidates", graph.candidates)] {
            assert!(text.contains(&format!("# {key} = {v} ")), "[mapper.graph] {key} = {v}");
        }
        assert!(graph.leading_values.is_none() && text.contains("# leading_values = "));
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
    fn the_sequence_matchers_implementation_is_auto_unless_one_is_named() {
        let c = Config::parse(MIN, Path::new("a.toml")).expect("valid");
        assert_eq!(c.mapper.sequence_matcher, crate::SequenceMatcherKind::Auto);
        let text = MIN.replace("threshold = 1.0", "sequence_matcher = \"dense\"");
        let c = Config::parse(&text, Path::new("a.toml")).expect("valid");
        assert_eq!(c.mapper.sequence_matcher, crate::SequenceMatcherKind::Dense);
        let text = MIN.replace("threshold = 1.0", "sequence_matcher = \"sparse\"");
        let c = Config::parse(&text, Path::new("a.toml")).expect("valid");
        assert_eq!(c.mapper.sequence_matcher, crate::SequenceMatcherKind::Sparse);
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(again.mapper.sequence_matcher, crate::SequenceMatcherKind::Sparse);
        let bad = MIN.replace("threshold = 1.0", "sequence_matcher = \"fast\"");
        let e = Config::parse(&bad, Path::new("a.toml")).expect_err("refused").to_string();
        assert!(e.contains("sequence_matcher") && e.contains("a.toml"), "{e}");
    }

    #[test]
    fn the_graph_keys_set_the_index_parameters_over_its_defaults_and_round_trip() {
        let c = Config::parse(MIN, Path::new("a.toml")).expect("valid");
        assert_eq!(c.mapper.graph.params(), dejavu_index::AnnParams::default());
        let text = MIN.replace(
            "threshold = 1.0",
            "threshold = 1.0\n[mapper.graph]\neffort = 512\nleading_values = 128",
        );
        let c = Config::parse(&text, Path::new("a.toml")).expect("valid");
        let p = c.mapper.graph.params();
        assert_eq!((p.expansion_search, p.candidates, p.leading_values), (512, 64, Some(128)));
        assert_eq!(p.connectivity, dejavu_index::AnnParams::default().connectivity);
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(again.mapper.graph, c.mapper.graph);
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
}
