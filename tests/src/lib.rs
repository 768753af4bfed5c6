//! # dejavu-tests
//!
//! Integration tests across the real dejavu processes.
