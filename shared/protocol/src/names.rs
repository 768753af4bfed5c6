//! Every iceoryx2 service name, derived from one prefix (`system.prefix` in the config).
//!
//! | name | pattern | from -> to |
//! | --- | --- | --- |
//! | `{p}/frames` | publish-subscribe `[u8]` + [`FrameHeader`](crate::FrameHeader) | ingest -> extractor |
//! | `{p}/frames/ready` | event | ingest -> extractor ("a frame was published") |
//! | `{p}/frames/done` | event | extractor -> ingest ("a frame was consumed": back-pressure credit) |
//! | `{p}/descriptors` | publish-subscribe `[f32]` + [`DescriptorHeader`](crate::DescriptorHeader) | extractor -> mapper |
//! | `{p}/descriptors/ready` | event | extractor -> mapper |
//! | `{p}/closures` | publish-subscribe [`LoopClosure`](crate::LoopClosure), accepted loop closures | mapper -> clients |
//! | `{p}/candidates` | publish-subscribe [`LoopClosure`](crate::LoopClosure), rejected candidates with their status | mapper -> clients (`dejavu watch --all`) |
//! | `{p}/acks` | publish-subscribe [`MapAck`](crate::MapAck) | mapper -> clients, supervisor |
//! | `{p}/map/updates` | event | mapper -> clients ("closure / ack published", "response sent") |
//! | `{p}/map/query` | request-response `[f32]` -> `[Match]` | clients -> mapper |
//! | `{p}/map/query/ready` | event | clients -> mapper ("a request was sent") |

/// The names of one pipeline's services.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Names {
    /// The pipeline's prefix (`system.prefix`).
    pub prefix: String,
}

impl Names {
    /// The names under `prefix`.
    pub fn new(prefix: impl Into<String>) -> Self {
        Self { prefix: prefix.into() }
    }
    fn n(&self, suffix: &str) -> String {
        format!("{}/{}", self.prefix, suffix)
    }
    /// `{p}/frames`: the frames (ingest -> extractor).
    pub fn frames(&self) -> String {
        self.n("frames")
    }
    /// `{p}/frames/ready`: "a frame was published".
    pub fn frames_ready(&self) -> String {
        self.n("frames/ready")
    }
    /// `{p}/frames/done`: "a frame was consumed" (ingest's back-pressure credit).
    pub fn frames_done(&self) -> String {
        self.n("frames/done")
    }
    /// `{p}/descriptors`: the descriptors (extractor -> mapper).
    pub fn descriptors(&self) -> String {
        self.n("descriptors")
    }
    /// `{p}/descriptors/ready`: "a descriptor was published".
    pub fn descriptors_ready(&self) -> String {
        self.n("descriptors/ready")
    }
    /// `{p}/closures`: the accepted loop closures (mapper -> clients).
    pub fn closures(&self) -> String {
        self.n("closures")
    }
    /// Rejected loop-closure candidates (every tested frame that closed no loop).
    pub fn candidates(&self) -> String {
        self.n("candidates")
    }
    /// `{p}/acks`: the map's acknowledgements (mapper -> clients, supervisor).
    pub fn acks(&self) -> String {
        self.n("acks")
    }
    /// `{p}/map/updates`: "a closure or an ack was published, a response was sent".
    pub fn map_updates(&self) -> String {
        self.n("map/updates")
    }
    /// `{p}/map/query`: the request-response service of the map's queries.
    pub fn query(&self) -> String {
        self.n("map/query")
    }
    /// `{p}/map/query/ready`: "a request was sent".
    pub fn query_ready(&self) -> String {
        self.n("map/query/ready")
    }
}
