//! Status codes, the thread-local error text, and the guard that keeps panics on the Rust side.

use std::cell::RefCell;
use std::ffi::{CString, c_char, c_int};
use std::panic::{AssertUnwindSafe, catch_unwind};

use dejavu_client::ClientError;
use dejavu_protocol::{PortsError, status};

/// The call succeeded.
pub const DEJAVU_OK: c_int = 0;
/// `dejavu_next_closure`: no closure is pending (call `dejavu_wait`, then try again).
pub const DEJAVU_EMPTY: c_int = 1;
/// `dejavu_wait`: SIGINT or SIGTERM arrived (only with `DEJAVU_CONNECT_HANDLE_SIGNALS`); stop
/// watching.
pub const DEJAVU_TERMINATED: c_int = 2;
/// A null pointer, a name that is not UTF-8, a descriptor of length 0, or another argument the
/// call cannot take.
pub const DEJAVU_ERR_ARGUMENT: c_int = -1;
/// The pipeline config (or the iceoryx2 config it names) cannot be read or is invalid.
pub const DEJAVU_ERR_CONFIG: c_int = -2;
/// iceoryx2 refused a node, service or port (for instance every client slot of the pipeline is
/// taken: `transport.max_clients`), or a receive or send failed.
pub const DEJAVU_ERR_IPC: c_int = -3;
/// No answer from the mapper within the timeout (is `dejavu up` running with this config?).
pub const DEJAVU_ERR_TIMEOUT: c_int = -4;
/// The mapper refused the query for another reason than the three below (bad request, protocol
/// version, internal error); the error text holds its message.
pub const DEJAVU_ERR_REFUSED: c_int = -5;
/// A message carried another protocol version than this library speaks.
pub const DEJAVU_ERR_PROTOCOL: c_int = -6;
/// `dejavu_next_closure` on a handle connected with `DEJAVU_CONNECT_QUERIES_ONLY`.
pub const DEJAVU_ERR_NOT_SUBSCRIBED: c_int = -7;
/// A bug inside the library (a caught panic); the error text says where.
pub const DEJAVU_ERR_INTERNAL: c_int = -8;
/// The mapper does not hold the frame asked for (not stored yet, or never).
pub const DEJAVU_ERR_UNKNOWN_SEQ: c_int = -9;
/// The descriptor's length is not the map's dimension (`dejavu_map_stats.dim`).
pub const DEJAVU_ERR_WRONG_DIM: c_int = -10;
/// The descriptor holds a NaN or an infinity.
pub const DEJAVU_ERR_NOT_FINITE: c_int = -11;

/// Everything a call can fail with; its [`Error::code`] is what the C caller sees, its text what
/// `dejavu_last_error` returns.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{0}")]
    Argument(String),
    #[error(transparent)]
    Config(#[from] dejavu_protocol::ConfigFileError),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("internal error (a bug in libdejavu, please report it): {0}")]
    Internal(String),
}

impl Error {
    /// The status code of this error.
    pub fn code(&self) -> c_int {
        match self {
            Error::Argument(_) => DEJAVU_ERR_ARGUMENT,
            Error::Config(_) => DEJAVU_ERR_CONFIG,
            Error::Internal(_) => DEJAVU_ERR_INTERNAL,
            Error::Client(e) => match e {
                ClientError::Ports(PortsError::Iceoryx2Config { .. }) => DEJAVU_ERR_CONFIG,
                ClientError::Ports(_) | ClientError::Ipc { .. } => DEJAVU_ERR_IPC,
                ClientError::Protocol(_) => DEJAVU_ERR_PROTOCOL,
                ClientError::Timeout { .. } => DEJAVU_ERR_TIMEOUT,
                ClientError::NotSubscribed { .. } => DEJAVU_ERR_NOT_SUBSCRIBED,
                ClientError::Refused { status: s, .. } => match *s {
                    status::UNKNOWN_SEQ => DEJAVU_ERR_UNKNOWN_SEQ,
                    status::WRONG_DIM => DEJAVU_ERR_WRONG_DIM,
                    status::NOT_FINITE => DEJAVU_ERR_NOT_FINITE,
                    _ => DEJAVU_ERR_REFUSED,
                },
            },
        }
    }
}

