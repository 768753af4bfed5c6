//! The image-file source (`source.folders`, `source.manifest`): frame `seq` is image
//! `seq % images` of the traversal (`pass * images + index`; `source.repeat` loops), decoded
//! straight into the loaned sample. RGB8 and gray8 JPEG/PNG decode in place; other colour types
//! (16-bit, alpha, palette) are converted to RGB first, which costs one copy. Images decode as
//! strictly as `dejavu describe` ([`crate::strict`]): a truncated JPEG is an unreadable frame.

use std::io::Cursor;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use dejavu_protocol::{PixelFormat, now_ns};
use image::ImageDecoder;

use crate::link::Frame;
use crate::traversal::Source;

/// The images of a traversal, in order.
pub struct Images {
    images: Vec<PathBuf>,
    repeat: bool,
}

impl Images {
    /// `images` in traversal order; `repeat`: loop over them without end.
    pub fn new(images: Vec<PathBuf>, repeat: bool) -> Self {
        Self { images, repeat }
    }
}

impl Source for Images {
    fn frame(&mut self, seq: u64) -> Result<Option<Result<Frame<'_>>>> {
        let len = self.images.len() as u64;
        if len == 0 || (seq / len > 0 && !self.repeat) {
            return Ok(None);
        }
        let index = (seq % len) as usize;
        let Some(path) = self.images.get(index) else { return Ok(None) };
        Ok(Some(image_frame(path, index)))
    }

    fn describe(&self, seq: u64) -> String {
        let len = self.images.len().max(1) as u64;
        self.images.get((seq % len) as usize).map_or_else(String::new, |p| p.display().to_string())
    }
}

/// Opens `path` and reads its size and colour type; the frame's writer decodes the pixels.
fn image_frame(path: &std::path::Path, index: usize) -> Result<Frame<'static>> {
    let stamp_ns = now_ns();
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    if let Some(why) = crate::strict::incomplete_jpeg(&bytes) {
        bail!("{}: {why}", path.display());
    }
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .with_context(|| format!("{}: cannot open", path.display()))?;
    let decoder = reader
        .into_decoder()
        .with_context(|| format!("{}: not a readable image", path.display()))?;
    let (width, height) = decoder.dimensions();
    let direct = match decoder.color_type() {
        image::ColorType::L8 => Some(PixelFormat::Gray8),
        image::ColorType::Rgb8 => Some(PixelFormat::Rgb8),
        _ => None,
    };
    let shown = path.display().to_string();
    Ok(Frame {
        width,
        height,
        format: direct.unwrap_or(PixelFormat::Rgb8),
        stamp_ns,
        source_index: index as u32,
        write: Box::new(move |dst: &mut [u8]| {
            if direct.is_some() {
                return decoder.read_image(dst).with_context(|| format!("{shown}: decode"));
            }
            // uncommon colour types (16-bit, alpha, palette): convert, which needs one copy
            let img = image::DynamicImage::from_decoder(decoder)
                .with_context(|| format!("{shown}: decode"))?
                .to_rgb8();
            let src = img.as_raw();
            if dst.len() != src.len() {
                bail!("{shown}: converted image has {} bytes, expected {}", src.len(), dst.len());
            }
            dst.copy_from_slice(src);
            Ok(())
        }),
    })
}
