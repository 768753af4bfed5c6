//! Writes the map file refused: the disk full, the process's file-size limit, an I/O error.
//! dejavu-index undoes each such write (`MapFileError::NotWritten`: the file still ends at its
//! last whole entry), so the mapper holds what it could not write and writes it again later,
//! instead of exiting (a restart would only meet the same full disk).
//!
//! What is held: the one frame whose record was refused (not acknowledged, so the extractor's
//! ack window and ingest's credits hold every frame after it where it is), and the decisions
//! whose links were refused (accepted closures are published only once their links are in the
//! file, so that a restarted mapper rebuilds the same links), and with them the end of the
//! stream when it comes meanwhile (its ack ends the run); at the start, the entry of the new
//! session the run stores its frames in, and the links of frames the replay decided for the
//! first time. While anything is held the mapper
//! takes no more descriptors, answers queries (its statistics flag the block,
//! `STATS_WRITE_BLOCKED`), and tries the write again every [`RETRY`]. Nothing acknowledged is
//! at risk: the records already written are untouched, and a frame held when the mapper stops
//! was never acknowledged, so ingest sends it again.

use std::borrow::Cow;
use std::time::{Duration, Instant};

use dejavu_index::{InsertError, MapFileError};
use dejavu_protocol::{DescriptorHeader, LoopClosure};
use tracing::{info, warn};

/// The refusal in `e`'s chain when it is a write the map file undid
/// ([`MapFileError::NotWritten`]): what the mapper holds instead of exiting on.
pub(crate) fn not_written(e: &anyhow::Error) -> Option<&MapFileError> {
    e.chain().find_map(|c| match c.downcast_ref::<InsertError>() {
        Some(InsertError::File(m @ MapFileError::NotWritten { .. })) => Some(m),
        _ => None,
    })
}

/// How often a refused write is tried again.
pub(crate) const RETRY: Duration = Duration::from_secs(1);

/// How often a block that lasts is reported again.
const REPORT_EVERY: Duration = Duration::from_secs(60);

/// A frame to be stored as a place, with what its ack needs.
pub(crate) struct Place<'a> {
    pub(crate) h: DescriptorHeader,
    pub(crate) payload: Cow<'a, [f32]>,
    pub(crate) recv: u64,
    /// Its seq in the map.
    pub(crate) seq: u64,
    /// Seqs before it its source skipped (counted once it is stored).
    pub(crate) source_skipped: u64,
    /// `ACK_DURABLE` under `every_record`, else 0.
    pub(crate) durable: u32,
}

impl Place<'_> {
    /// The place with its own copy of the descriptor, to be held.
    pub(crate) fn into_owned(self) -> Place<'static> {
        Place { payload: Cow::Owned(self.payload.into_owned()), ..self }
    }
}

/// A batch of decisions with the headers of the frames they may be for (and their loop test's
/// time), as `Mapper::publish` takes them.
pub(crate) type Decisions = (Vec<LoopClosure>, Vec<(DescriptorHeader, u64)>);

/// Since when, and how often, writes to the map file have been refused.
pub(crate) struct Blocked {
    since: Instant,
    next_try: Instant,
    last_report: Instant,
    tries: u64,
}

impl Blocked {
    /// The first refusal, of `what` (with what is held for it): reported at once.
    pub(crate) fn new(what: &str, e: &MapFileError) -> Self {
        warn!(
            "{what} ({e}); no more descriptors are taken until a write succeeds (tried every {} \
             s), queries are answered meanwhile, and every acknowledged place stays in the map",
            RETRY.as_secs()
        );
        let now = Instant::now();
        Self { since: now, next_try: now + RETRY, last_report: now, tries: 1 }
    }

    /// Whether the next try is due.
    pub(crate) fn due(&self) -> bool {
        Instant::now() >= self.next_try
    }

    /// Makes the next try due now (the mapper stops).
    pub(crate) fn make_due(&mut self) {
        self.next_try = Instant::now();
    }

    /// Another refusal: reported every [`REPORT_EVERY`].
    pub(crate) fn refused_again(&mut self, what: &str, e: &MapFileError) {
        let now = Instant::now();
        self.tries += 1;
        self.next_try = now + RETRY;
        if now.duration_since(self.last_report) >= REPORT_EVERY {
            self.last_report = now;
            warn!(
                tries = self.tries,
                "{what} ({e}), for {:.0} s now",
                now.duration_since(self.since).as_secs_f64()
            );
        }
    }

    /// Everything held is written: reported.
    pub(crate) fn ended(self, file: &str) {
        info!(
            tries = self.tries,
            "map file {file} writable again after {:.1} s: the held frame and decisions are \
             written, descriptors are taken again",
            self.since.elapsed().as_secs_f64()
        );
    }
}
