//! # dejavu-protocol
//!
//! The iceoryx2 protocol: every service name, service setting and message layout (repr(C) headers with a protocol version).
