//! Ingest's count of outstanding frames (published, not yet taken by the extractor), kept per
//! traversal generation. The extractor hands a credit back per frame with the frame's
//! generation in the event id (`dejavu_protocol::frame_events::credit`), so a credit for a
//! frame sent before a reset (a restarted extractor, whose queue then still held frames sent
//! just before it announced itself) or by an earlier ingest process only releases frames of its
//! own generation: it can never let ingest send more frames than the extractor's queue holds,
//! which would overwrite the oldest (a frame lost on the way, sent again after a gap refusal).

use dejavu_protocol::frame_events::{CREDIT_SLOTS, DONE_LEAVING, DONE_RESET, credit_slot};
use dejavu_protocol::ports::IpcListener;

/// What the extractor said besides credits since the last drain.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Events {
    /// It (re)started with an empty queue (everything outstanding was forgotten).
    pub reset: bool,
    /// It is leaving: it has ingest's end of work and the mapper's last ack.
    pub leaving: bool,
}

/// Outstanding frames per generation slot.
#[derive(Debug)]
pub struct Credits {
    slots: [u64; CREDIT_SLOTS],
    total: u64,
}

impl Default for Credits {
    fn default() -> Self {
        Self { slots: [0; CREDIT_SLOTS], total: 0 }
    }
}

impl Credits {
    /// Frames published and not yet taken.
    pub fn in_flight(&self) -> u64 {
        self.total
    }

    /// A frame of `generation` was published.
    pub fn sent(&mut self, generation: u32) {
        let slot = generation as usize % CREDIT_SLOTS;
        self.slots[slot] += 1;
        self.total += 1;
    }

    /// `count` credits of event `id`; true when it is the extractor's reset (everything
    /// outstanding is forgotten). Credits of a generation with nothing outstanding are ignored.
    pub fn take(&mut self, id: usize, count: u64) -> bool {
        if id == DONE_RESET {
            self.slots = [0; CREDIT_SLOTS];
            self.total = 0;
            return true;
        }
        if let Some(slot) = credit_slot(id) {
            let n = count.min(self.slots[slot]);
            self.slots[slot] -= n;
            self.total -= n;
        }
        false
    }

    /// Takes the credits, resets and leavings that arrived on `done`.
    pub fn drain(&mut self, done: &IpcListener) -> Result<Events, String> {
        let mut ev = Events::default();
        done.try_wait(|e| {
            let id = e.id.as_value();
            ev.leaving |= id == DONE_LEAVING;
            ev.reset |= self.take(id, e.count.max(1));
        })
        .map_err(|e| format!("frames/done listener: {e:?}"))?;
        Ok(ev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_protocol::frame_events::credit;

    #[test]
    fn credits_release_only_their_own_generation() {
        let mut c = Credits::default();
        for _ in 0..3 {
            c.sent(7);
        }
        assert_eq!(c.in_flight(), 3);
        assert!(!c.take(credit(7), 1));
        assert_eq!(c.in_flight(), 2);
        // the extractor restarted: everything forgotten; ingest sends generation 8
        assert!(c.take(DONE_RESET, 1));
        assert_eq!(c.in_flight(), 0);
        c.sent(8);
        c.sent(8);
        // credits for generation-7 frames still in the new extractor's queue release nothing
        assert!(!c.take(credit(7), 2));
        assert_eq!(c.in_flight(), 2);
        // more credits than frames of a generation: only what is outstanding
        assert!(!c.take(credit(8), 5));
        assert_eq!(c.in_flight(), 0);
        // ids that are no credit change nothing
        c.sent(u32::MAX);
        assert!(!c.take(1, 1) && !c.take(255, 1));
        assert_eq!(c.in_flight(), 1);
        assert!(!c.take(credit(u32::MAX), 1));
        assert_eq!(c.in_flight(), 0);
    }
}
