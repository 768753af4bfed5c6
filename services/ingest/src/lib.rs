//! # dejavu-ingest (library)
//!
//! The stream sources of the ingest process and what `dejavu bag info` reads: ROS 2 bags
//! ([`bag`], [`ros`], [`cdr`]) and, with the cargo feature `gstreamer`, GStreamer pipelines
//! (`gst`). [`stream::run`] publishes either through [`link::Link`]. The folder and manifest
//! sources live in the binary (`main.rs`).

pub mod bag;
pub mod bag_source;
pub mod cdr;
pub mod credits;
#[cfg(feature = "gstreamer")]
pub mod gst;
pub mod link;
pub mod mcap_check;
pub mod ros;
pub mod stream;
