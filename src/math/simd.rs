//! The one way `math` picks an instruction set at run time: [`dispatch!`].
//!
//! A kernel is written once, as plain Rust over fixed-size arrays that LLVM vectorises, and
//! marked `#[inline(always)]` all the way down. `dispatch!` defines the function callers use:
//! it holds one copy of the kernel per listed set of CPU features, each compiled with those
//! features enabled (`#[target_feature]`), checks the features once per call
//! (`is_x86_feature_detected!`, a cached load) and runs the first copy the CPU supports, else
//! the baseline. One binary thus serves every x86-64; other targets build the baseline only.
//!
//! Adding a kernel:
//!
//! ```text
//! simd::dispatch! {
//!     /// What the kernel does (the doc of the function callers see).
//!     pub(crate) fn name(a: &[f32], out: &mut [f64]) -> u64;
//!     ["avx512f"] => name_body,              // tried first
//!     ["avx2", "fma"] => name_body_fma,      // every feature listed must be present
//!     _ => name_body,                        // the baseline, always last
//! }
//! ```
//!
//! - Each arm's right-hand side is any function (or generic instance, `body::<true>`) taking
//!   the same arguments. It should be `#[inline(always)]` down to its loops, or the copies all
//!   call one baseline-compiled function and gain nothing.
//! - Hand-written intrinsics go in a safe `#[target_feature(enable = "...")] fn` named in the
//!   arm of the same features (see `merge::trim::band`), never behind a check of their own.
//! - Whether two arms give the same bits is the kernel's business, and its doc says which: the
//!   merge kernels list no `fma` (without contraction every copy does the same operations in
//!   the same order, so a merge's bytes do not depend on the CPU); the leverage dots use FMA
//!   where present (one rounding per product instead of two; scores agree to far better than
//!   their 1e-9 checks).
//! - A test should run the baseline next to the dispatched function, so the copy the test
//!   machine picks is checked against the one every other machine may pick.

/// Defines a function that runs the fastest listed copy of a kernel the CPU supports; see the
/// module docs.
macro_rules! dispatch {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $params:tt;
        $($arms:tt)*
    ) => {
        $crate::math::simd::dispatch! {
            $(#[$meta])*
            $vis fn $name $params -> ();
            $($arms)*
        }
    };
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $params:tt -> $ret:ty;
        $([$($feature:tt),+] => $fast:expr,)*
        _ => $baseline:expr $(,)?
    ) => {
        $(#[$meta])*
        $vis fn $name $params -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                $($crate::math::simd::dispatch!(@arm [$($feature),+] $fast, $params -> $ret);)*
            }
            $crate::math::simd::dispatch!(@call $baseline, $params)
        }
    };
    (@arm [$($feature:tt),+] $fast:expr, ($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty) => {
        if $(std::arch::is_x86_feature_detected!($feature))&&+ {
            $(#[target_feature(enable = $feature)])+
            fn fast($($arg: $ty),*) -> $ret {
                $fast($($arg),*)
            }
            // SAFETY: the CPU has every feature `fast` is compiled for.
            return unsafe { fast($($arg),*) };
        }
    };
    (@call $f:expr, ($($arg:ident: $ty:ty),* $(,)?)) => {
        $f($($arg),*)
    };
}

pub(crate) use dispatch;
