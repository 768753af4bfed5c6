//! Helpers shared by the wgpu integration tests: which adapter to run on, the skip rule
//! ([`missing`]), and the relative L2 error every parity check uses.

use dejavu_engine_wgpu::{AdapterChoice, probe};

/// The software adapter, or a hardware GPU when `DEJAVU_TEST_ADAPTER=hardware` (gpu-bench.sh).
pub fn choice() -> AdapterChoice {
    match std::env::var("DEJAVU_TEST_ADAPTER").as_deref() {
        Ok("hardware") => AdapterChoice::Hardware,
        _ => AdapterChoice::Software,
    }
}

pub use dejavu_dataset::test_support::missing;

/// Whether the adapter of [`choice`] can be created here ([`missing`] when not).
pub fn have_adapter() -> bool {
    match probe(choice()) {
        Ok(a) => {
            eprintln!("adapter: {a}");
            true
        }
        Err(e) => {
            missing(&format!("no {:?} wgpu adapter can be created here: {e}", choice()));
            false
        }
    }
}

/// Relative L2 error `||a − b|| / ||b||`.
pub fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}
