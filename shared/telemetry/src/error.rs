//! The telemetry set-up's errors.

/// Errors of the telemetry set-up.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The log filter in `DEJAVU_LOG` / `RUST_LOG` does not parse.
    #[error("log filter {var}={value:?} is invalid: {reason}")]
    BadFilter {
        /// The variable (`DEJAVU_LOG` or `RUST_LOG`).
        var: &'static str,
        /// Its value.
        value: String,
        /// Why it does not parse.
        reason: String,
    },
    /// A global tracing subscriber was already installed by someone else.
    #[error("a global tracing subscriber is already installed: {0}")]
    AlreadyInstalled(String),
}
