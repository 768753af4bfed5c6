//! # dejavu-config
//!
//! The configuration of a whole pipeline, one TOML file read by every process
//! (`configs/default.toml` documents every key). Unknown keys are rejected by serde
//! (`deny_unknown_fields`), bad values by [`Config::validate`], both naming the key.
//! Relative paths are resolved against the directory of the config file.
//!
//! * [`sections`]: [`Config`] and one struct per table (`[source]`, `[model]`, `[mapper]`;
//!   `[system]` and `[transport]` are dejavu-protocol's [`SystemConfig`] and
//!   [`TransportConfig`], which a client reads alone with `Endpoint::load`);
//! * [`Backend`]: `model.backend`, one enum for the file, the command line (`clap` feature)
//!   and the services;
//! * [`cpu`]: the `[cpu]` table and the layout policy ([`CpuConfig::resolved`]);
//! * [`Config::load`] / [`Config::parse`] / [`Config::to_toml`], and [`Config::endpoint`], the
//!   [`Endpoint`](dejavu_protocol::Endpoint) the pipeline's ports are opened with;
//! * [`Config::validate`]: every value checked, the error ([`ConfigError`]) naming the key.

#![warn(missing_docs)]

mod backend;
pub mod cpu;
mod load;
pub mod sections;
mod validate;

pub use backend::{Backend, UnknownBackend};
pub use cpu::{CpuConfig, CpuLayout, MAX_CPU};
/// Why a config file was refused: every variant names the file, and a bad value its key (the
/// protocol's, which a client reading only `[system]` and `[transport]` gets too).
pub use dejavu_protocol::ConfigFileError as ConfigError;
pub use dejavu_protocol::{SystemConfig, TransportConfig};
pub use sections::{
    Config, FrameGaps, GraphConfig, KeyframeMode, LivePolicy, MapperConfig, MatcherKind,
    ModelConfig, SequenceMatcherKind, SourceConfig, TraversalPart,
};
