//! Decoding as strictly as `dejavu describe` (dejavu-image's `decode_rgb`, the same rule): the
//! JPEG decoder fills a cut-short scan with grey instead of failing, so a JPEG must have an
//! end-of-image marker (FF D9) after its last start-of-scan (FF DA).

/// Why `bytes` is not a complete JPEG, or None when it is (or is no JPEG at all).
pub fn incomplete_jpeg(bytes: &[u8]) -> Option<&'static str> {
    if image::guess_format(bytes).ok() != Some(image::ImageFormat::Jpeg) {
        return None;
    }
    let last_sos = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let last_eoi = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    match (last_sos, last_eoi) {
        (Some(s), Some(e)) if e > s => None,
        (None, _) => Some("corrupt JPEG: no image data (start-of-scan marker missing)"),
        _ => Some("truncated JPEG: the file ends before the end-of-image marker"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cut_jpeg_is_refused_a_whole_one_not() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/corridor/ref");
        let Some(jpg) = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .flatten()
            .map(|e| e.path())
            .find(|p| p.extension().is_some_and(|x| x == "jpg"))
        else {
            panic!("no JPEG in {}", dir.display())
        };
        let bytes = std::fs::read(&jpg).unwrap_or_else(|e| panic!("{}: {e}", jpg.display()));
        assert_eq!(incomplete_jpeg(&bytes), None, "{} is whole", jpg.display());
        let cut = &bytes[..bytes.len().min(2048)];
        assert!(incomplete_jpeg(cut).is_some_and(|m| m.contains("truncated")));
        assert_eq!(incomplete_jpeg(b"\x89PNG not a jpeg"), None);
    }
}
