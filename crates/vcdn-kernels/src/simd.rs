//! Which SIMD instruction set the kernels run on, chosen once per process at run time from
//! what the CPU supports, so that one binary (built for plain x86-64) uses AVX-512 where the
//! CPU has it and AVX2 + FMA elsewhere.
//!
//! The environment variable `VCDN_SIMD` caps the choice: `avx2` forces the AVX2 path on an
//! AVX-512 machine (to compare the two, or to measure against a library capped the same way),
//! `scalar` the portable path; a value the CPU cannot run falls back to the best it can.

use std::sync::OnceLock;

/// An instruction set the kernels have a path for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Portable Rust (any CPU).
    Scalar,
    /// 256-bit AVX2 with FMA (x86-64 since 2013).
    Avx2,
    /// 512-bit AVX-512F (recent Intel Xeons, AMD Zen 4 and later).
    Avx512,
}

impl Isa {
    /// The name `VCDN_SIMD` takes and benchmarks print.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The best instruction set this CPU runs.
    pub fn detected() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            if avx2 && std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Whether this CPU runs `self`.
    pub fn supported(self) -> bool {
        self <= Isa::detected()
    }

    /// Every path this CPU runs, the portable one first: what tests run on the same inputs to
    /// compare the paths.
    pub fn runnable() -> impl Iterator<Item = Isa> {
        [Isa::Scalar, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|isa| isa.supported())
    }
}

/// The instruction set the kernels use: the detected one, capped by `VCDN_SIMD`.
pub fn isa() -> Isa {
    static CHOSEN: OnceLock<Isa> = OnceLock::new();
    *CHOSEN.get_or_init(|| {
        let best = Isa::detected();
        match std::env::var("VCDN_SIMD").ok().as_deref() {
            Some("scalar") => Isa::Scalar,
            Some("avx2") => best.min(Isa::Avx2),
            _ => best,
        }
    })
}

/// Defines a function whose body is compiled three times, for AVX-512, for AVX2 + FMA and for
/// baseline x86-64 (or the target's baseline elsewhere), and runs the version its first
/// argument (an [`Isa`] the CPU supports, normally [`isa`]) names: plain loops that LLVM
/// auto-vectorises then use the widest vectors the CPU has, from one binary built without
/// `-C target-cpu`.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::simd::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                generic($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                generic($($arg),*)
            }
            assert!(isa.supported(), "{isa:?} is not supported by this CPU");
            match isa {
                // SAFETY: checked just above.
                #[cfg(target_arch = "x86_64")]
                $crate::simd::Isa::Avx512 => unsafe { avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::simd::Isa::Avx2 => unsafe { avx2($($arg),*) },
                _ => generic($($arg),*),
            }
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chosen_path_runs_here() {
        assert!(isa().supported());
        assert!(Isa::Scalar.supported());
        assert_eq!(Isa::Avx2.name(), "avx2");
    }
}
