//! The opaque connection handle and the calls on it.

use std::collections::VecDeque;
use std::ffi::{CStr, OsStr, c_char, c_int};
use std::os::unix::ffi::OsStrExt;
use std::path::Path;
use std::time::Duration;

use dejavu_client::{Client, Endpoint, LoopClosure, Options, Reply};

use crate::status::{DEJAVU_EMPTY, DEJAVU_OK, DEJAVU_TERMINATED, Error, guard, null};
use crate::types::{DejavuClosure, DejavuMapStats, DejavuMatch};

/// `dejavu_connect` flag: let the library catch SIGINT and SIGTERM and report them from
/// `dejavu_wait` as `DEJAVU_TERMINATED` (a watcher program). Without it the application keeps its
/// own signal handling (a SLAM backend).
pub const DEJAVU_CONNECT_HANDLE_SIGNALS: u32 = 1;
/// `dejavu_connect` flag: queries and statistics only, no closure subscription (takes no
/// subscriber slot of the pipeline; `dejavu_next_closure` returns `DEJAVU_ERR_NOT_SUBSCRIBED`).
pub const DEJAVU_CONNECT_QUERIES_ONLY: u32 = 2;

/// A connection to one running pipeline (one `system.prefix`). Opaque: created by
/// `dejavu_connect`, released by `dejavu_close`.
pub struct DejavuClient {
    client: Client,
    /// Closures received but not yet handed out by `dejavu_next_closure`.
    pending: VecDeque<LoopClosure>,
    subscribed: bool,
}

/// A required C string argument as UTF-8.
///
/// # Safety
/// `p` is null or points to a NUL-terminated string.
unsafe fn utf8<'a>(p: *const c_char, what: &str) -> Result<&'a str, Error> {
    if p.is_null() {
        return Err(null(what));
    }
    // SAFETY: non-null and NUL-terminated by the caller's contract.
    let c = unsafe { CStr::from_ptr(p) };
    c.to_str().map_err(|_| Error::Argument(format!("{what} is not UTF-8")))
}

fn ms(timeout_ms: u32) -> Duration {
    Duration::from_millis(u64::from(timeout_ms))
}

/// The handle behind `client`.
///
/// # Safety
/// `client` is null or a handle from `dejavu_connect` not yet closed, used by no other thread.
unsafe fn handle<'a>(client: *mut DejavuClient) -> Result<&'a mut DejavuClient, Error> {
    // SAFETY: the caller's contract.
    unsafe { client.as_mut() }.ok_or_else(|| null("client"))
}

/// Connects to the pipeline that the dejavu config file `config_path` describes (its
/// `system.prefix` and `system.iceoryx2_config`; use the same file as `dejavu up`).
///
/// `name` is this client's iceoryx2 node name (shown by iceoryx2's tools); NULL gives
/// `dejavu-c-<pid>`. `flags` is 0 or a combination of `DEJAVU_CONNECT_*`. The pipeline need not
/// be running yet: every closure published after this call returns is received.
///
/// On success stores the new handle in `*out` and returns `DEJAVU_OK`; otherwise `*out` is set
/// to NULL and the call returns `DEJAVU_ERR_CONFIG` (file missing or invalid: the error text names
/// the file and key), `DEJAVU_ERR_IPC` (every client slot taken: raise `transport.max_clients`)
/// or `DEJAVU_ERR_ARGUMENT`.
///
/// A handle belongs to the thread that created it: use and close it on that thread only (open
/// one handle per thread that needs one).
///
/// # Safety
/// `config_path` and `name` (unless NULL) are NUL-terminated strings; `out` points to writable
/// storage for one pointer.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_connect(
    config_path: *const c_char,
    name: *const c_char,
    flags: u32,
    out: *mut *mut DejavuClient,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: `out` is writable (caller's contract).
        unsafe { *out = std::ptr::null_mut() };
        if config_path.is_null() {
            return Err(null("config_path"));
        }
        // SAFETY: NUL-terminated (caller's contract).
        let path = Path::new(OsStr::from_bytes(unsafe { CStr::from_ptr(config_path) }.to_bytes()));
        let name = if name.is_null() {
            format!("dejavu-c-{}", std::process::id())
        } else {
            // SAFETY: NUL-terminated (caller's contract).
            unsafe { utf8(name, "name") }?.to_owned()
        };
        let known = DEJAVU_CONNECT_HANDLE_SIGNALS | DEJAVU_CONNECT_QUERIES_ONLY;
        if flags & !known != 0 {
            return Err(Error::Argument(format!(
                "unknown flags {:#x} (known: DEJAVU_CONNECT_HANDLE_SIGNALS, DEJAVU_CONNECT_QUERIES_ONLY)",
                flags & !known
            )));
        }
        let endpoint = Endpoint::load(path)?;
        let subscribed = flags & DEJAVU_CONNECT_QUERIES_ONLY == 0;
        let opts = Options {
            closures: subscribed,
            acks: false,
            candidates: false,
            handle_signals: flags & DEJAVU_CONNECT_HANDLE_SIGNALS != 0,
        };
        let client = Client::connect_with(&endpoint, &name, opts)?;
        let h = Box::new(DejavuClient { client, pending: VecDeque::new(), subscribed });
        // SAFETY: as above.
        unsafe { *out = Box::into_raw(h) };
        Ok(DEJAVU_OK)
    })
}

