//! Ground truth: for every query the set of references that show the same place.
//!
//! Readers for the formats a manifest can name: pairs files (`i j`), list files (`q: r1 r2`),
//! MATLAB v5 0/1 matrices (Lip6, New College, City Centre; read with the `matfile` crate, which
//! handles the compressed elements these files use), and the implicit "same index" truth of
//! frame-aligned traversals. Every index is checked against the image count; a bad line is
//! reported with its file and line number.

use std::path::Path;

use crate::error::{DatasetError, Result};
use crate::manifest::{GtFormat, Kind, Stride};

/// For each query, the sorted true references.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GroundTruth {
    /// Row q: the indices of the references that show query q's place, ascending.
    pub matches: Vec<Vec<u32>>,
    /// How many references there are (the queries themselves for a single run).
    pub n_refs: usize,
}

/// A 0/1 matrix read from a MAT-file, as its non-zero entries.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MatMatrix {
    /// The MAT-file variable it was read from.
    pub variable: String,
    /// Rows: one per query.
    pub rows: usize,
    /// Columns: one per reference.
    pub cols: usize,
    /// (row, column) of every non-zero entry, 0-based, row-major order.
    pub ones: Vec<(usize, usize)>,
}

impl GroundTruth {
    /// Number of queries (rows of the truth).
    pub fn n_queries(&self) -> usize {
        self.matches.len()
    }

    /// Total number of true (query, reference) pairs.
    pub fn ones(&self) -> usize {
        self.matches.iter().map(Vec::len).sum()
    }

    /// Number of queries with at least one true reference.
    pub fn queries_with_loop(&self) -> usize {
        self.matches.iter().filter(|m| !m.is_empty()).count()
    }

    /// Whether reference `r` shows query `q`'s place (false for indices out of range).
    pub fn is_match(&self, q: usize, r: usize) -> bool {
        let Ok(r) = u32::try_from(r) else { return false };
        self.matches.get(q).is_some_and(|m| m.binary_search(&r).is_ok())
    }

    /// The frame-aligned truth of two traversals: query q matches reference q.
    pub fn same_index(n_queries: usize, n_refs: usize) -> GroundTruth {
        let matches =
            (0..n_queries).map(|q| if q < n_refs { vec![q as u32] } else { vec![] }).collect();
        GroundTruth { matches, n_refs }
    }

    /// Builds the truth from (query, reference) entries that are already range-checked.
    /// Single-run pairs are stored under the later frame.
    fn from_entries(
        kind: Kind,
        n_queries: usize,
        n_refs: usize,
        entries: impl IntoIterator<Item = (usize, usize)>,
    ) -> Self {
        let mut matches = vec![Vec::new(); n_queries];
        for (q, r) in entries {
            let (q, r) = if kind == Kind::SingleRun && r > q { (r, q) } else { (q, r) };
            if let Some(m) = matches.get_mut(q) {
                m.push(r as u32);
            }
        }
        for m in &mut matches {
            m.sort_unstable();
            m.dedup();
        }
        GroundTruth { matches, n_refs }
    }

    /// Keeps the selected rows and columns (interleaved cameras), renumbered.
    pub fn select(&self, s: Stride) -> GroundTruth {
        if s == Stride::ALL {
            return self.clone();
        }
        let mut matches = vec![Vec::new(); s.count(self.matches.len())];
        for (q, refs) in self.matches.iter().enumerate() {
            let Some(nq) = s.map(q) else { continue };
            let Some(slot) = matches.get_mut(nq) else { continue };
            slot.extend(refs.iter().filter_map(|&r| s.map(r as usize).map(|x| x as u32)));
        }
        GroundTruth { matches, n_refs: s.count(self.n_refs) }
    }

    /// Widens every true reference r to r - tol ..= r + tol (clipped to the reference range).
    pub fn with_tolerance(&self, tol: usize) -> GroundTruth {
        if tol == 0 {
            return self.clone();
        }
        let matches = self
            .matches
            .iter()
            .map(|refs| {
                let mut out: Vec<u32> = refs
                    .iter()
                    .flat_map(|&r| {
                        let r = r as usize;
                        r.saturating_sub(tol)..=(r + tol).min(self.n_refs.saturating_sub(1))
                    })
                    .map(|r| r as u32)
                    .collect();
                out.sort_unstable();
                out.dedup();
                out
            })
            .collect();
        GroundTruth { matches, n_refs: self.n_refs }
    }

