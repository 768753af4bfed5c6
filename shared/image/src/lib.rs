//! # dejavu-image
//!
//! Everything between an image file and a network input: decoding (JPEG, PNG, PPM/PGM; grey
//! becomes three channels), Pillow-compatible bilinear resizing (antialiased when shrinking),
//! conversion to the network's BGR, mean-subtracted, scaled C,H,W input, and seeded photometric
//! transforms for the synthetic lighting suite.

#![warn(missing_docs)]

pub mod decode;
pub mod error;
pub mod input;
pub mod photometric;
pub mod resize;

pub use decode::{decode_rgb, load_rgb};
pub use error::ImageError;
pub use image::RgbImage;
pub use input::{Preprocessor, resize_plan, resize_rgb, to_input};
pub use resize::Resampler;
