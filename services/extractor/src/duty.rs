//! Where the extractor's wall time goes, logged at its stop.

use dejavu_protocol::now_ns;
use tracing::info;

/// Where the extractor's wall time went, from its first frame to its stop: the pipeline's
/// overhead beyond CNN compute, split (logged at the stop; `scripts/bench-pipeline.sh` prints it).
#[derive(Default)]
pub(crate) struct Duty {
    /// When the first frame was received.
    pub(crate) start: Option<u64>,
    /// Preprocessing and forward passes (with the credit handed back in between).
    pub(crate) compute: u64,
    /// Descriptor publishing and the mapper's wake-up.
    pub(crate) publish: u64,
    /// Asleep with no frame to take.
    pub(crate) frame_wait: u64,
    /// Held back by the ack window (`transport.descriptor_in_flight`).
    pub(crate) ack_wait: u64,
}

impl Duty {
    pub(crate) fn log(&self, frames: u64) {
        let Some(start) = self.start.filter(|_| frames > 0) else { return };
        let total = now_ns().saturating_sub(start);
        let other =
            total.saturating_sub(self.compute + self.publish + self.frame_wait + self.ack_wait);
        let per = |ns: u64| ns as f64 / 1e3 / frames as f64;
        info!(
            "time per frame over {frames} frames: {:.1} us = compute {:.1} + publish {:.1} + waiting for frames {:.1} + waiting for acks {:.1} + other {:.1}",
            per(total),
            per(self.compute),
            per(self.publish),
            per(self.frame_wait),
            per(self.ack_wait),
            per(other)
        );
    }
}
