//! Decoding image files to 8-bit RGB with the `image` crate (JPEG, PNG, PPM/PGM/PBM/PAM). Grey
//! images are replicated into three channels, alpha is dropped, 16-bit samples are scaled to 8.

use std::io::Cursor;
use std::path::Path;

use image::{ImageFormat, ImageReader, RgbImage};

use crate::error::ImageError;

/// Read and decode an image file.
pub fn load_rgb(path: &Path) -> Result<RgbImage, ImageError> {
    let bytes =
        std::fs::read(path).map_err(|source| ImageError::Io { file: path.to_owned(), source })?;
    decode_rgb(&bytes, path)
}

/// Decode image bytes; `name` (a file name or frame label) is used in errors. The format is
/// recognised from the content, not the name.
pub fn decode_rgb(bytes: &[u8], name: &Path) -> Result<RgbImage, ImageError> {
    let format = image::guess_format(bytes).ok();
    let supported = matches!(format, Some(ImageFormat::Jpeg | ImageFormat::Png | ImageFormat::Pnm));
    let Some(format) = format.filter(|_| supported) else {
        return Err(ImageError::Unsupported { file: name.to_owned() });
    };
    if format == ImageFormat::Jpeg {
        check_jpeg_complete(bytes, name)?;
    }
    let reader = ImageReader::with_format(Cursor::new(bytes), format);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Unsupported(_) => ImageError::Unsupported { file: name.to_owned() },
        other => ImageError::Corrupt {
            file: name.to_owned(),
            format: format!("{format:?}").to_uppercase(),
            message: other.to_string(),
        },
    })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(ImageError::Empty {
            file: name.to_owned(),
            width: img.width(),
            height: img.height(),
        });
    }
    Ok(img.into_rgb8())
}

/// The JPEG decoder fills a cut-short scan with grey instead of failing; a complete JPEG has an
/// end-of-image marker (FF D9) after its last start-of-scan (FF DA), so check for that.
fn check_jpeg_complete(bytes: &[u8], name: &Path) -> Result<(), ImageError> {
    let last_sos = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let last_eoi = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    match (last_sos, last_eoi) {
        (Some(s), Some(e)) if e > s => Ok(()),
        (None, _) => Err(ImageError::Corrupt {
            file: name.to_owned(),
            format: "JPEG".into(),
            message: "no image data (start-of-scan marker missing)".into(),
        }),
        _ => Err(ImageError::Corrupt {
            file: name.to_owned(),
            format: "JPEG".into(),
            message: "truncated: the file ends before the end-of-image marker".into(),
        }),
    }
}