/// Closes the connection and frees the handle; NULL is ignored. The handle must not be used
/// afterwards.
///
/// # Safety
/// `client` is NULL or a handle from `dejavu_connect` not yet closed.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_close(client: *mut DejavuClient) {
    if client.is_null() {
        return;
    }
    guard(|| {
        // SAFETY: a live handle made by Box::into_raw in dejavu_connect (caller's contract).
        drop(unsafe { Box::from_raw(client) });
        Ok(DEJAVU_OK)
    });
}

/// Sleeps until the mapper publishes something (a closure, an acknowledgement, a query answer)
/// or `timeout_ms` milliseconds pass, whichever comes first; returns at once when closures are
/// already pending. Never spins: it sleeps on the mapper's `map/updates` event.
///
/// Returns `DEJAVU_OK` (woken or timed out: call `dejavu_next_closure` until `DEJAVU_EMPTY`),
/// `DEJAVU_TERMINATED` (SIGINT/SIGTERM, with `DEJAVU_CONNECT_HANDLE_SIGNALS`), or an error.
///
/// # Safety
/// `client` is a live handle from `dejavu_connect`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_wait(client: *mut DejavuClient, timeout_ms: u32) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client) }?;
        if !h.pending.is_empty() {
            return Ok(DEJAVU_OK);
        }
        Ok(if h.client.wait(ms(timeout_ms))? { DEJAVU_OK } else { DEJAVU_TERMINATED })
    })
}

/// Takes the oldest loop closure received and not yet taken, without waiting: copies it to
/// `*out` and returns `DEJAVU_OK`, or returns `DEJAVU_EMPTY` when none is pending (`*out`
/// untouched). Closures come in publication order; a client that falls more than
/// `transport.client_buffer` closures behind loses the oldest.
///
/// # Safety
/// `client` is a live handle from `dejavu_connect`; `out` points to a writable `dejavu_closure`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_next_closure(
    client: *mut DejavuClient,
    out: *mut DejavuClosure,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client) }?;
        if out.is_null() {
            return Err(null("out"));
        }
        if !h.subscribed {
            return Err(Error::Client(dejavu_client::ClientError::NotSubscribed {
                stream: "closures",
            }));
        }
        if h.pending.is_empty() {
            h.pending.extend(h.client.closures()?);
        }
        let Some(c) = h.pending.pop_front() else { return Ok(DEJAVU_EMPTY) };
        // SAFETY: `out` is writable (caller's contract).
        unsafe { *out = DejavuClosure::from(&c) };
        Ok(DEJAVU_OK)
    })
}

/// Copies a reply into the caller's arrays.
///
/// # Safety
/// `matches` has room for `k` entries (or is unused when `k` is 0); `count` is writable; `stats`
/// is NULL or writable.
unsafe fn answer(
    reply: &Reply,
    k: u32,
    matches: *mut DejavuMatch,
    count: *mut usize,
    stats: *mut DejavuMapStats,
) {
    let n = reply.matches.len().min(k as usize);
    for (i, m) in reply.matches.iter().take(n).enumerate() {
        // SAFETY: i < k, the capacity the caller gave.
        unsafe { *matches.add(i) = DejavuMatch::from(m) };
    }
    // SAFETY: the caller's contract.
    unsafe { *count = n };
    if !stats.is_null() {
        // SAFETY: the caller's contract.
        unsafe { *stats = DejavuMapStats::new(&reply.stats, &reply.stages) };
    }
}

