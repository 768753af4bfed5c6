//! Where the rows' places fall apart into segments: the map's sessions, each a traversal of
//! its own, stored one after the other. Consecutive places of one segment are consecutive
//! frames of one traversal; the last place of one segment and the first of the next need not
//! be anywhere near each other in the world, so no line runs from one segment into the next
//! (`SequenceMatcher::set_segments`).

/// The first places of the segments after the first (sorted, none 0).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct Segments(Vec<usize>);

impl Segments {
    /// Segments starting at `starts` (any order; 0 and repeats ignored).
    pub(crate) fn new(starts: &[usize]) -> Self {
        let mut v: Vec<usize> = starts.iter().copied().filter(|&s| s > 0).collect();
        v.sort_unstable();
        v.dedup();
        Self(v)
    }

    /// The starts, ascending.
    pub(crate) fn starts(&self) -> &[usize] {
        &self.0
    }

    /// Whether places `a` and `b` are in one segment.
    pub(crate) fn same(&self, a: usize, b: usize) -> bool {
        let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
        // no start s with lo < s <= hi
        let i = self.0.partition_point(|&s| s <= lo);
        self.0.get(i).is_none_or(|&s| s > hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn places_are_in_one_segment_unless_a_start_lies_between_them() {
        let s = Segments::new(&[50, 0, 10, 50]);
        assert_eq!(s.starts(), &[10, 50]);
        assert!(s.same(0, 9) && s.same(10, 49) && s.same(50, 1000) && s.same(12, 12));
        assert!(!s.same(9, 10) && !s.same(49, 50) && !s.same(5, 60) && !s.same(50, 49));
        assert!(Segments::default().same(0, usize::MAX));
    }
}
