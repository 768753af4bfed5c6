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
    pub prefix: String,
}

impl Names {
    pub fn new(prefix: impl Into<String>) -> Self {
        Self { prefix: prefix.into() }
    }
    fn n(&self, suffix: &str) -> String {
        format!("{}/{}", self.prefix, suffix)
    }
    pub fn frames(&self) -> String {
        self.n("frames")
    }
    pub fn frames_ready(&self) -> String {
        self.n("frames/ready")
    }
    pub fn frames_done(&self) -> String {
        self.n("frames/done")
    }
    pub fn descriptors(&self) -> String {
        self.n("descriptors")
    }
    pub fn descriptors_ready(&self) -> String {
        self.n("descriptors/ready")
    }
    pub fn closures(&self) -> String {
        self.n("closures")
    }
    /// Rejected loop-closure candidates (every tested frame that closed no loop).
    pub fn candidates(&self) -> String {
        self.n("candidates")
    }
    pub fn acks(&self) -> String {
        self.n("acks")
    }
    pub fn map_updates(&self) -> String {
        self.n("map/updates")
    }
    pub fn query(&self) -> String {
        self.n("map/query")
    }
    pub fn query_ready(&self) -> String {
        self.n("map/query/ready")
    }
}
