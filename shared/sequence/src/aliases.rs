//! Places the map already knows to be one physical place: each accepted closure between two
//! of the map's places links them ([`crate::SequenceMatcher::link`]), and linked places form
//! groups (a union-find forest, union by size). A decision's null leaves out, besides the
//! best's own neighbourhood, the neighbourhoods of every place linked to a place in it: on a
//! route driven many times, the earlier laps at the same spot are matches the map has already
//! accepted, not chance places, and would otherwise make the null's tail as good as the best.

use std::collections::HashMap;

/// The groups of linked places. Memory: 4 bytes per place up to the highest linked one, plus
/// 4 bytes per linked place in its group's member list.
#[derive(Debug, Clone, Default)]
pub(crate) struct Aliases {
    /// `parent[j]`: a place of `j`'s group nearer its root (`j` itself for a root).
    parent: Vec<u32>,
    /// The members of every group of two or more places, by root.
    members: HashMap<u32, Vec<u32>>,
}

impl Aliases {
    /// Whether any place is linked.
    pub(crate) fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    fn root(&self, mut j: usize) -> usize {
        while let Some(&p) = self.parent.get(j) {
            if p as usize == j {
                break;
            }
            j = p as usize;
        }
        j
    }

    /// Links places `a` and `b` (one group from then on).
    pub(crate) fn link(&mut self, a: usize, b: usize) {
        let (Ok(_), Ok(_)) = (u32::try_from(a), u32::try_from(b)) else {
            return;
        };
        let top = a.max(b);
        if self.parent.len() <= top {
            let from = self.parent.len() as u32;
            self.parent.extend(from..=top as u32);
        }
        let (ra, rb) = (self.root(a), self.root(b));
        if ra == rb {
            return;
        }
        let size = |r: usize| self.members.get(&(r as u32)).map_or(1, Vec::len);
        let (keep, gone) = if size(ra) >= size(rb) { (ra, rb) } else { (rb, ra) };
        self.parent[gone] = keep as u32;
        let moved = self.members.remove(&(gone as u32)).unwrap_or_else(|| vec![gone as u32]);
        self.members.entry(keep as u32).or_insert_with(|| vec![keep as u32]).extend(moved);
    }

    /// Forgets the links of places `n..` (a row shorter than before: places removed).
    pub(crate) fn truncate(&mut self, n: usize) {
        if self.parent.len() <= n {
            return;
        }
        let groups: Vec<Vec<u32>> = self
            .members
            .values()
            .map(|m| m.iter().copied().filter(|&j| (j as usize) < n).collect())
            .collect();
        *self = Self::default();
        for g in groups {
            for pair in g.windows(2) {
                self.link(pair[0] as usize, pair[1] as usize);
            }
        }
    }

    /// The places `0..n` a decision whose best lies in `lo..=hi` must leave out of its null:
    /// that range, and `w` places either side of every place linked to one in it, as sorted,
    /// disjoint, inclusive ranges. `roots` is scratch space (kept by the caller from frame to
    /// frame, so that a decision allocates nothing).
    pub(crate) fn excluded(
        &self,
        (lo, hi): (usize, usize),
        w: usize,
        n: usize,
        out: &mut Vec<(usize, usize)>,
        roots: &mut Vec<u32>,
    ) {
        out.clear();
        out.push((lo, hi));
        if self.is_empty() {
            return;
        }
        roots.clear();
        roots.extend(
            (lo..=hi.min(self.parent.len().saturating_sub(1)))
                .map(|j| self.root(j) as u32)
                .filter(|r| self.members.contains_key(r)),
        );
        roots.sort_unstable();
        roots.dedup();
        for r in roots.iter() {
            for &j in &self.members[r] {
                let j = j as usize;
                if j < n {
                    out.push((j.saturating_sub(w), (j + w).min(n - 1)));
                }
            }
        }
        out.sort_unstable();
        let mut merged = 0;
        for i in 1..out.len() {
            if out[i].0 <= out[merged].1 + 1 {
                out[merged].1 = out[merged].1.max(out[i].1);
            } else {
                merged += 1;
                out[merged] = out[i];
            }
        }
        out.truncate(merged + 1);
    }
}

/// The half-open ranges of `0..n` outside the sorted, disjoint, inclusive ranges `excluded`.
pub(crate) fn ranges_outside(
    excluded: &[(usize, usize)],
    n: usize,
) -> impl Iterator<Item = (usize, usize)> + '_ {
    let starts = std::iter::once(0).chain(excluded.iter().map(|&(_, hi)| hi + 1));
    let ends = excluded.iter().map(|&(lo, _)| lo).chain(std::iter::once(n));
    starts.zip(ends).map(move |(s, e)| (s.min(n), e.min(n))).filter(|(s, e)| s < e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linked_places_leave_their_neighbourhoods_out_of_the_null() {
        let mut a = Aliases::default();
        let (mut out, mut roots) = (Vec::new(), Vec::new());
        a.excluded((10, 14), 2, 100, &mut out, &mut roots);
        assert_eq!(out, [(10, 14)], "nothing linked: the best's neighbourhood only");
        a.link(50, 12);
        a.link(80, 50);
        a.link(3, 99);
        a.excluded((10, 14), 2, 100, &mut out, &mut roots);
        assert_eq!(out, [(10, 14), (48, 52), (78, 82)]);
        let kept: Vec<usize> = ranges_outside(&out, 100).flat_map(|(s, e)| s..e).collect();
        assert_eq!(kept.len(), 100 - 5 - 5 - 5);
        assert!(!kept.contains(&12) && !kept.contains(&50) && kept.contains(&47));
        a.truncate(60);
        a.excluded((10, 14), 2, 60, &mut out, &mut roots);
        assert_eq!(out, [(10, 14), (48, 52)], "place 80 is gone with its link");
    }
}
