//! ROS 2 image messages, CDR-decoded: `sensor_msgs/msg/Image` (rgb8, bgr8, mono8, rgba8, bgra8)
//! and `sensor_msgs/msg/CompressedImage` (jpeg, png), and writing their pixels into a frame
//! (RGB8 or GRAY8, rows packed) in one pass.

use std::io::Cursor;

use dejavu_protocol::PixelFormat;
use image::ImageDecoder;

use crate::cdr::{CdrError, CdrReader};

pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";

#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("header.stamp {sec} s is before 1970 (negative)")]
    NegativeStamp { sec: i32 },
    #[error("encoding '{0}' is not supported (supported: rgb8, bgr8, mono8, rgba8, bgra8)")]
    Encoding(String),
    #[error("format '{0}' is not supported (supported: jpeg, png)")]
    Format(String),
    #[error("{width}x{height} {encoding}: step {step} and {len} data bytes do not hold the image")]
    Size { width: u32, height: u32, encoding: &'static str, step: u32, len: usize },
    #[error("{format} data: {source}")]
    Decode { format: &'static str, source: image::ImageError },
    #[error("decoded image has {got} bytes, the frame {want}")]
    Length { got: usize, want: usize },
}

/// Raw encodings read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    Rgb8,
    Bgr8,
    Mono8,
    Rgba8,
    Bgra8,
}

impl Encoding {
    pub fn parse(s: &str) -> Result<Self, RosError> {
        Ok(match s {
            "rgb8" => Self::Rgb8,
            "bgr8" => Self::Bgr8,
            "mono8" => Self::Mono8,
            "rgba8" => Self::Rgba8,
            "bgra8" => Self::Bgra8,
            _ => return Err(RosError::Encoding(s.to_owned())),
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Rgb8 => "rgb8",
            Self::Bgr8 => "bgr8",
            Self::Mono8 => "mono8",
            Self::Rgba8 => "rgba8",
            Self::Bgra8 => "bgra8",
        }
    }
    fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Mono8 => 1,
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
        }
    }
    /// The frame's format: GRAY8 for mono8, RGB8 otherwise.
    pub fn format(self) -> PixelFormat {
        if self == Self::Mono8 { PixelFormat::Gray8 } else { PixelFormat::Rgb8 }
    }
}

/// `sensor_msgs/msg/Image`, borrowing its pixels from the message.
pub struct RawImage<'a> {
    pub stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: Encoding,
    step: usize,
    data: &'a [u8],
}

/// `sensor_msgs/msg/CompressedImage`.
pub struct CompressedImage<'a> {
    pub stamp_ns: u64,
    pub format: image::ImageFormat,
    data: &'a [u8],
}

