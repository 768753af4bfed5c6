//! What a process needs to open a pipeline's ports: the pipeline's service-name prefix, the
//! iceoryx2 configuration file and the service settings ([`TransportConfig`], the `[transport]`
//! table of the pipeline's config). dejavu-config's `Config::endpoint` makes one from a
//! pipeline's config file.

use std::path::PathBuf;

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
}
