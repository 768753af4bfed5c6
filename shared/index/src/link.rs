//! Links: places of the map known to be one physical place. An accepted loop closure of the
//! sequence matcher between two of the map's places links them (the mapper's
//! `SequenceMatcher::link`); the map keeps every link, in the map file (`DJLK` entries,
//! `docs/MAPFILE.md`), so that a restarted mapper knows every place the map has already
//! matched, not only those of the frames it replays (`docs/algorithms/sequence.md`, Places the
//! map knows to be one).

use std::fmt;

/// A link between two places of the map, named by their seqs (stable across `dejavu map
/// compact` and, shifted with their session, `merge`): the place `seq` (the frame whose
/// accepted closure made the link) is the place `to`, an older one (`to < seq`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Link {
    /// The later place: the stored frame whose closure made the link.
    pub seq: u64,
    /// The older place it closed on.
    pub to: u64,
}

impl fmt::Display for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "link {} -> {}", self.seq, self.to)
    }
}
