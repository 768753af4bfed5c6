//! `model.backend`: which backend runs the network, one value for the config file, the
//! command line and the services.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Which backend runs the network (`model.backend`, `dejavu up --backend`, `dejavu profile
/// --backends`, `dejavu bench --backend`). Written in lowercase: `cpu`, `gpu`, `auto`,
/// `software`; any other value is refused, naming the allowed ones.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The CPU backend.
    #[default]
    Cpu,
    /// A hardware GPU through wgpu; an error when there is none.
    Gpu,
    /// A hardware GPU when present, else the CPU backend.
    Auto,
    /// wgpu on Mesa lavapipe / llvmpipe: slow, for tests and machines without a GPU.
    Software,
}

impl Backend {
    /// Every backend, in the order the allowed values are listed.
    pub const ALL: [Backend; 4] = [Backend::Cpu, Backend::Gpu, Backend::Auto, Backend::Software];

    /// The value as written in a config file or on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
            Backend::Auto => "auto",
            Backend::Software => "software",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A backend name that is none of [`Backend::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown backend '{0}' (one of cpu, gpu, auto, software)")]
pub struct UnknownBackend(pub String);

#[cfg(feature = "engine")]
impl From<Backend> for dejavu_engine::BackendKind {
    fn from(b: Backend) -> Self {
        match b {
            Backend::Cpu => Self::Cpu,
            Backend::Gpu => Self::Gpu,
            Backend::Auto => Self::Auto,
            Backend::Software => Self::Software,
        }
    }
}

impl FromStr for Backend {
    type Err = UnknownBackend;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Backend::ALL.into_iter().find(|b| b.name() == s).ok_or_else(|| UnknownBackend(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::Config;
    use crate::load::tests::MIN;

    #[test]
    fn every_backend_parses_from_its_name() {
        for b in Backend::ALL {
            assert_eq!(b.to_string().parse::<Backend>(), Ok(b));
        }
        assert_eq!("software".parse::<Backend>(), Ok(Backend::Software));
    }

    #[test]
    fn an_unknown_backend_is_refused_naming_the_allowed_ones() {
        for bad in ["tpu", "CPU", "", "cpu "] {
            let e = bad.parse::<Backend>().expect_err(bad).to_string();
            assert!(
                e.contains(&format!("'{bad}'")) && e.contains("cpu, gpu, auto, software"),
                "{e}"
            );
        }
    }

    #[test]
    fn the_config_key_takes_the_lowercase_names_and_refuses_others() {
        let with =
            |b: &str| MIN.replace("[mapper]", &format!("[model]\nbackend = \"{b}\"\n[mapper]"));
        let c = Config::parse(&with("software"), Path::new("a.toml")).expect("valid");
        assert_eq!(c.model.backend, Backend::Software);
        let again = Config::parse(&c.to_toml().expect("serialises"), Path::new("a.toml"))
            .expect("round trip");
        assert_eq!(again.model.backend, Backend::Software);
        assert_eq!(
            Config::parse(MIN, Path::new("a.toml")).expect("valid").model.backend,
            Backend::Cpu
        );
        let e = Config::parse(&with("tpu"), Path::new("a.toml")).expect_err("tpu").to_string();
        for part in ["backend", "tpu", "cpu", "gpu", "auto", "software"] {
            assert!(e.contains(part), "{part}: {e}");
        }
    }
}
