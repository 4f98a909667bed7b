//! The machine's single-precision arithmetic ceiling on a SIMD path: independent fused
//! multiply-adds on registers only, on every thread at once. It is the roof a convolution's
//! GFLOP/s are read against.
//!
//! Why not a GEMM: a library's GEMM is one implementation on one CPU (PyTorch's `torch.mm`
//! reaches 177 GFLOP/s on an AMD EPYC of family 26 where vcdn's direct convolution reaches
//! 293), so "percent of the GEMM" can pass 100%; registers-only FMAs cannot be beaten by any
//! kernel on the same path.

use std::time::Instant;

use crate::simd::Isa;

/// Independent accumulators per thread: more than FMA latency (4 cycles) times FMA pipes
/// (2) on current x86 cores, so the loop is bound by throughput, not by the chain.
const CHAINS: usize = 12;
/// Loop iterations per timed call (each: `CHAINS` FMAs of one vector).
const ITERATIONS: usize = 1 << 20;

/// GFLOP/s of `threads` threads each running independent FMAs on `isa`'s vectors (2 FLOP per
/// lane per FMA; on the scalar path a multiply and an add per f32): the best of `tries`
/// timings of all threads started together.
pub fn fma_peak_gflops(isa: Isa, threads: usize, tries: usize) -> f64 {
    let threads = threads.max(1);
    let flops = (2 * lanes(isa) * CHAINS * ITERATIONS * threads) as f64;
    let mut best = f64::INFINITY;
    for _ in 0..tries.max(1) {
        let start = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| std::hint::black_box(fma_loop(isa, std::hint::black_box(ITERATIONS))));
            }
        });
        best = best.min(start.elapsed().as_secs_f64());
    }
    flops / best / 1e9
}

/// f32 lanes of one of `fma_loop`'s accumulators on `isa`.
fn lanes(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 16,
        Isa::Avx2 => 8,
        Isa::Scalar => 1,
    }
}

/// `ITERATIONS` rounds of `CHAINS` independent `acc = acc * a + b` on `isa`'s vectors; returns
/// a sum of the accumulators so that none of the work can be left out.
fn fma_loop(isa: Isa, iterations: usize) -> f32 {
    assert!(isa.supported(), "{isa:?} is not supported by this CPU");
    match isa {
        // SAFETY: the CPU supports the path (checked above).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::fma512(iterations) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::fma256(iterations) },
        _ => scalar(iterations),
    }
}

fn scalar(iterations: usize) -> f32 {
    let (a, b) = (
        std::hint::black_box(0.999_999f32),
        std::hint::black_box(1e-7f32),
    );
    let mut acc = [1.0f32; CHAINS];
    for _ in 0..iterations {
        for v in &mut acc {
            *v = *v * a + b;
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::CHAINS;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn fma512(iterations: usize) -> f32 {
        let a = _mm512_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..iterations {
            for v in &mut acc {
                *v = _mm512_fmadd_ps(*v, a, b);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma256(iterations: usize) -> f32 {
        let a = _mm256_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..iterations {
            for v in &mut acc {
                *v = _mm256_fmadd_ps(*v, a, b);
            }
        }
        let mut lanes = [0f32; 8];
        let mut sum = 0.0;
        for v in acc {
            _mm256_storeu_ps(lanes.as_mut_ptr(), v);
            sum += lanes.iter().sum::<f32>();
        }
        sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every path this CPU runs gives a positive, finite figure, and a wider path is not
    /// slower than the scalar one (its vectors carry 8 or 16 lanes).
    #[test]
    fn every_supported_path_measures_a_peak() {
        let scalar = fma_peak_gflops(Isa::Scalar, 1, 2);
        assert!(scalar.is_finite() && scalar > 0.0, "{scalar}");
        for isa in [Isa::Avx2, Isa::Avx512] {
            if isa.supported() {
                let peak = fma_peak_gflops(isa, 1, 2);
                assert!(
                    peak.is_finite() && peak > scalar,
                    "{isa:?}: {peak} vs {scalar}"
                );
            }
        }
    }

    /// The loop's arithmetic is what it claims: the scalar chain's closed form.
    #[test]
    fn the_loop_computes_its_chains() {
        let n = 1000;
        let (a, b) = (0.999_999f64, 1e-7f64);
        let one = (0..n).fold(1.0f64, |v, _| v * a + b);
        let expected = (CHAINS as f64 * one) as f32;
        for isa in Isa::runnable() {
            let got = fma_loop(isa, n) / lanes(isa) as f32;
            assert!(
                (got - expected).abs() < 1e-4 * expected,
                "{isa:?}: {got} vs {expected}"
            );
        }
    }
}
