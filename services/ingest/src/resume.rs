//! Where a file traversal goes on after something downstream lost frames: ingest follows the
//! mapper's acks and keeps the highest seq the map holds; a restarted extractor (its reset on
//! `frames/done`), a restarted mapper (an `ACK_RESET` ack) or a refused frame (an `ACK_GAP` ack
//! of the current generation) rewinds the traversal to the frame after it. What was sent after
//! that seq is sent again: the mapper acknowledges what it already holds as duplicates, so each
//! frame is stored exactly once. A source that is a file can always rewind; nothing is dropped.

use dejavu_protocol::{ACK_GAP, ACK_RESET, MapAck, NO_SEQ};

/// What an ack asks of the traversal.
#[derive(Debug, PartialEq, Eq)]
pub enum Step {
    /// Nothing: go on.
    Go,
    /// Send again from the frame after `floor` (rewind).
    Rewind,
    /// The mapper acknowledged the end of the stream: every frame is stored.
    Done,
}

/// The mapper's progress as ingest knows it, and the current traversal generation.
#[derive(Debug)]
pub struct Resume {
    /// The highest seq the map holds (acks' `last_seq`), or the seq ingest was started after.
    pub floor: Option<u64>,
    /// Tags every frame sent since the last rewind; a gap ack of an older generation is about
    /// frames sent before that rewind and is ignored.
    pub generation: u32,
    /// Rewinds so far.
    pub rewinds: u64,
}

impl Resume {
    /// `resume_after`: the seq the traversal starts after (all before it is stored);
    /// `generation`: the first generation (differs between ingest processes).
    pub fn new(resume_after: Option<u64>, generation: u32) -> Self {
        Self { floor: resume_after, generation, rewinds: 0 }
    }

    /// The first seq to send after a rewind, and the predecessor its frame names.
    pub fn restart_point(&self) -> (u64, u64) {
        match self.floor {
            Some(f) => (f.saturating_add(1), f),
            None => (0, NO_SEQ),
        }
    }

    /// Starts a new generation (the caller moves its traversal to [`Resume::restart_point`]).
    pub fn rewind(&mut self) {
        self.generation = self.generation.wrapping_add(1);
        self.rewinds += 1;
    }

    /// Takes in one ack of the mapper.
    pub fn on_ack(&mut self, a: &MapAck) -> Step {
        if a.validate().is_err() {
            return Step::Go;
        }
        let last = (a.last_seq != NO_SEQ).then_some(a.last_seq);
        if a.is_control() {
            // the map's end as the mapper states it when it asks for frames again: taken as it
            // is, even lower (a map that lost its tail, or was replaced, gets everything after)
            self.floor = last;
        } else if let Some(l) = last {
            self.floor = Some(self.floor.map_or(l, |f| f.max(l)));
        }
        if a.flags & ACK_RESET != 0 {
            return Step::Rewind;
        }
        if a.flags & ACK_GAP != 0 {
            return if a.generation == self.generation { Step::Rewind } else { Step::Go };
        }
        if a.is_end_of_stream() && a.generation == self.generation {
            return Step::Done;
        }
        Step::Go
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_protocol::{FLAG_END_OF_STREAM, PROTOCOL_VERSION};

    fn ack(flags: u32, seq: u64, last_seq: u64, generation: u32) -> MapAck {
        MapAck { version: PROTOCOL_VERSION, flags, seq, last_seq, generation, ..Default::default() }
    }

    #[test]
    fn follows_the_map_and_rewinds_after_its_end() {
        let mut r = Resume::new(None, 7);
        assert_eq!(r.restart_point(), (0, NO_SEQ), "nothing stored: from the start");
        assert_eq!(r.on_ack(&ack(0, 3, 3, 7)), Step::Go);
        assert_eq!(r.on_ack(&ack(0, 2, 2, 6)), Step::Go, "an older ack never moves the floor back");
        assert_eq!(r.restart_point(), (4, 3));
        // a gap of the current generation rewinds once; the rest of that generation's gaps not
        assert_eq!(r.on_ack(&ack(ACK_GAP, 9, 3, 7)), Step::Rewind);
        r.rewind();
        assert_eq!(
            r.on_ack(&ack(ACK_GAP, 10, 3, 7)),
            Step::Go,
            "about frames sent before the rewind"
        );
        // a restarted mapper always rewinds, to its own map's end
        assert_eq!(r.on_ack(&ack(ACK_RESET, 5, 5, 0)), Step::Rewind);
        assert_eq!(r.restart_point(), (6, 5));
        // end of stream counts only for the current generation
        assert_eq!(r.on_ack(&ack(FLAG_END_OF_STREAM, 20, 19, 7)), Step::Go);
        assert_eq!(r.on_ack(&ack(FLAG_END_OF_STREAM, 20, 19, 8)), Step::Done);
    }

    #[test]
    fn starts_after_the_given_seq_and_ignores_other_versions() {
        let mut r = Resume::new(Some(41), 1);
        assert_eq!(r.restart_point(), (42, 41));
        let mut old = ack(ACK_RESET, 99, 99, 0);
        old.version = PROTOCOL_VERSION + 1;
        assert_eq!(r.on_ack(&old), Step::Go);
        assert_eq!(r.floor, Some(41));
        assert_eq!(r.on_ack(&ack(ACK_RESET, 0, NO_SEQ, 0)), Step::Rewind, "an empty map");
        assert_eq!(r.restart_point(), (0, NO_SEQ), "an empty map gets everything again");
    }
}
