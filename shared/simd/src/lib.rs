//! # dejavu-simd
//!
//! Runtime CPU-feature dispatch shared by dejavu-engine, dejavu-image and dejavu-index.
//!
//! The workspace builds for baseline x86-64 (SSE2), so plain loops vectorise only 4 wide. Two
//! ways to use wider vectors where the CPU has them:
//!
//! - [`features`]: which instruction-set extensions this CPU has, detected once per process.
//!   A kernel checks the one it was compiled for, then calls its `#[target_feature]` version.
//! - [`simd`]: runs a closure inside a function compiled with AVX-512 (or AVX2 + FMA) enabled;
//!   the closure and the `#[inline(always)]` helpers it calls are inlined there and LLVM
//!   vectorises them for the wider registers.
//!
//! Neither changes results: only the vector width of the loops changes, no fast-math.

#![warn(missing_docs)]

use std::sync::OnceLock;

/// The instruction-set extensions the kernels dispatch on. All `false` off x86-64.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Features {
    /// AVX2 (256-bit integer and float vectors).
    pub avx2: bool,
    /// Fused multiply-add (with AVX2: the x86-64-v3 level).
    pub fma: bool,
    /// AVX-512 Foundation (512-bit float and 32/64-bit integer vectors).
    pub avx512f: bool,
    /// AVX-512 byte and word instructions.
    pub avx512bw: bool,
    /// AVX-512 vector neural network instructions (byte dot products).
    pub avx512vnni: bool,
}

impl Features {
    /// Detects the features of this CPU (uncached: use [`features`]).
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            Self {
                avx2: std::arch::is_x86_feature_detected!("avx2"),
                fma: std::arch::is_x86_feature_detected!("fma"),
                avx512f: std::arch::is_x86_feature_detected!("avx512f"),
                avx512bw: std::arch::is_x86_feature_detected!("avx512bw"),
                avx512vnni: std::arch::is_x86_feature_detected!("avx512vnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Self::default()
        }
    }
}

/// The features of this CPU, detected on the first call and cached for the process.
#[inline]
pub fn features() -> Features {
    static FEATURES: OnceLock<Features> = OnceLock::new();
    *FEATURES.get_or_init(Features::detect)
}

/// Runs `f` compiled for the best instruction set this CPU offers: AVX-512 where [`features`]
/// has AVX-512F, else AVX2 + FMA where it has both, else the baseline (same results: only the
/// vector width of the loops inside changes, no fast-math).
#[inline(always)]
pub fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        let cpu = features();
        if cpu.avx512f {
            #[target_feature(
                enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,bmi1,bmi2,lzcnt,popcnt"
            )]
            fn v4<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            // SAFETY: the CPU has these features (checked just above).
            return unsafe { v4(f) };
        }
        if cpu.avx2 && cpu.fma {
            #[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
            fn v3<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            // SAFETY: the CPU has these features (checked just above).
            return unsafe { v3(f) };
        }
    }
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_is_cached_and_matches_std() {
        assert_eq!(features(), Features::detect());
        #[cfg(target_arch = "x86_64")]
        assert_eq!(features().avx2, std::arch::is_x86_feature_detected!("avx2"));
    }

    #[test]
    fn simd_runs_the_closure_once_with_its_result() {
        let mut calls = 0;
        let v = simd(|| {
            calls += 1;
            (1..=100u32).map(|x| x as f32 * 0.5).sum::<f32>()
        });
        assert_eq!((v, calls), (2525.0, 1));
    }
}
