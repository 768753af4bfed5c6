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
    check_numbering(&files).map_err(bad)?;
    Ok(files)
}

/// The last run of digits in a file stem.
fn frame_number(p: &Path) -> Option<u64> {
    let stem = p.file_stem()?.to_str()?;
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end].rfind(|c: char| !c.is_ascii_digit()).map_or(0, |i| i + 1);
    stem.get(start..end)?.parse().ok()
}

/// When every file name has a frame number, the numbers must be consecutive.
fn check_numbering(files: &[PathBuf]) -> std::result::Result<(), String> {
    let numbers: Option<Vec<u64>> = files.iter().map(|p| frame_number(p)).collect();
    let Some(numbers) = numbers else { return Ok(()) };
    for (w, pair) in numbers.windows(2).zip(files.windows(2)) {
        let ([a, b], [fa, fb]) = (w, pair) else { continue };
        if *b != a + 1 {
            let name = |p: &PathBuf| {
                p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            };
            return Err(if b > a {
                format!(
                    "frame {} is missing (files go from {} to {}): every later ground-truth index would shift; \
                     restore the file or renumber the sequence",
                    a + 1,
                    name(fa),
                    name(fb)
                )
            } else {
                format!("frame number {b} of {} repeats or goes back after {}", name(fb), name(fa))
            });
        }
    }
    Ok(())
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
    }
}