/// `Error::Argument` for a null pointer argument.
pub fn null(what: &str) -> Error {
    Error::Argument(format!("{what} is a null pointer"))
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// Stores `text` as this thread's last error (interior NUL bytes are dropped).
fn set_last_error(text: &str) {
    let c = CString::new(text.replace('\0', "")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// Runs `f`, turning its error or panic into a status code (and the thread's last error). No
/// panic crosses the C boundary.
pub fn guard(f: impl FnOnce() -> Result<c_int, Error>) -> c_int {
    let result = catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".to_owned());
        Err(Error::Internal(what))
    });
    match result {
        Ok(code) => code,
        Err(e) => {
            set_last_error(&e.to_string());
            e.code()
        }
    }
}

/// The text of the last failed call on the calling thread: what went wrong and, where one is
/// involved, the file, key, service or mapper message; an empty string when no call on this
/// thread has failed yet. A successful call leaves it unchanged.
///
/// The pointer stays valid until the next failing call on the same thread; copy the text to keep
/// it. Never null; do not free it.
#[unsafe(no_mangle)]
pub extern "C" fn dejavu_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The name of a status code returned by any call (`"ok"`, `"timeout"`, `"unknown_seq"`, ...);
/// `"unknown"` for a code this library does not return. A static string: never null, never
/// freed.
#[unsafe(no_mangle)]
pub extern "C" fn dejavu_status_name(code: c_int) -> *const c_char {
    let name: &'static std::ffi::CStr = match code {
        DEJAVU_OK => c"ok",
        DEJAVU_EMPTY => c"empty",
        DEJAVU_TERMINATED => c"terminated",
        DEJAVU_ERR_ARGUMENT => c"argument",
        DEJAVU_ERR_CONFIG => c"config",
        DEJAVU_ERR_IPC => c"ipc",
        DEJAVU_ERR_TIMEOUT => c"timeout",
        DEJAVU_ERR_REFUSED => c"refused",
        DEJAVU_ERR_PROTOCOL => c"protocol",
        DEJAVU_ERR_NOT_SUBSCRIBED => c"not_subscribed",
        DEJAVU_ERR_INTERNAL => c"internal",
        DEJAVU_ERR_UNKNOWN_SEQ => c"unknown_seq",
        DEJAVU_ERR_WRONG_DIM => c"wrong_dim",
        DEJAVU_ERR_NOT_FINITE => c"not_finite",
        _ => c"unknown",
    };
    name.as_ptr()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::CStr;

    fn last() -> String {
        // SAFETY: dejavu_last_error returns a valid NUL-terminated string owned by this thread.
        unsafe { CStr::from_ptr(dejavu_last_error()) }.to_string_lossy().into_owned()
    }

    #[test]
    fn panics_become_an_internal_error_with_their_message() {
        let code = guard(|| panic!("boom at the boundary"));
        assert_eq!(code, DEJAVU_ERR_INTERNAL);
        assert!(last().contains("boom at the boundary"), "{}", last());
    }

    #[test]
    fn errors_set_the_text_and_success_keeps_it() {
        assert_eq!(guard(|| Err(null("config_path"))), DEJAVU_ERR_ARGUMENT);
        assert_eq!(last(), "config_path is a null pointer");
        assert_eq!(guard(|| Ok(DEJAVU_OK)), DEJAVU_OK);
        assert_eq!(last(), "config_path is a null pointer");
        let refused = |s| Error::Client(ClientError::Refused { status: s, message: "m".into() });
        assert_eq!(refused(status::UNKNOWN_SEQ).code(), DEJAVU_ERR_UNKNOWN_SEQ);
        assert_eq!(refused(status::WRONG_DIM).code(), DEJAVU_ERR_WRONG_DIM);
        assert_eq!(refused(status::NOT_FINITE).code(), DEJAVU_ERR_NOT_FINITE);
        assert_eq!(refused(status::INTERNAL).code(), DEJAVU_ERR_REFUSED);
    }

    #[test]
    fn every_code_has_a_distinct_name() {
        let codes = [
            DEJAVU_OK,
            DEJAVU_EMPTY,
            DEJAVU_TERMINATED,
            DEJAVU_ERR_ARGUMENT,
            DEJAVU_ERR_CONFIG,
            DEJAVU_ERR_IPC,
            DEJAVU_ERR_TIMEOUT,
            DEJAVU_ERR_REFUSED,
            DEJAVU_ERR_PROTOCOL,
            DEJAVU_ERR_NOT_SUBSCRIBED,
            DEJAVU_ERR_INTERNAL,
            DEJAVU_ERR_UNKNOWN_SEQ,
            DEJAVU_ERR_WRONG_DIM,
            DEJAVU_ERR_NOT_FINITE,
        ];
        let mut names: Vec<String> = codes
            .iter()
            // SAFETY: static NUL-terminated strings.
            .map(|&c| unsafe { CStr::from_ptr(dejavu_status_name(c)) }.to_string_lossy().into())
            .collect();
        assert!(!names.iter().any(|n| n == "unknown"), "{names:?}");
        names.sort();
        names.dedup();
        assert_eq!(names.len(), codes.len());
    }
}
