//! # dejavu-c
//!
//! The C ABI of [`dejavu_client`] for C and C++ SLAM backends (ORB-SLAM3, VINS-Fusion, RTAB-Map
//! plug-ins): `libdejavu.so` / `libdejavu.a` with the header `include/dejavu.h`, which `cbindgen`
//! generates from these sources (build.rs; `tests/header.rs` checks that the checked-in copy is
//! current). The header is the reference: every function and field is documented there.
//!
//! Only plain `#[repr(C)]` structs of this crate ([`DejavuClosure`], [`DejavuMatch`],
//! [`DejavuMapStats`]), an opaque handle ([`DejavuClient`]), integers and C strings cross the
//! boundary, never a wire type. Every call returns a status code (`DEJAVU_OK`, a positive
//! outcome, or a negative `DEJAVU_ERR_*`); the text of the last failure on the calling thread is
//! [`dejavu_last_error`]. No panic crosses the boundary: one becomes `DEJAVU_ERR_INTERNAL`.

mod client;
mod status;
mod types;

pub use client::*;
pub use status::{
    DEJAVU_EMPTY, DEJAVU_ERR_ARGUMENT, DEJAVU_ERR_CONFIG, DEJAVU_ERR_INTERNAL, DEJAVU_ERR_IPC,
    DEJAVU_ERR_NOT_FINITE, DEJAVU_ERR_NOT_SUBSCRIBED, DEJAVU_ERR_PROTOCOL, DEJAVU_ERR_REFUSED,
    DEJAVU_ERR_TIMEOUT, DEJAVU_ERR_UNKNOWN_SEQ, DEJAVU_ERR_WRONG_DIM, DEJAVU_OK, DEJAVU_TERMINATED,
    dejavu_last_error, dejavu_status_name,
};
pub use types::*;