/// Either image message.
pub enum RosImage<'a> {
    Raw(RawImage<'a>),
    Compressed(CompressedImage<'a>),
}

/// The header stamp (ns) of an Image or CompressedImage message, whose CDR data begin with the
/// `std_msgs/Header`: the frame's capture time, without reading the rest.
pub fn header_stamp(msg: &[u8]) -> Result<u64, RosError> {
    header(&mut CdrReader::new(msg)?)
}

/// `std_msgs/msg/Header`: the stamp in ns (the frame id is read past).
fn header(r: &mut CdrReader<'_>) -> Result<u64, RosError> {
    let sec = r.i32("header.stamp.sec")?;
    let nanosec = r.u32("header.stamp.nanosec")?;
    r.string("header.frame_id")?;
    let Ok(s) = u64::try_from(sec) else { return Err(RosError::NegativeStamp { sec }) };
    Ok(s * 1_000_000_000 + u64::from(nanosec))
}

impl<'a> RawImage<'a> {
    pub fn parse(msg: &'a [u8]) -> Result<Self, RosError> {
        let mut r = CdrReader::new(msg)?;
        let stamp_ns = header(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        let encoding = Encoding::parse(r.string("encoding")?)?;
        r.u8("is_bigendian")?; // 8-bit channels: byte order does not apply
        let step = r.u32("step")?;
        let data = r.bytes("data")?;
        // checked: a height and step near u32::MAX would wrap `(height - 1) * step + row`
        let row = (width as usize).checked_mul(encoding.bytes_per_pixel());
        let need = (height as usize)
            .checked_sub(1)
            .and_then(|h| h.checked_mul(step as usize))
            .zip(row)
            .and_then(|(rows, row)| rows.checked_add(row));
        let short_step = row.is_none_or(|row| (step as usize) < row);
        if width == 0 || short_step || need.is_none_or(|n| n > data.len()) {
            return Err(RosError::Size {
                width,
                height,
                encoding: encoding.name(),
                step,
                len: data.len(),
            });
        }
        Ok(Self { stamp_ns, width, height, encoding, step: step as usize, data })
    }

    /// Bytes of the frame: `width * height * channels` (`usize::MAX` past it: no frame holds it;
    /// the data the message holds bound it far lower once parsed).
    pub fn frame_len(&self) -> usize {
        (self.width as usize)
            .checked_mul(self.height as usize)
            .and_then(|p| p.checked_mul(self.encoding.format().channels()))
            .unwrap_or(usize::MAX)
    }

    /// Writes the pixels into `dst` (`frame_len` bytes): rows packed, BGR and alpha converted.
    pub fn write_into(&self, dst: &mut [u8]) -> Result<(), RosError> {
        if dst.len() != self.frame_len() {
            return Err(RosError::Length { got: self.frame_len(), want: dst.len() });
        }
        let w = self.width as usize;
        let out_row = w * self.encoding.format().channels();
        let in_row = w * self.encoding.bytes_per_pixel();
        for (y, out) in dst.chunks_exact_mut(out_row).enumerate() {
            let Some(src) = self.data.get(y * self.step..y * self.step + in_row) else {
                return Err(RosError::Length { got: self.data.len(), want: dst.len() });
            };
            match self.encoding {
                Encoding::Rgb8 | Encoding::Mono8 => out.copy_from_slice(src),
                Encoding::Bgr8 => copy_px::<3>(src, out, [2, 1, 0]),
                Encoding::Rgba8 => copy_px::<4>(src, out, [0, 1, 2]),
                Encoding::Bgra8 => copy_px::<4>(src, out, [2, 1, 0]),
            }
        }
        Ok(())
    }
}

/// RGB out of N-byte pixels, taking channels `order`.
fn copy_px<const N: usize>(src: &[u8], out: &mut [u8], order: [usize; 3]) {
    for (s, o) in src.chunks_exact(N).zip(out.chunks_exact_mut(3)) {
        o[0] = s[order[0]];
        o[1] = s[order[1]];
        o[2] = s[order[2]];
    }
}

impl<'a> CompressedImage<'a> {
    pub fn parse(msg: &'a [u8]) -> Result<Self, RosError> {
        let mut r = CdrReader::new(msg)?;
        let stamp_ns = header(&mut r)?;
        let f = r.string("format")?;
        let data = r.bytes("data")?;
        // "jpeg", "png", or image_transport's "bgr8; jpeg compressed bgr8"
        let codec = f.rsplit(';').next().unwrap_or(f).trim().to_ascii_lowercase();
        let format = if codec == "jpeg" || codec == "jpg" || codec.starts_with("jpeg compressed") {
            image::ImageFormat::Jpeg
        } else if codec == "png" || codec.starts_with("png compressed") {
            image::ImageFormat::Png
        } else {
            return Err(RosError::Format(f.to_owned()));
        };
        Ok(Self { stamp_ns, format, data })
    }

    fn format_name(&self) -> &'static str {
        if self.format == image::ImageFormat::Png { "png" } else { "jpeg" }
    }

    /// The decoder, its size and the frame format it gives.
    pub fn decoder(&self) -> Result<Decoded<'a>, RosError> {
        let format = self.format_name();
        let dec = image::ImageReader::with_format(Cursor::new(self.data), self.format)
            .into_decoder()
            .map_err(|source| RosError::Decode { format, source })?;
        Ok(Decoded { dec: Box::new(dec), format })
    }
}

/// A compressed image ready to decode into a frame.
pub struct Decoded<'a> {
    dec: Box<dyn ImageDecoder + 'a>,
    format: &'static str,
}

