//! How a map stores its values: the precision of the stored codes and the projection the
//! descriptors were made with. Both are recorded in the map file's header (`docs/MAPFILE.md`)
//! and checked when the file is opened again.

use std::fmt;
use std::str::FromStr;

/// Largest finite binary16 value: an f16 map refuses a descriptor value beyond it.
pub const F16_MAX: f32 = 65504.0;

/// The precision of the stored descriptor values (the map file's records and the values the
/// map's exact distances are computed on).
///
/// With [`Precision::F16`] a descriptor is rounded to IEEE binary16 when it is appended, in
/// memory and in the file alike, so every distance is computed exactly on the stored codes and a
/// reloaded map answers as the live one did, bit for bit. For L2-normalised or whitened
/// descriptors the rounding moves each value by at most 2^-11 of itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE binary32: the descriptor as computed (4 bytes a value).
    #[default]
    F32,
    /// IEEE binary16 (2 bytes a value).
    F16,
}

impl Precision {
    /// Bytes of one stored value.
    pub fn bytes(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 => 2,
        }
    }
    /// The header's code of this precision.
    pub(crate) fn code(self) -> u32 {
        match self {
            Self::F32 => 1,
            Self::F16 => 2,
        }
    }
    /// The precision of a header code.
    pub(crate) fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::F32),
            2 => Some(Self::F16),
            _ => None,
        }
    }
    /// The value as stored: itself for f32, rounded to the nearest binary16 for f16.
    pub(crate) fn round(self, v: f32) -> f32 {
        match self {
            Self::F32 => v,
            Self::F16 => half::f16::from_f32(v).to_f32(),
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        })
    }
}

/// A precision text that is not `f32` or `f16`.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid precision {text:?}: expected f32 or f16")]
pub struct PrecisionParseError {
    /// The rejected text.
    pub text: String,
}

impl FromStr for Precision {
    type Err = PrecisionParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            _ => Err(PrecisionParseError { text: s.to_owned() }),
        }
    }
}

/// How a map file stores its descriptors, beyond [`crate::MapSpec`]'s model, layer and dim.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MapFormat {
    /// Precision of the stored values.
    pub precision: Precision,
    /// Identity of the projection the descriptors were made with (e.g. the projection file's
    /// SHA-256, or a name), empty when they are the layer's raw output. A map built with one
    /// projection is refused by a configuration naming another: their distances mean nothing
    /// to each other.
    pub projection: String,
}

impl MapFormat {
    /// The projection as text for messages (`none` when empty).
    pub fn projection_text(&self) -> &str {
        if self.projection.is_empty() { "none" } else { &self.projection }
    }
}
