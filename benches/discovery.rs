//! `cargo bench --bench discovery`: graph inference from 100 frames and rollout speed.

fn main() -> anyhow::Result<()> {
    let m = vcdn::bench::machine();
    println!(
        "CPU: {}, SIMD path: {}, {} threads, FMA peak {:.0} GFLOP/s",
        m.cpu, m.simd, m.threads, m.fma_peak_gflops
    );
    for r in vcdn::bench::discovery_bench(5)? {
        println!(
            "{} at batch {}: {:.4} ms ({:.1}/s)",
            r.what, r.batch, r.ms, r.per_sec
        );
    }
    Ok(())
}
