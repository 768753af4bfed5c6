//! An error and its causes as one line of a log or a terminal.

use std::error::Error;

/// `error: cause: cause ...` for `e` and its chain of sources, leaving out a cause whose text
/// the line already holds. dejavu's errors name their cause in their own message (so that a
/// log line of `{e}` is whole) and also return it as their `source`: `{:#}` would print it
/// twice ("open: No such file or directory (os error 2): No such file or directory (os error
/// 2)").
pub fn error_chain(e: &(dyn Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("map file m.djm: open: {source}")]
    struct Named {
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("starting the mapper")]
    struct Outer {
        #[source]
        inner: Named,
    }

    fn missing() -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")
    }

    #[test]
    fn a_cause_the_message_names_is_printed_once() {
        let e = Named { source: missing() };
        assert_eq!(error_chain(&e), "map file m.djm: open: no such file");
    }

    #[test]
    fn causes_the_message_does_not_name_are_appended_in_order() {
        let e = Outer { inner: Named { source: missing() } };
        assert_eq!(error_chain(&e), "starting the mapper: map file m.djm: open: no such file");
    }
}
