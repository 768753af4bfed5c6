//! # dejavu-config
//!
//! The configuration of a whole pipeline, one TOML file read by every process
//! (`configs/default.toml` documents every key). Unknown keys are rejected by serde
//! (`deny_unknown_fields`), bad values by [`Config::validate`], both naming the key.
//! Relative paths are resolved against the directory of the config file.
//!
//! * [`sections`]: [`Config`] and one struct per table (`[system]`, `[source]`, `[model]`,
//!   `[mapper]`; `[transport]` is dejavu-protocol's [`TransportConfig`]);
//! * [`Backend`]: `model.backend`, one enum for the file, the command line (`clap` feature)
//!   and the services;
//! * [`cpu`]: the `[cpu]` table and the layout policy ([`CpuConfig::resolved`]);
//! * [`Config::load`] / [`Config::parse`] / [`Config::to_toml`], and [`Config::endpoint`], the
//!   [`Endpoint`](dejavu_protocol::Endpoint) the pipeline's ports are opened with;
//! * [`Config::validate`]: every value checked, the error ([`ConfigError`]) naming the key.

#![warn(missing_docs)]

mod backend;
pub mod cpu;
mod error;
mod load;
pub mod sections;
mod validate;

pub use backend::{Backend, UnknownBackend};
pub use cpu::{CpuConfig, CpuLayout, MAX_CPU};
pub use dejavu_protocol::TransportConfig;
pub use error::ConfigError;
pub use sections::{
    Config, LivePolicy, MapperConfig, MatcherKind, ModelConfig, SourceConfig, SystemConfig,
};