    /// Reads a ground-truth file for `n_queries` queries and `n_refs` references (equal for a
    /// single run). The format is `format`, else detected: `.mat` -> MAT-file, a data line with
    /// `:` -> lists, else pairs.
    pub fn load_file(
        path: &Path,
        format: Option<GtFormat>,
        mat_variable: Option<&str>,
        kind: Kind,
        n_queries: usize,
        n_refs: usize,
    ) -> Result<GroundTruth> {
        let is_mat = format == Some(GtFormat::Mat)
            || (format.is_none()
                && path.extension().is_some_and(|e| e.eq_ignore_ascii_case("mat")));
        if is_mat {
            let m = read_mat(path, mat_variable)?;
            if m.rows != n_queries || m.cols != n_refs {
                return Err(DatasetError::GroundTruth {
                    path: path.to_path_buf(),
                    line: None,
                    message: format!(
                        "matrix `{}` is {}x{} but the dataset has {n_queries} quer{} and {n_refs} reference{}",
                        m.variable,
                        m.rows,
                        m.cols,
                        if n_queries == 1 { "y" } else { "ies" },
                        if n_refs == 1 { "" } else { "s" }
                    ),
                });
            }
            return Ok(Self::from_entries(kind, n_queries, n_refs, m.ones));
        }
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        let lists = match format {
            Some(GtFormat::Lists) => true,
            Some(_) => false,
            None => data_lines(&text).any(|(_, l)| l.contains(':')),
        };
        parse_text(&text, path, lists, kind, n_queries, n_refs)
    }
}

/// Non-empty lines with comments removed, numbered from 1.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().filter_map(|(i, l)| {
        let l = l.split('#').next().unwrap_or("").trim();
        (!l.is_empty()).then_some((i + 1, l))
    })
}

/// Parses a pairs (`i j`) or lists (`q: r1 r2`) text.
pub fn parse_text(
    text: &str,
    path: &Path,
    lists: bool,
    kind: Kind,
    n_queries: usize,
    n_refs: usize,
) -> Result<GroundTruth> {
    let err = |line: usize, message: String| DatasetError::GroundTruth {
        path: path.to_path_buf(),
        line: Some(line),
        message,
    };
    let (qname, rname) = match kind {
        Kind::SingleRun => ("frame", "frame"),
        Kind::TwoRun => ("query", "reference"),
    };
    let index = |line: usize, tok: &str, what: &str, n: usize| -> Result<usize> {
        let v: usize = tok.parse().map_err(|_| {
            err(line, format!("{what} index {tok:?} is not a non-negative integer"))
        })?;
        if v >= n {
            return Err(err(
                line,
                format!(
                    "{what} index {v} out of range: the {what} set has {n} image{} (0..{})",
                    if n == 1 { "" } else { "s" },
                    n.saturating_sub(1)
                ),
            ));
        }
        Ok(v)
    };
    let mut entries = Vec::new();
    for (line, l) in data_lines(text) {
        if lists {
            let Some((q, rest)) = l.split_once(':') else {
                return Err(err(line, format!("expected \"q: r1 r2 ...\", got {l:?}")));
            };
            let q = index(line, q.trim(), qname, n_queries)?;
            for tok in rest.split(|c: char| c.is_whitespace() || c == ',').filter(|t| !t.is_empty())
            {
                entries.push((q, index(line, tok, rname, n_refs)?));
            }
        } else {
            let toks: Vec<&str> = l
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|t| !t.is_empty())
                .collect();
            let [a, b] = toks.as_slice() else {
                return Err(err(line, format!("expected two indices \"i j\", got {l:?}")));
            };
            let a = index(line, a, qname, n_queries)?;
            let b = index(line, b, rname, n_refs)?;
            if kind == Kind::SingleRun && a == b {
                return Err(err(
                    line,
                    format!("pair {a} {b}: a frame cannot close a loop with itself"),
                ));
            }
            entries.push((a, b));
        }
    }
    Ok(GroundTruth::from_entries(kind, n_queries, n_refs, entries))
}

