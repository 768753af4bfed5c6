//! Every event id of the pipeline's event services: the credits and resets between ingest and
//! the extractor ([`frame_events`]) and what the mapper announces on `{prefix}/map/updates`
//! ([`update_event`]). Plain notifications (the default id) carry no meaning beyond "look".

/// Event ids between ingest and the extractor: credits and resets on `{prefix}/frames/done`, the
/// end of ingest's work on `{prefix}/frames/ready` (whose plain notifications say "a frame").
pub mod frame_events {
    /// `frames/done`: the extractor (re)started with an empty queue; what ingest sent before is
    /// lost (ingest forgets its outstanding frames and sends again after the map's end).
    pub const DONE_RESET: usize = 2;
    /// `frames/done`: the extractor is leaving: it has ingest's [`READY_FINISHED`] and the
    /// mapper's ack of the last end of stream it forwarded. Ingest stays until it hears this (a
    /// restarted extractor's [`DONE_RESET`] is answered with [`READY_FINISHED`] again), so an
    /// extractor restarted after ingest's last frame is told too.
    pub const DONE_LEAVING: usize = 3;
    /// `frames/done`: the first credit id. The extractor hands a credit back for each frame it
    /// took, as `CREDIT_BASE + generation % CREDIT_SLOTS` of the frame: ingest counts its
    /// outstanding frames per generation, so that credits for frames sent before a reset (or by
    /// an earlier ingest process) never release frames sent after it.
    pub const CREDIT_BASE: usize = 16;
    /// How many credit ids there are (they must stay below iceoryx2's `event-id-max-value`,
    /// 255 in `configs/iceoryx2.toml`).
    pub const CREDIT_SLOTS: usize = 128;
    /// `frames/ready`: ingest is finished: the mapper acknowledged the end of its current
    /// traversal, so the extractor may exit once it has that acknowledgement too.
    pub const READY_FINISHED: usize = 3;

    /// The credit id for a frame of `generation`.
    pub const fn credit(generation: u32) -> usize {
        CREDIT_BASE + generation as usize % CREDIT_SLOTS
    }

    /// The generation slot a credit id stands for (`None`: not a credit).
    pub const fn credit_slot(id: usize) -> Option<usize> {
        if id >= CREDIT_BASE && id < CREDIT_BASE + CREDIT_SLOTS {
            Some(id - CREDIT_BASE)
        } else {
            None
        }
    }
}

/// Event ids on `{prefix}/map/updates`, the one event a client sleeps on.
pub mod update_event {
    /// Loop closures published on `{prefix}/closures`.
    pub const CLOSURE: usize = 1;
    /// Acknowledgements published on `{prefix}/acks`.
    pub const ACK: usize = 2;
    /// A query answered on `{prefix}/map/query`.
    pub const RESPONSE: usize = 3;
    /// Rejected candidates published (one event per loop-test pass).
    pub const CANDIDATE: usize = 4;
}

#[cfg(test)]
mod tests {
    #[test]
    fn credit_ids_cover_every_generation_and_stay_below_the_event_id_limit() {
        use super::frame_events::*;
        assert_eq!(credit_slot(credit(0)), Some(0));
        assert_eq!(credit_slot(credit(u32::MAX)), Some(u32::MAX as usize % CREDIT_SLOTS));
        assert_eq!(credit(5), credit(5 + CREDIT_SLOTS as u32));
        assert!(
            credit_slot(DONE_RESET).is_none() && credit_slot(CREDIT_BASE + CREDIT_SLOTS).is_none()
        );
        const {
            assert!(
                CREDIT_BASE + CREDIT_SLOTS - 1 <= 255,
                "configs/iceoryx2.toml event-id-max-value"
            )
        };
    }
}
