//! The images of a `source.folders` entry, in file-name order (the traversal). A gap in the
//! files' numbering (frames exported every 4th, a deleted frame) is a warning, not an error:
//! the traversal is the file-name order and seqs count its positions. Only a manifest's ground
//! truth indexes frames by their number, and `source.manifest` keeps that check (dejavu-dataset).

use std::path::{Path, PathBuf};

use dejavu_dataset::{DatasetError, NumberingBreak};

/// The image files of `dir`, sorted by file name, and a warning per numbering gap.
pub fn list(dir: &Path) -> Result<(Vec<PathBuf>, Vec<String>), String> {
    let files = dejavu_dataset::sorted_images(dir).map_err(|e| match e {
        DatasetError::Images { message, .. } => message,
        other => other.to_string(),
    })?;
    let warnings = numbering_gaps(&files);
    Ok((files, warnings))
}

/// Where consecutive files' numbers (when every name has one) do not follow each other.
fn numbering_gaps(files: &[PathBuf]) -> Vec<String> {
    let name = |i: usize| files[i].file_name().map(|n| n.to_string_lossy().into_owned());
    dejavu_dataset::numbering_breaks(files)
        .into_iter()
        .filter_map(|NumberingBreak { position, .. }| {
            let (fa, fb) = (name(position - 1)?, name(position)?);
            Some(format!(
                "file numbering jumps from {fa} to {fb}: the traversal is the file-name order, \
                 so {fb} is position {position} (seqs count positions, not file numbers)"
            ))
        })
        .collect()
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
