//! What a process needs to open a pipeline's ports: the pipeline's service-name prefix, the
//! iceoryx2 configuration file and the service settings ([`TransportConfig`], the `[transport]`
//! table of the pipeline's config).
//!
//! The `[system]` ([`SystemConfig`]) and `[transport]` tables of a pipeline's config file are
//! defined, defaulted and checked here, once: [`Endpoint::load`] reads only these two tables of
//! the file (a client needs nothing else, and so needs neither the model's nor the map's
//! crates), and dejavu-config's `Config` holds the same two types and checks them with the same
//! [`SystemConfig::validate`] and [`TransportConfig::validate`], so `Config::endpoint` and
//! [`Endpoint::load`] agree on every file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The pipeline a process connects to.
#[derive(Clone, Debug, PartialEq)]
pub struct Endpoint {
    /// Prefix of every service name (`system.prefix`): pipelines with different prefixes never
    /// see each other.
    pub prefix: String,
    /// The iceoryx2 configuration file (`system.iceoryx2_config`), loaded by path.
    pub iceoryx2_config: PathBuf,
    /// The settings of every service (`[transport]`).
    pub transport: TransportConfig,
}

/// Why a pipeline's config file is refused, by [`Endpoint::load`] or by dejavu-config's
/// `Config::load` (its `ConfigError`): every variant names the file, and a bad value its key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    /// The file cannot be read.
    #[error("config {path}: cannot read: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What reading it said.
        source: std::io::Error,
    },
    /// The file is not valid TOML, has an unknown key or a value of the wrong type (the
    /// message names the key), or the config cannot be serialised.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it quotes the offending line).
        message: String,
    },
    /// A value is out of range or contradicts another (`key` names it).
    #[error("config {path}: key `{key}`: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key, as written in the file (`mapper.threshold`).
        key: &'static str,
        /// What is wrong with its value.
        message: String,
    },
}

/// Reads the pipeline config file `path`: its text, and its absolute path (the folder that
/// relative paths inside it are relative to).
pub fn read_config_file(path: &Path) -> Result<(String, PathBuf), ConfigFileError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| ConfigFileError::Read { path: path.to_owned(), source })?;
    let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_owned());
    Ok((text, abs))
}

/// A value of `[system]` or `[transport]` that is out of range or contradicts another.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("key `{key}`: {message}")]
pub struct InvalidValue {
    /// The key, as written in the file (`transport.frame_buffer`).
    pub key: &'static str,
    /// What is wrong with its value.
    pub message: String,
}

fn invalid(key: &'static str, message: impl Into<String>) -> InvalidValue {
    InvalidValue { key, message: message.into() }
}

/// The two tables of a pipeline's config file a process needs to connect; the other tables
/// (`[source]`, `[model]`, `[mapper]`, `[cpu]`) are the services' and are not looked at.
#[derive(Deserialize)]
struct Sections {
    #[serde(default)]
    system: SystemConfig,
    #[serde(default)]
    transport: TransportConfig,
}

impl Endpoint {
    /// The endpoint the `[system]` and `[transport]` tables give (paths as they are).
    pub fn new(system: &SystemConfig, transport: &TransportConfig) -> Self {
        Self {
            prefix: system.prefix.clone(),
            iceoryx2_config: system.iceoryx2_config.clone(),
            transport: transport.clone(),
        }
    }

    /// Reads the `[system]` and `[transport]` tables of the pipeline config file `path`
    /// (absent ones take their defaults, other tables are ignored), checks them and resolves
    /// `system.iceoryx2_config` against the file's folder, as dejavu-config's `Config::load`.
    pub fn load(path: &Path) -> Result<Self, ConfigFileError> {
        let (text, abs) = read_config_file(path)?;
        Self::parse(&text, &abs)
    }

    /// [`Endpoint::load`] of `text` as if read from `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigFileError> {
        let mut s: Sections = toml::from_str(text).map_err(|e| ConfigFileError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        s.system.resolve_paths(path.parent().unwrap_or(Path::new("")));
        let checked = s.system.validate().and_then(|()| s.transport.validate());
        checked.map_err(|InvalidValue { key, message }| ConfigFileError::Invalid {
            path: path.to_owned(),
            key,
            message,
        })?;
        Ok(Self::new(&s.system, &s.transport))
    }
}

/// `system.prefix` where the file gives none.
pub const DEFAULT_PREFIX: &str = "dejavu";

/// The `[system]` table of a pipeline's config: its service names, its iceoryx2 configuration,
/// its logging and the supervisor's restarts.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// Prefix of every service name: pipelines with different prefixes never see each other.
    pub prefix: String,
    /// The iceoryx2 configuration file (loaded explicitly by path; a relative one is relative
    /// to the config file's folder).
    pub iceoryx2_config: PathBuf,
    /// `tracing` filter for the services (RUST_LOG syntax), overridden by `RUST_LOG`.
    pub log: String,
    /// Supervisor: restarts of one service before `dejavu up` gives up.
    pub max_restarts: u32,
    /// Supervisor: first restart delay; doubles on each consecutive crash.
    pub restart_backoff_ms: u64,
    /// Supervisor: the longest restart delay.
    pub restart_backoff_max_ms: u64,
}