/// Checks the output arguments of a query and clears `*count`.
///
/// # Safety
/// `count` is NULL or writable.
unsafe fn query_outputs(k: u32, matches: *mut DejavuMatch, count: *mut usize) -> Result<(), Error> {
    if count.is_null() {
        return Err(null("count"));
    }
    // SAFETY: the caller's contract.
    unsafe { *count = 0 };
    if k > 0 && matches.is_null() {
        return Err(null("matches"));
    }
    Ok(())
}

/// The best `k` matches of stored frame `seq` in the map, nearest first, frames inside the
/// mapper's exclusion window (the frames just before `seq`) left out: "which earlier place does
/// this frame revisit?".
///
/// Writes up to `k` entries to `matches` (room for `k` needed) and their number to `*count`
/// (fewer than `k` when the map holds fewer candidates); when `stats` is not NULL, also the map's
/// statistics at the time of the answer. Waits at most `timeout_ms` for the answer.
///
/// Returns `DEJAVU_OK`, `DEJAVU_ERR_UNKNOWN_SEQ` (the map does not hold `seq`: not stored yet),
/// `DEJAVU_ERR_TIMEOUT` (no mapper answered), `DEJAVU_ERR_REFUSED` (e.g. `k` above
/// `mapper.k_max`) or another error; `*count` is 0 on error.
///
/// # Safety
/// `client` is a live handle; `matches` has room for `k` entries; `count` is writable; `stats` is
/// NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_query_seq(
    client: *mut DejavuClient,
    seq: u64,
    k: u32,
    timeout_ms: u32,
    matches: *mut DejavuMatch,
    count: *mut usize,
    stats: *mut DejavuMapStats,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client) }?;
        // SAFETY: the caller's contract.
        unsafe { query_outputs(k, matches, count) }?;
        let reply = h.client.query_seq(seq, k, ms(timeout_ms))?;
        // SAFETY: checked above, capacities by the caller's contract.
        unsafe { answer(&reply, k, matches, count, stats) };
        Ok(DEJAVU_OK)
    })
}

/// The best `k` matches over the whole map of a descriptor of `len` floats, nearest first:
/// "where am I?" for a frame the pipeline did not see (e.g. a descriptor computed by the same
/// model and layer elsewhere). `len` must be the map's dimension (`dejavu_map_stats.dim`); the
/// descriptor is used as given (L2-normalise it as the pipeline does).
///
/// Outputs, timeout and errors as `dejavu_query_seq`, plus `DEJAVU_ERR_WRONG_DIM` and
/// `DEJAVU_ERR_NOT_FINITE` (a NaN or infinity in the descriptor).
///
/// # Safety
/// `client` is a live handle; `descriptor` points to `len` floats; `matches` has room for `k`
/// entries; `count` is writable; `stats` is NULL or writable.
#[unsafe(no_mangle)]
#[allow(clippy::too_many_arguments)] // a C signature: the outputs are pointer arguments
pub unsafe extern "C" fn dejavu_query_descriptor(
    client: *mut DejavuClient,
    descriptor: *const f32,
    len: usize,
    k: u32,
    timeout_ms: u32,
    matches: *mut DejavuMatch,
    count: *mut usize,
    stats: *mut DejavuMapStats,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client) }?;
        // SAFETY: the caller's contract.
        unsafe { query_outputs(k, matches, count) }?;
        if descriptor.is_null() {
            return Err(null("descriptor"));
        }
        if len == 0 {
            return Err(Error::Argument("descriptor of length 0".into()));
        }
        // SAFETY: `len` floats at a non-null `descriptor` (caller's contract).
        let d = unsafe { std::slice::from_raw_parts(descriptor, len) };
        let reply = h.client.query_descriptor(d, k, ms(timeout_ms))?;
        // SAFETY: checked above, capacities by the caller's contract.
        unsafe { answer(&reply, k, matches, count, stats) };
        Ok(DEJAVU_OK)
    })
}

/// The map's statistics and the per-stage latency summaries of the running pipeline, into
/// `*out`. Waits at most `timeout_ms` for the mapper's answer; `DEJAVU_ERR_TIMEOUT` when none
/// came.
///
/// # Safety
/// `client` is a live handle; `out` points to a writable `dejavu_map_stats`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dejavu_stats(
    client: *mut DejavuClient,
    timeout_ms: u32,
    out: *mut DejavuMapStats,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client) }?;
        if out.is_null() {
            return Err(null("out"));
        }
        let reply = h.client.stats(ms(timeout_ms))?;
        // SAFETY: `out` is writable (caller's contract).
        unsafe { *out = DejavuMapStats::new(&reply.stats, &reply.stages) };
        Ok(DEJAVU_OK)
    })
}
