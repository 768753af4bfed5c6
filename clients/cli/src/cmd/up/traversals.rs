//! The runs of one `dejavu up`: the whole source in the run's session, or, with
//! `source.session_per_folder`, one run per folder (per traversal of a manifest: its reference,
//! then its query), each in a map session of its own (`<session>.<folder name>`), skipping a
//! traversal whose session the map already holds in full.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dejavu_config::{Config, TraversalPart};
use dejavu_dataset::manifest::Layout;
use dejavu_dataset::{Manifest, resolve_data_root};
use dejavu_index::{MAX_SESSION_NAME, MapFile};

/// One pipeline run: its config (one folder, or one traversal of the manifest, when per
/// folder) and what it is to the user.
pub struct Traversal {
    pub cfg: Config,
    /// The map session its frames go into (`mapper.session`).
    pub session: String,
    /// What the run plays, for the user (per folder: the folder, canonical; empty otherwise).
    pub label: String,
    /// Why it is not run, when it is not.
    pub skipped: Option<String>,
}

/// The traversals of a per-folder source: each folder of `source.folders`, or the manifest's
/// reference and query folders (a single-run manifest: its one folder), with the config change
/// that plays it alone.
fn parts(cfg: &Config) -> Result<Vec<(PathBuf, TraversalPart)>> {
    let Some(m) = &cfg.source.manifest else {
        return Ok(cfg.source.folders.iter().map(|f| (f.clone(), TraversalPart::All)).collect());
    };
    let manifest = Manifest::load(m, resolve_data_root(None).as_deref())
        .with_context(|| format!("source.manifest {} (its traversals)", m.display()))?;
    Ok(match manifest.layout {
        Layout::SingleRun { images, .. } => vec![(images, TraversalPart::All)],
        Layout::TwoRun { reference, query } => {
            vec![(reference, TraversalPart::Reference), (query, TraversalPart::Query)]
        }
    })
}

/// `<session>.<name>`, with every character a session name may not hold replaced by `_` and
/// cut to [`MAX_SESSION_NAME`] bytes; `taken` names get `-2`, `-3`, ... (two folders both
/// called `images`).
fn session_name(session: &str, folder: &Path, taken: &[String]) -> String {
    let name: String = folder
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "-_.:+@".contains(c) { c } else { '_' })
        .collect();
    let mut n = 1;
    loop {
        let suffix = if n == 1 { String::new() } else { format!("-{n}") };
        let mut full = format!("{session}.{name}");
        full.truncate(MAX_SESSION_NAME - suffix.len());
        full.push_str(&suffix);
        if !taken.contains(&full) {
            return full;
        }
        n += 1;
    }
}

/// The runs `cfg` makes, `session` being the run's session (`--session`, `mapper.session` or
/// the start time).
pub fn plan(cfg: &Config, session: &str) -> Result<Vec<Traversal>> {
    if !cfg.source.session_per_folder {
        let mut cfg = cfg.clone();
        cfg.mapper.session = Some(session.to_owned());
        let session = session.to_owned();
        return Ok(vec![Traversal { cfg, session, label: String::new(), skipped: None }]);
    }
    // the sessions the map holds: one it holds, not as its newest, was stored in full
    let map_file = &cfg.mapper.map_file;
    let held: Vec<String> = if map_file.exists() {
        let (map, _) = MapFile::load(map_file)
            .with_context(|| format!("map file {} (its sessions)", map_file.display()))?;
        map.sessions().iter().map(|s| s.name.clone()).collect()
    } else {
        Vec::new()
    };
    let mut runs: Vec<Traversal> = Vec::new();
    for (folder, part) in parts(cfg)? {
        let taken: Vec<String> = runs.iter().map(|r| r.session.clone()).collect();
        let name = session_name(session, &folder, &taken);
        // each run's config plays one traversal, as one stream
        let mut one = cfg.clone();
        one.source.session_per_folder = false;
        if cfg.source.manifest.is_some() {
            one.source.traversal = part;
        } else {
            one.source.folders = vec![folder.clone()];
        }
        one.mapper.session = Some(name.clone());
        one.validate()
            .with_context(|| format!("session {name:?} of folder {}", folder.display()))?;
        let stored = held.iter().position(|h| *h == name).is_some_and(|i| i + 1 < held.len());
        let skipped = stored.then(|| {
            format!("the map holds session {name:?} in full (a later session follows it)")
        });
        let path = std::fs::canonicalize(&folder).unwrap_or(folder).display().to_string();
        let label = match part {
            TraversalPart::All => path,
            p => format!("{} {path}", p.name()),
        };
        runs.push(Traversal { cfg: one, session: name, label, skipped });
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_names_become_valid_distinct_session_names() {
        let s = "2026-12-24T01:23:45Z";
        assert_eq!(session_name(s, Path::new("/d/corridor/ref"), &[]), format!("{s}.ref"));
        assert_eq!(session_name("demo", Path::new("/d/night run (2)"), &[]), "demo.night_run__2_");
        let taken = vec!["demo.images".to_owned()];
        assert_eq!(session_name("demo", Path::new("/b/images"), &taken), "demo.images-2");
        let long = session_name(&"x".repeat(60), Path::new("/a/folder"), &[]);
        assert_eq!(long.len(), MAX_SESSION_NAME);
        assert!(dejavu_index::validate_session_name(&long).is_ok());
    }
}