impl Default for SystemConfig {
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.into(),
            iceoryx2_config: "iceoryx2.toml".into(),
            log: "info".into(),
            max_restarts: 5,
            restart_backoff_ms: 200,
            restart_backoff_max_ms: 5000,
        }
    }
}

impl SystemConfig {
    /// Makes a relative `iceoryx2_config` relative to `dir` (the config file's folder).
    pub fn resolve_paths(&mut self, dir: &Path) {
        if self.iceoryx2_config.is_relative() {
            self.iceoryx2_config = dir.join(&self.iceoryx2_config);
        }
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        let p = &self.prefix;
        if p.is_empty()
            || p.len() > 100
            || !p.chars().all(|c| c.is_ascii_alphanumeric() || "_-/.".contains(c))
        {
            return Err(invalid(
                "system.prefix",
                format!("'{p}' must be 1-100 characters of [A-Za-z0-9_-/.]"),
            ));
        }
        if self.restart_backoff_ms == 0 || self.restart_backoff_max_ms < self.restart_backoff_ms {
            return Err(invalid(
                "system.restart_backoff_ms",
                "must be > 0 and <= system.restart_backoff_max_ms",
            ));
        }
        Ok(())
    }
}

/// The settings of the pipeline's iceoryx2 services (the `[transport]` table): every process
/// opens its services with the same ones, through [`Ports`](crate::Ports).
#[derive(Clone, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportConfig {
    /// Largest frame a publisher can loan: max_frame_width * max_frame_height * 3 bytes.
    pub max_frame_width: u32,
    /// See `max_frame_width`.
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

impl TransportConfig {
    /// The largest frame payload in bytes (`max_frame_width * max_frame_height * 3`).
    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_width as usize * self.max_frame_height as usize * 3
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        if self.max_frame_width == 0
            || self.max_frame_height == 0
            || self.max_frame_bytes() > 1 << 30
        {
            return Err(invalid(
                "transport.max_frame_width",
                "frame limits must be > 0 and at most 1 GiB per frame",
            ));
        }
        for (key, v) in [
            ("transport.frame_buffer", self.frame_buffer),
            ("transport.descriptor_buffer", self.descriptor_buffer),
            ("transport.max_descriptor_dim", self.max_descriptor_dim),
            ("transport.client_buffer", self.client_buffer),
            ("transport.max_clients", self.max_clients),
        ] {
            if v == 0 {
                return Err(invalid(key, "must be >= 1"));
            }
        }
        if self.descriptor_in_flight == 0
            || self.descriptor_in_flight > self.descriptor_buffer
            || (self.descriptor_history > 0 && self.descriptor_in_flight > self.descriptor_history)
        {
            return Err(invalid(
                "transport.descriptor_in_flight",
                format!(
                    "{} must be 1..=descriptor_buffer and <= descriptor_history",
                    self.descriptor_in_flight
                ),
            ));
        }
        if self.descriptor_history > self.descriptor_buffer
            || self.client_history > self.client_buffer
        {
            return Err(invalid(
                "transport.descriptor_history",
                "a history may not exceed its buffer (descriptor_buffer / client_buffer)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    use super::{ConfigFileError, Endpoint, TransportConfig};

    #[test]
    fn only_system_and_transport_are_read_and_relative_paths_follow_the_file() {
        let text = "[system]\nprefix = \"p1\"\nlog = \"debug\"\n[transport]\nmax_clients = 3\n\
                    [source]\nwhatever = 1\n[future_table]\nx = \"y\"\n";
        let e = Endpoint::parse(text, Path::new("/x/configs/a.toml")).expect("a valid endpoint");
        assert_eq!(e.prefix, "p1");
        assert_eq!(e.iceoryx2_config, PathBuf::from("/x/configs/iceoryx2.toml"));
        assert_eq!(e.transport, TransportConfig { max_clients: 3, ..TransportConfig::default() });
    }

    #[test]
    fn a_malformed_value_is_refused_naming_file_and_key() {
        for (text, key) in [
            ("[transport]\nframe_buffer = \"four\"\n", "frame_buffer"),
            ("[transport]\nframe_buffer = 0\n", "transport.frame_buffer"),
            ("[transport]\nmax_clientz = 4\n", "max_clientz"),
            ("[transport]\ndescriptor_in_flight = 65\n", "transport.descriptor_in_flight"),
            ("[system]\nprefix = \"a b\"\n", "system.prefix"),
            ("[system]\nprefixx = \"p\"\n", "prefixx"),
            ("transport = 3\n", "transport"),
        ] {
            let e = Endpoint::parse(text, Path::new("/x/bad.toml")).expect_err(key);
            let shown = e.to_string();
            assert!(shown.contains("/x/bad.toml") && shown.contains(key), "{key}: {shown}");
            if key.contains('.') {
                assert!(
                    matches!(&e, ConfigFileError::Invalid { key: k, .. } if *k == key),
                    "{key}: {e:?}"
                );
            }
        }
    }

    #[test]
    fn a_missing_file_is_named() {
        let e = Endpoint::load(Path::new("/nonexistent/dejavu.toml")).expect_err("no such file");
        assert!(matches!(e, ConfigFileError::Read { .. }), "{e:?}");
        assert!(e.to_string().contains("/nonexistent/dejavu.toml"), "{e}");
    }
}
