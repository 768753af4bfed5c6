//! Runtime CPU-feature dispatch for our own loops (pooling, LRN, im2col, bias + activation).
//!
//! The workspace builds for baseline x86-64 (SSE2), so plain loops vectorise only 4 wide. [`simd`]
//! runs a closure inside a function compiled with AVX-512 (or AVX2 + FMA) enabled when the CPU has
//! it: the closure and the `#[inline(always)]` helpers it calls are inlined there and LLVM
//! vectorises them for the wider registers. Detection is cached by `std`.

/// Runs `f` compiled for the best instruction set this CPU offers (same results: only the
/// vector width of the loops inside changes, no fast-math).
#[inline(always)]
pub fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[target_feature(
                enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma,bmi1,bmi2,lzcnt,popcnt"
            )]
            fn v4<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            // SAFETY: the CPU has these features (checked just above).
            return unsafe { v4(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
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
