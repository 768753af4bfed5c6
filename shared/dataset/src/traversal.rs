//! A traversal's images: the image files of one folder in file-name order, with their frame
//! numbering checked (a ground truth indexes frames by position, so a missing frame would shift
//! every later index).

use std::path::{Path, PathBuf};

use crate::error::{DatasetError, Result};

/// File extensions read as images (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "ppm", "pgm", "pnm"];

/// The image files of `dir` in file-name order. Fails on a missing or empty folder, and when the
/// file names carry frame numbers with a gap (a missing frame would silently shift every later
/// index of the ground truth).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let files = sorted_images(dir)?;
    check_numbering(&files)
        .map_err(|message| DatasetError::Images { path: dir.to_path_buf(), message })?;
    Ok(files)
}

/// The image files of `dir` (their extension one of [`IMAGE_EXTENSIONS`]) sorted by file name,
/// whatever their numbering. Fails on a folder that is missing, cannot be listed or holds no
/// image. [`list_images`] refuses a gap in the numbering (a manifest's ground truth indexes
/// frames by position); a caller for which a gap is only worth a warning (ingest's
/// `source.folders`) looks at [`numbering_breaks`] itself.
pub fn sorted_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let bad = |message: String| DatasetError::Images { path: dir.to_path_buf(), message };
    let entries =
        std::fs::read_dir(dir).map_err(|e| bad(format!("cannot read the image folder: {e}")))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| bad(format!("cannot list the folder: {e}")))?;
        let path = entry.path();
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)));
        if is_image && path.is_file() {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(bad(format!("no images ({}) in the folder", IMAGE_EXTENSIONS.join(", "))));
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    Ok(files)
}

/// The frame number a file name carries: the last run of digits in its stem.
pub fn frame_number(p: &Path) -> Option<u64> {
    let stem = p.file_stem()?.to_str()?;
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end].rfind(|c: char| !c.is_ascii_digit()).map_or(0, |i| i + 1);
    stem.get(start..end)?.parse().ok()
}

/// Two neighbours of a sorted listing whose frame numbers do not follow each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NumberingBreak {
    /// The position of the second file in the listing (the first is at `position - 1`).
    pub position: usize,
    /// The first file's frame number.
    pub before: u64,
    /// The second file's frame number (not `before + 1`).
    pub after: u64,
}

/// Where the frame numbers of a sorted listing ([`frame_number`]) do not go up by one, in
/// order; none when some file name carries no number (the listing is then ordered by name
/// alone).
pub fn numbering_breaks(files: &[PathBuf]) -> Vec<NumberingBreak> {
    let numbers: Option<Vec<u64>> = files.iter().map(|p| frame_number(p)).collect();
    let Some(numbers) = numbers else { return Vec::new() };
    numbers
        .windows(2)
        .enumerate()
        .filter_map(|(i, w)| match *w {
            [before, after] if after != before.wrapping_add(1) => {
                Some(NumberingBreak { position: i + 1, before, after })
            }
            _ => None,
        })
        .collect()
}

/// When every file name has a frame number, the numbers must be consecutive.
fn check_numbering(files: &[PathBuf]) -> std::result::Result<(), String> {
    let Some(&NumberingBreak { position, before, after }) = numbering_breaks(files).first() else {
        return Ok(());
    };
    let name = |i: usize| {
        files[i].file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    };
    let (fa, fb) = (name(position - 1), name(position));
    Err(if after > before {
        format!(
            "frame {} is missing (files go from {fa} to {fb}): every later ground-truth index would shift; \
             restore the file or renumber the sequence",
            before + 1,
        )
    } else {
        format!("frame number {after} of {fb} repeats or goes back after {fa}")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_numbers() {
        assert_eq!(frame_number(Path::new("a/outdoor_kennedylong_000460.png")), Some(460));
        assert_eq!(frame_number(Path::new("Image007.jpg")), Some(7));
        assert_eq!(frame_number(Path::new("x12y.jpg")), Some(12));
        assert_eq!(frame_number(Path::new("left.jpg")), None);
    }

    #[test]
    fn gaps_are_reported() {
        let f = |v: &[&str]| v.iter().map(PathBuf::from).collect::<Vec<_>>();
        assert!(check_numbering(&f(&["a0.png", "a1.png", "a2.png"])).is_ok());
        assert!(check_numbering(&f(&["x.png", "a1.png", "a3.png"])).is_ok());
        let e = check_numbering(&f(&["a0.png", "a1.png", "a3.png"])).expect_err("gap");
        assert!(
            e.contains("frame 2 is missing") && e.contains("a1.png") && e.contains("a3.png"),
            "{e}"
        );
        assert!(check_numbering(&f(&["a01.png", "a1.png"])).is_err());
        let breaks = numbering_breaks(&f(&["a0.png", "a1.png", "a4.png", "a5.png", "a3.png"]));
        assert_eq!(
            breaks,
            [
                NumberingBreak { position: 2, before: 1, after: 4 },
                NumberingBreak { position: 4, before: 5, after: 3 }
            ]
        );
    }
}
