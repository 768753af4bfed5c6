//! Durations given on the command line in seconds (`--timeout 2.5`): a clap value parser that
//! refuses what no wait can mean (`inf`, `nan`, negative, beyond [`MAX_SECONDS`]) with a clear
//! error, instead of a panic in `Duration::from_secs_f64`.
//!
//! ```ignore
//! #[arg(long, default_value = "5", value_parser = crate::duration::seconds)]
//! timeout: std::time::Duration,
//! ```

use std::time::Duration;

/// The longest duration accepted: one day.
pub const MAX_SECONDS: f64 = 86_400.0;

/// Parses a finite, non-negative number of seconds of at most [`MAX_SECONDS`].
pub fn seconds(text: &str) -> Result<Duration, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("'{text}' is not a number of seconds (e.g. 5 or 0.5)"))?;
    if !v.is_finite() {
        return Err(format!("'{text}' is not a finite number of seconds"));
    }
    if v < 0.0 {
        return Err(format!("'{text}' is negative; give 0 or more seconds"));
    }
    if v > MAX_SECONDS {
        return Err(format!("'{text}' seconds is more than the limit of {MAX_SECONDS} (one day)"));
    }
    Duration::try_from_secs_f64(v).map_err(|e| format!("'{text}': {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_finite_non_negative_seconds() {
        assert_eq!(seconds("5"), Ok(Duration::from_secs(5)));
        assert_eq!(seconds("0.25"), Ok(Duration::from_millis(250)));
        assert_eq!(seconds("0"), Ok(Duration::ZERO));
        assert_eq!(seconds("86400"), Ok(Duration::from_secs(86_400)));
    }

    #[test]
    fn refuses_what_no_wait_can_mean() {
        for (text, says) in [
            ("inf", "finite"),
            ("-inf", "finite"),
            ("nan", "finite"),
            ("NaN", "finite"),
            ("-1", "negative"),
            ("-0.001", "negative"),
            ("1e300", "limit"),
            ("86400.5", "limit"),
            ("five", "not a number"),
            ("", "not a number"),
        ] {
            let e = seconds(text).expect_err(text);
            assert!(e.contains(says), "{text}: {e}");
        }
    }
}
