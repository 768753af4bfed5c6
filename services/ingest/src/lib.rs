//! # dejavu-ingest (library)
//!
//! The sources of the ingest process and what `dejavu bag info` reads. The sources that can be
//! read again run the rewinding traversal ([`traversal::run`], exactly once downstream): image
//! files ([`images`]: folders and manifests) and ROS 2 bags ([`bag_source`] over [`bag`],
//! [`ros`], [`cdr`]; every record checked by [`mcap_check`]). A live GStreamer pipeline (cargo
//! feature `gstreamer`, `gst`) runs [`stream::run`]. Both publish through [`link::Link`].

pub mod bag;
pub mod bag_source;
pub mod cdr;
pub mod credits;
#[cfg(feature = "gstreamer")]
pub mod gst;
pub mod images;
pub mod link;
pub mod mcap_check;
pub mod resume;
pub mod ros;
pub mod stream;
pub mod strict;
pub mod traversal;