impl Decoded<'_> {
    pub fn dimensions(&self) -> (u32, u32) {
        self.dec.dimensions()
    }
    /// GRAY8 for a grey image, RGB8 otherwise.
    pub fn pixel_format(&self) -> PixelFormat {
        if self.dec.color_type() == image::ColorType::L8 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Rgb8
        }
    }
    /// Decodes into `dst`: straight for RGB8 and GRAY8, through a conversion for others.
    pub fn write_into(self, dst: &mut [u8]) -> Result<(), RosError> {
        let format = self.format;
        match self.dec.color_type() {
            image::ColorType::L8 | image::ColorType::Rgb8 => {
                let got = self.dec.total_bytes() as usize;
                if got != dst.len() {
                    return Err(RosError::Length { got, want: dst.len() });
                }
                self.dec.read_image(dst).map_err(|source| RosError::Decode { format, source })
            }
            _ => {
                let img = image::DynamicImage::from_decoder(self.dec)
                    .map_err(|source| RosError::Decode { format, source })?
                    .to_rgb8();
                if img.as_raw().len() != dst.len() {
                    return Err(RosError::Length { got: img.as_raw().len(), want: dst.len() });
                }
                dst.copy_from_slice(img.as_raw());
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A CDR_LE `sensor_msgs/msg/Image` (the layout rclpy writes).
    fn image_msg(enc: &str, w: u32, h: u32, step: u32, data: &[u8]) -> Vec<u8> {
        let mut m = vec![0, 1, 0, 0];
        m.extend(7i32.to_le_bytes());
        m.extend(5u32.to_le_bytes());
        m.extend(4u32.to_le_bytes()); // frame_id "cam" + NUL
        m.extend(b"cam\0");
        m.extend(h.to_le_bytes());
        m.extend(w.to_le_bytes());
        m.extend((enc.len() as u32 + 1).to_le_bytes());
        m.extend(enc.as_bytes());
        m.push(0);
        m.push(0); // is_bigendian (u8: no alignment)
        while (m.len() - 4) % 4 != 0 {
            m.push(0);
        }
        m.extend(step.to_le_bytes());
        m.extend((data.len() as u32).to_le_bytes());
        m.extend(data);
        m
    }

    #[test]
    fn raw_encodings_become_rgb_or_gray() {
        let bgra = [1, 2, 3, 9, 4, 5, 6, 9, 0, 0, 7, 8, 9, 9, 10, 11, 12, 9];
        // 2x2 with a 10-byte step: two padding bytes per row
        let m = image_msg("bgra8", 2, 2, 10, &bgra[..18]);
        let img = RawImage::parse(&m).expect("parses");
        assert_eq!((img.stamp_ns, img.encoding.format()), (7_000_000_005, PixelFormat::Rgb8));
        let mut out = vec![0; img.frame_len()];
        img.write_into(&mut out).expect("writes");
        assert_eq!(out, [3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        let m = image_msg("mono8", 3, 1, 3, &[1, 2, 3]);
        let img = RawImage::parse(&m).expect("parses");
        assert_eq!(img.encoding.format(), PixelFormat::Gray8);
    }

    #[test]
    fn the_header_stamp_is_read_alone_and_a_short_header_refused() {
        let m = image_msg("rgb8", 1, 1, 3, &[1, 2, 3]);
        assert_eq!(header_stamp(&m).expect("a stamp"), 7_000_000_005);
        let e = header_stamp(&m[..10]).expect_err("a header cut short").to_string();
        assert!(e.contains("header"), "{e}");
    }

    #[test]
    fn bad_images_are_refused_with_the_reason() {
        let e = RawImage::parse(&image_msg("16UC1", 1, 1, 2, &[0, 0])).err().map(|e| e.to_string());
        assert!(e.as_deref().is_some_and(|e| e.contains("16UC1")), "{e:?}");
        let e =
            RawImage::parse(&image_msg("rgb8", 4, 4, 12, &[0; 40])).err().map(|e| e.to_string());
        assert!(e.as_deref().is_some_and(|e| e.contains("do not hold")), "{e:?}");
        // (height - 1) * step + row past u64: refused as a size, not wrapped into a small one
        let e = RawImage::parse(&image_msg("bgra8", u32::MAX, u32::MAX, u32::MAX, &[0; 8]))
            .err()
            .map(|e| e.to_string());
        assert!(e.as_deref().is_some_and(|e| e.contains("do not hold")), "{e:?}");
        let mut m = image_msg("rgb8", 1, 1, 3, &[1, 2, 3]);
        m.truncate(m.len() - 2);
        let e = RawImage::parse(&m).err().map(|e| e.to_string());
        assert!(e.as_deref().is_some_and(|e| e.contains("`data`")), "{e:?}");
    }
}
