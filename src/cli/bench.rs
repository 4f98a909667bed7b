//! `vcdn bench`: throughput measurements (the routines live in [`crate::bench`], which
//! `cargo bench` runs too).

use clap::{Args, Subcommand};

use crate::bench::{
    cloth_bench, discovery_bench, machine, peak_memory_mib, perception_bench, print_cloth,
    print_simulate, simulate_bench, PerceptionBench,
};
/// Arguments of `vcdn bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Which measurement to run.
    #[command(subcommand)]
    pub what: BenchWhat,
}

/// What to measure.
#[derive(Debug, Subcommand)]
pub enum BenchWhat {
    /// Frames per second of simulate + render + write (5 balls), on one core and on all cores.
    Simulate {
        /// Episodes per measurement.
        #[arg(long, default_value_t = 16)]
        episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 500)]
        frames: usize,
        /// Frame sizes to measure, comma-separated.
        #[arg(long, default_value = "64,110")]
        sizes: String,
    },
    /// The Ball Transporter (n_kp 5, nf 16): keypoint detection frames/s at batch 1 and 64,
    /// training-step time at batch 16 and 32, and peak memory.
    Perception {
        /// Timed repetitions of each measurement (after one warm-up).
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
        repeats: u64,
        /// Print one JSON object (machine and measurements) instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// The Fabric world: physics frames/s (particles and constraints counted) and rendering
    /// frames/s at 64 and 400 pixels, one core.
    Cloth {
        /// Episodes (each of its own garment) per measurement.
        #[arg(long, default_value_t = 6)]
        episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 300)]
        frames: usize,
    },
    /// Causal discovery at the shipped sizes (5 keypoints): inferring a graph from 100 frames
    /// (perception included) and rollout steps per second, at batch 1 and batched.
    Discovery {
        /// Timed repetitions of each measurement (after one warm-up).
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
        repeats: u64,
        /// Print one JSON object (machine and measurements) instead of the table.
        #[arg(long)]
        json: bool,
    },
}

/// Runs `vcdn bench`.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchWhat::Simulate {
            episodes,
            frames,
            sizes,
        } => {
            let sizes: Vec<u32> = sizes
                .split(',')
                .map(|s| s.trim().parse())
                .collect::<Result<_, _>>()
                .map_err(|_| {
                    anyhow::anyhow!("--sizes: '{sizes}' is not a comma-separated list of sizes")
                })?;
            print_simulate(&simulate_bench(episodes, frames, &sizes)?);
        }
        BenchWhat::Cloth { episodes, frames } => {
            anyhow::ensure!(
                episodes > 0 && frames > 0,
                "give at least 1 episode of 1 frame"
            );
            print_cloth(&cloth_bench(episodes, frames)?);
        }
        BenchWhat::Discovery { repeats, json } => {
            report(&discovery_bench(repeats as usize)?, json, |what| {
                if what.starts_with("rollout") {
                    "keypoint-graph steps/s"
                } else {
                    "graphs/s"
                }
            })?;
        }
        BenchWhat::Perception { repeats, json } => {
            report(&perception_bench(repeats as usize)?, json, |what| {
                if what.starts_with("training") {
                    "steps/s"
                } else {
                    "frames/s"
                }
            })?;
        }
    }
    Ok(())
}

/// Prints perception or discovery measurements with the machine they ran on: a markdown table
/// (with the convolutions' GFLOP/s where counted) and the peak memory, or one JSON object.
fn report(
    results: &[PerceptionBench],
    json: bool,
    unit: fn(&str) -> &'static str,
) -> anyhow::Result<()> {
    let machine = machine();
    let peak = peak_memory_mib();
    if json {
        let out = serde_json::json!({
            "machine": machine,
            "results": results,
            "peak_memory_mib": peak,
        });
        println!("{}", serde_json::to_string(&out)?);
        return Ok(());
    }
    println!(
        "CPU: {}, SIMD path: {} (VCDN_SIMD caps it), {} threads, FMA peak {:.0} GFLOP/s\n",
        machine.cpu, machine.simd, machine.threads, machine.fma_peak_gflops
    );
    println!("| measurement | batch | ms per call | per second | conv GFLOP/s | % of FMA peak |");
    println!("|---|---|---|---|---|---|");
    for r in results {
        let (rate, roof) = r.gflop.map_or(("-".into(), "-".into()), |g| {
            let rate = g * 1e3 / r.ms;
            (
                format!("{rate:.0}"),
                format!("{:.0}%", 100.0 * rate / machine.fma_peak_gflops),
            )
        });
        println!(
            "| {} | {} | {} | {:.1} {} | {rate} | {roof} |",
            r.what,
            r.batch,
            milliseconds(r.ms),
            r.per_sec,
            unit(&r.what)
        );
    }
    if let Some(mib) = peak {
        println!("\npeak resident memory: {mib:.0} MiB");
    }
    Ok(())
}

/// Milliseconds with three significant digits (a fused rollout step takes microseconds).
fn milliseconds(ms: f64) -> String {
    if ms >= 100.0 {
        format!("{ms:.0}")
    } else if ms >= 1.0 {
        format!("{ms:.2}")
    } else {
        format!("{ms:.3}")
    }
}
