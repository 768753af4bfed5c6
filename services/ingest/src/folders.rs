//! The images of a `source.folders` entry, in file-name order (the traversal). A gap in the
//! files' numbering (frames exported every 4th, a deleted frame) is a warning, not an error:
//! the traversal is the file-name order and seqs count its positions. Only a manifest's ground
//! truth indexes frames by their number, and `source.manifest` keeps that check (dejavu-dataset).

use std::path::{Path, PathBuf};

use dejavu_dataset::IMAGE_EXTENSIONS;

/// The image files of `dir`, sorted by file name, and a warning per numbering gap.
pub fn list(dir: &Path) -> Result<(Vec<PathBuf>, Vec<String>), String> {
    let entries = std::fs::read_dir(dir).map_err(|e| format!("cannot read the folder: {e}"))?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| format!("cannot list the folder: {e}"))?.path();
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)));
        if is_image && path.is_file() {
            files.push(path);
        }
    }
    if files.is_empty() {
        return Err(format!("no images ({}) in the folder", IMAGE_EXTENSIONS.join(", ")));
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    let warnings = numbering_gaps(&files);
    Ok((files, warnings))
}

/// The last run of digits in a file stem.
fn frame_number(p: &Path) -> Option<u64> {
    let stem = p.file_stem()?.to_str()?;
    let end = stem.rfind(|c: char| c.is_ascii_digit())? + 1;
    let start = stem[..end].rfind(|c: char| !c.is_ascii_digit()).map_or(0, |i| i + 1);
    stem.get(start..end)?.parse().ok()
}

/// Where consecutive files' numbers (when every name has one) do not follow each other.
fn numbering_gaps(files: &[PathBuf]) -> Vec<String> {
    let name = |p: &PathBuf| p.file_name().map(|n| n.to_string_lossy().into_owned());
    let numbers: Option<Vec<u64>> = files.iter().map(|p| frame_number(p)).collect();
    let Some(numbers) = numbers else { return Vec::new() };
    let mut out = Vec::new();
    for (i, w) in numbers.windows(2).enumerate() {
        let (&[a, b], Some(fa), Some(fb)) =
            (w, files.get(i).and_then(name), files.get(i + 1).and_then(name))
        else {
            continue;
        };
        if b != a.wrapping_add(1) {
            out.push(format!(
                "file numbering jumps from {fa} to {fb}: the traversal is the file-name order, \
                 so {fb} is position {} (seqs count positions, not file numbers)",
                i + 1
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_numbering_gap_is_a_warning_naming_both_files() {
        let t = std::env::temp_dir().join(format!("dejavu-ingest-folders-{}", std::process::id()));
        let (full, empty) = (t.join("full"), t.join("empty"));
        std::fs::create_dir_all(&full).expect("folder");
        std::fs::create_dir_all(&empty).expect("folder");
        for n in ["f_000.png", "f_001.png", "f_004.png", "notes.txt"] {
            std::fs::write(full.join(n), b"x").expect("write");
        }
        let (files, warnings) = list(&full).expect("listed");
        assert_eq!(files.len(), 3, "images only: {files:?}");
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("f_001.png") && warnings[0].contains("f_004.png"));
        assert!(list(&empty).expect_err("no images").contains("no images"));
        assert!(list(&t.join("nope")).expect_err("missing").contains("cannot read"));
        let _ = std::fs::remove_dir_all(&t);
    }
}
