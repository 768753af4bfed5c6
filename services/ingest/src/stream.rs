//! The live source's run: `[source] gstreamer` (a pipeline), opened before any port so that a
//! bad pipeline fails at once, then published through a [`Link`] and ended with an
//! end-of-stream frame. A live source cannot rewind: what it drops it skips. The sources that
//! can be read again (folders, a manifest, a ROS 2 bag) run the rewinding traversal
//! ([`crate::traversal`]).

use anyhow::{Result, anyhow};
use dejavu_config::Config;
use dejavu_protocol::Ports;
use tracing::info;

use crate::link::{Link, Stopped};

/// True when the config names a live stream source (GStreamer) rather than a file source.
pub fn is_stream(cfg: &Config) -> bool {
    cfg.source.mcap.is_none() && cfg.source.gstreamer.is_some()
}

/// The sources this build reads (`dejavu-ingest --sources`).
pub const SOURCES: &str = if cfg!(feature = "gstreamer") {
    "folders manifest mcap gstreamer"
} else {
    "folders manifest mcap"
};

/// How a build without the feature answers a `gstreamer` source.
pub const NO_GSTREAMER: &str = "source.gstreamer: this dejavu-ingest was built without GStreamer; \
install the GStreamer development packages (scripts/setup.sh) and build it with \
`cargo build --release --workspace --features dejavu-ingest/gstreamer`";

/// The pipeline opened and checked, before any port exists (a build without the feature never
/// makes one).
pub struct Opened {
    #[cfg(feature = "gstreamer")]
    gst: crate::gst::GstSource,
}

/// Opens the configured pipeline; an error here is the config's (a restart cannot fix it).
pub fn open(cfg: &Config) -> Result<Opened> {
    #[cfg(feature = "gstreamer")]
    if let Some(p) = &cfg.source.gstreamer {
        return Ok(Opened { gst: crate::gst::GstSource::open(p, cfg)? });
    }
    if cfg.source.gstreamer.is_some() {
        return Err(anyhow!(NO_GSTREAMER));
    }
    Err(anyhow!("source: no `gstreamer` pipeline"))
}

/// Runs the opened pipeline from seq `first` (`--resume-after` + 1) to its end.
pub fn run(cfg: &Config, opened: Opened, resume_after: Option<u64>) -> Result<()> {
    let ports = Ports::new(&cfg.endpoint(), "dejavu-ingest")?;
    let publisher = ports.frame_publisher()?;
    let ready = ports.notifier(&ports.names.frames_ready())?;
    let done = ports.listener(&ports.names.frames_done())?;
    let ws = ports.waitset()?;
    let _guard = ws.attach_notification(&done).map_err(|e| anyhow!("waitset attach: {e:?}"))?;
    let mut link = Link::new(&publisher, &ready, &done, &ws, cfg.transport.max_frame_bytes());
    let first = resume_after.map_or(0, |s| s.saturating_add(1));
    if let Some(s) = resume_after {
        info!("resuming after seq {s} (acknowledged before the restart)");
    }
    #[cfg(feature = "gstreamer")]
    let (next, stopped) = opened.gst.run(cfg, &mut link, first)?;
    #[cfg(not(feature = "gstreamer"))]
    let (next, stopped) = {
        let Opened {} = opened;
        (first, false)
    };
    // stopped before the extractor was told that ingest is finished: not done (EXIT_STOPPED)
    if stopped || !link.finish(next, Link::window(cfg))? {
        return Err(Stopped { next_seq: next }.into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[cfg(not(feature = "gstreamer"))]
    #[test]
    fn a_build_without_gstreamer_refuses_it_saying_how_to_get_it() {
        let text = r#"
[source]
gstreamer = "videotestsrc ! videoconvert"
[mapper]
layer = "pool5"
map_file = "m.djm"
exclude_window = 1
threshold = 1.0
"#;
        let cfg = dejavu_config::Config::parse(text, std::path::Path::new("a.toml"))
            .expect("valid config");
        let e = super::open(&cfg).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            e.contains("source.gstreamer") && e.contains("--features dejavu-ingest/gstreamer"),
            "{e}"
        );
    }
}
