//! The calls that fail before any pipeline is involved: a missing or invalid config, null
//! pointers, unknown flags. Each returns its status code and leaves a text naming the problem.

use std::ffi::{CStr, c_int};
use std::ptr::{null, null_mut};

use dejavu::*;

fn last_error() -> String {
    // SAFETY: dejavu_last_error returns a NUL-terminated string owned by this thread.
    unsafe { CStr::from_ptr(dejavu_last_error()) }.to_string_lossy().into_owned()
}

fn connect(path: &CStr, flags: u32) -> (c_int, *mut DejavuClient) {
    let mut h = std::ptr::dangling_mut::<DejavuClient>(); // connect must clear it on failure
    // SAFETY: a valid C string and out pointer.
    let rc = unsafe { dejavu_connect(path.as_ptr(), null(), flags, &mut h) };
    (rc, h)
}

#[test]
fn a_missing_or_invalid_config_is_a_config_error_naming_the_file() {
    let (rc, h) = connect(c"/nonexistent/dejavu.toml", 0);
    assert_eq!(rc, DEJAVU_ERR_CONFIG, "{}", last_error());
    assert!(h.is_null(), "out cleared on failure");
    assert!(last_error().contains("/nonexistent/dejavu.toml"), "{}", last_error());

    let dir = tempfile::tempdir().expect("a temporary folder");
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[system]\nprefixx = \"p\"\n").expect("the bad config is written");
    let path = std::ffi::CString::new(bad.as_os_str().as_encoded_bytes()).unwrap_or_default();
    let (rc, h) = connect(&path, 0);
    assert_eq!(rc, DEJAVU_ERR_CONFIG, "{}", last_error());
    assert!(h.is_null());
    assert!(last_error().contains("prefixx"), "the unknown key is named: {}", last_error());
}

#[test]
fn null_pointers_and_unknown_flags_are_argument_errors() {
    let mut h = null_mut();
    // SAFETY: null pointers are what is tested; the library checks them.
    unsafe {
        assert_eq!(dejavu_connect(null(), null(), 0, &mut h), DEJAVU_ERR_ARGUMENT);
        assert_eq!(last_error(), "config_path is a null pointer");
        assert_eq!(dejavu_connect(c"x.toml".as_ptr(), null(), 0, null_mut()), DEJAVU_ERR_ARGUMENT);
        assert_eq!(dejavu_wait(null_mut(), 0), DEJAVU_ERR_ARGUMENT);
        assert_eq!(last_error(), "client is a null pointer");
        let mut c = std::mem::MaybeUninit::<DejavuClosure>::uninit();
        assert_eq!(dejavu_next_closure(null_mut(), c.as_mut_ptr()), DEJAVU_ERR_ARGUMENT);
        let mut n = 7usize;
        let rc = dejavu_query_seq(null_mut(), 0, 1, 0, null_mut(), &mut n, null_mut());
        assert_eq!(rc, DEJAVU_ERR_ARGUMENT);
        let mut s = std::mem::MaybeUninit::<DejavuMapStats>::uninit();
        assert_eq!(dejavu_stats(null_mut(), 0, s.as_mut_ptr()), DEJAVU_ERR_ARGUMENT);
        dejavu_close(null_mut());
    }
    let (rc, h) = connect(c"/nonexistent/dejavu.toml", 0x100);
    assert_eq!(rc, DEJAVU_ERR_ARGUMENT, "{}", last_error());
    assert!(h.is_null());
    assert!(last_error().contains("unknown flags 0x100"), "{}", last_error());
}

#[test]
fn names_are_static_strings() {
    // SAFETY: static NUL-terminated strings.
    unsafe {
        assert_eq!(CStr::from_ptr(dejavu_status_name(DEJAVU_ERR_TIMEOUT)).to_str(), Ok("timeout"));
        assert_eq!(CStr::from_ptr(dejavu_status_name(12345)).to_str(), Ok("unknown"));
        assert_eq!(
            CStr::from_ptr(dejavu_decision_name(DEJAVU_DECISION_ACCEPTED)).to_str(),
            Ok("accepted")
        );
    }
    assert_eq!(dejavu_protocol_version(), dejavu_protocol::PROTOCOL_VERSION);
}
