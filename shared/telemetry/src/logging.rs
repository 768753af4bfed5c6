//! The tracing subscriber every dejavu process installs, and its log filter.

use std::fmt;

use crate::TelemetryError;

/// Installs the process-wide tracing subscriber: human-readable lines on stderr, each tagged
/// with `service_name`, filtered by `DEJAVU_LOG`, else `RUST_LOG`, else `info`.
/// Calling it twice in one process is an error ([`TelemetryError::AlreadyInstalled`]).
pub fn init_tracing(service_name: &str) -> Result<(), TelemetryError> {
    let filter = log_filter(
        std::env::var("DEJAVU_LOG").ok().as_deref(),
        std::env::var("RUST_LOG").ok().as_deref(),
    )?;
    let service = service_name.to_owned();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .fmt_fields(tracing_subscriber::fmt::format::DefaultFields::new())
        .event_format(ServiceFormat {
            service,
            inner: tracing_subscriber::fmt::format().with_target(false),
        })
        .try_init()
        .map_err(|e| TelemetryError::AlreadyInstalled(e.to_string()))
}

/// The log filter from the values of `DEJAVU_LOG` and `RUST_LOG` (first non-empty wins, else
/// `info`); an invalid filter is an error naming the variable and its value.
pub fn log_filter(
    dejavu_log: Option<&str>,
    rust_log: Option<&str>,
) -> Result<tracing_subscriber::EnvFilter, TelemetryError> {
    let (var, value) = [("DEJAVU_LOG", dejavu_log), ("RUST_LOG", rust_log)]
        .into_iter()
        .find_map(|(v, s)| s.filter(|s| !s.trim().is_empty()).map(|s| (v, s)))
        .unwrap_or(("default", "info"));
    tracing_subscriber::EnvFilter::builder().parse(value).map_err(|e| TelemetryError::BadFilter {
        var,
        value: value.to_owned(),
        reason: e.to_string(),
    })
}

/// Event format that prefixes each line with the service name.
struct ServiceFormat<F> {
    service: String,
    inner: F,
}

impl<S, N, F> tracing_subscriber::fmt::FormatEvent<S, N> for ServiceFormat<F>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
    F: tracing_subscriber::fmt::FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> fmt::Result {
        write!(writer, "[{}] ", self.service)?;
        self.inner.format_event(ctx, writer, event)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_filter_precedence_and_errors() {
        assert_eq!(log_filter(None, None).map(|f| f.to_string()).ok().as_deref(), Some("info"));
        assert_eq!(
            log_filter(Some("debug"), Some("warn")).map(|f| f.to_string()).ok().as_deref(),
            Some("debug")
        );
        assert_eq!(
            log_filter(Some(" "), Some("warn")).map(|f| f.to_string()).ok().as_deref(),
            Some("warn")
        );
        match log_filter(Some("dejavu=notalevel"), None) {
            Err(e @ TelemetryError::BadFilter { var: "DEJAVU_LOG", .. }) => {
                assert!(e.to_string().contains("notalevel"))
            }
            other => panic!("expected BadFilter, got {other:?}"),
        }
    }
}
