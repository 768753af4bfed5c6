//! # dejavu-image
//!
//! Everything between an image file and a network input: decoding (JPEG, PNG, PPM/PGM; grey
//! becomes three channels), Pillow-compatible bilinear resizing (antialiased when shrinking),
//! conversion to the network's BGR, mean-subtracted, scaled C,H,W input, and seeded photometric
//! transforms for the synthetic lighting suite.

pub mod photometric;
