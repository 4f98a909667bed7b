//! `cargo bench --bench perception`: the Ball Transporter's detection and training speed.

fn main() -> anyhow::Result<()> {
    let m = vcdn::bench::machine();
    println!(
        "CPU: {}, SIMD path: {}, {} threads, FMA peak {:.0} GFLOP/s",
        m.cpu, m.simd, m.threads, m.fma_peak_gflops
    );
    for r in vcdn::bench::perception_bench(5)? {
        println!(
            "{} at batch {}: {:.2} ms ({:.1}/s)",
            r.what, r.batch, r.ms, r.per_sec
        );
    }
    if let Some(mib) = vcdn::bench::peak_memory_mib() {
        println!("peak resident memory: {mib:.0} MiB");
    }
    Ok(())
}