/// Reads the 0/1 matrix `variable` (or the file's only / first 2-D numeric matrix) of a MAT v5
/// file.
pub fn read_mat(path: &Path, variable: Option<&str>) -> Result<MatMatrix> {
    let bad = |message: String| DatasetError::GroundTruth {
        path: path.to_path_buf(),
        line: None,
        message,
    };
    let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mat = matfile::MatFile::parse(std::io::BufReader::new(file))
        .map_err(|e| bad(format!("not a readable MATLAB v5 numeric MAT-file: {e}")))?;
    let names = || mat.arrays().iter().map(|a| a.name().to_string()).collect::<Vec<_>>().join(", ");
    let array = match variable {
        Some(v) => mat
            .find_by_name(v)
            .ok_or_else(|| bad(format!("no variable `{v}`; the file has: {}", names())))?,
        None => mat
            .arrays()
            .iter()
            .find(|a| a.ndims() == 2)
            .ok_or_else(|| bad("no 2-D numeric matrix in the file".into()))?,
    };
    let [rows, cols] = array.size().as_slice() else {
        return Err(bad(format!(
            "variable `{}` has shape {:?}, expected a 2-D matrix",
            array.name(),
            array.size()
        )));
    };
    let (rows, cols) = (*rows, *cols);
    use matfile::NumericData as N;
    let values: Vec<f64> = match array.data() {
        N::Double { real, .. } => real.clone(),
        N::Single { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt8 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::Int8 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt16 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::Int16 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt32 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::Int32 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt64 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        N::Int64 { real, .. } => real.iter().map(|&v| v as f64).collect(),
    };
    if values.len() != rows * cols {
        return Err(bad(format!(
            "variable `{}`: {} values for a {rows}x{cols} matrix",
            array.name(),
            values.len()
        )));
    }
    // Column-major: entry (r, c) is values[c * rows + r].
    let mut ones = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let v = values.get(c * rows + r).copied().unwrap_or(0.0);
            if v.is_nan() {
                return Err(bad(format!("variable `{}`: NaN at ({r}, {c})", array.name())));
            }
            if v != 0.0 {
                ones.push((r, c));
            }
        }
    }
    Ok(MatMatrix { variable: array.name().to_string(), rows, cols, ones })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("gt.txt")
    }

    #[test]
    fn pairs_single_run_are_stored_under_the_later_frame() {
        let gt =
            parse_text("# header\n5 1\n1 4 # swapped\n5 2\n\n", p(), false, Kind::SingleRun, 6, 6)
                .expect("ok");
        assert_eq!(gt.matches[5], vec![1, 2]);
        assert_eq!(gt.matches[4], vec![1]);
        assert_eq!(gt.ones(), 3);
        assert_eq!(gt.queries_with_loop(), 2);
        assert!(gt.is_match(5, 2) && !gt.is_match(2, 5));
    }

    #[test]
    fn out_of_range_names_file_and_line() {
        let e =
            parse_text("# c\n1 0\n9 3\n", p(), false, Kind::SingleRun, 5, 5).expect_err("range");
        let msg = e.to_string();
        assert!(msg.contains("gt.txt line 3") && msg.contains("index 9 out of range"), "{msg}");
        let e = parse_text("0: 0 1\n1: 7\n", p(), true, Kind::TwoRun, 2, 3).expect_err("range");
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("reference index 7"),
            "{e}"
        );
        let e = parse_text("1 x\n", p(), false, Kind::TwoRun, 2, 3).expect_err("junk");
        assert!(e.to_string().contains("line 1"), "{e}");
        let e = parse_text("1 2 3\n", p(), false, Kind::TwoRun, 5, 5).expect_err("three");
        assert!(e.to_string().contains("two indices"), "{e}");
        let e = parse_text("2 2\n", p(), false, Kind::SingleRun, 5, 5).expect_err("self");
        assert!(e.to_string().contains("itself"), "{e}");
    }

    #[test]
    fn lists_two_run() {
        let gt =
            parse_text("# h\n0: 0 1\n1: 0 1 2\n2:\n", p(), true, Kind::TwoRun, 3, 3).expect("ok");
        assert_eq!(gt.matches, vec![vec![0, 1], vec![0, 1, 2], vec![]]);
        assert_eq!(gt.queries_with_loop(), 2);
    }

    #[test]
    fn tolerance_and_select() {
        let gt = GroundTruth::same_index(5, 5).with_tolerance(1);
        assert_eq!(
            gt.matches,
            vec![vec![0, 1], vec![0, 1, 2], vec![1, 2, 3], vec![2, 3, 4], vec![3, 4]]
        );
        let gt = GroundTruth::from_entries(Kind::SingleRun, 6, 6, [(4, 0), (5, 1), (5, 3), (4, 2)]);
        let even = gt.select(Stride { stride: 2, offset: 0 });
        assert_eq!(even.matches, vec![vec![], vec![], vec![0, 1]]);
        let odd = gt.select(Stride { stride: 2, offset: 1 });
        assert_eq!(odd.matches, vec![vec![], vec![], vec![0, 1]]);
        assert_eq!(odd.n_refs, 3);
    }
}
