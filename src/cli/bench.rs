//! `vcdn bench`: throughput measurements (the routines live in [`crate::bench`], which
//! `cargo bench` runs too).

use clap::{Args, Subcommand};

use crate::bench::{
    cloth_bench, discovery_bench, peak_memory_mib, perception_bench, print_cloth, print_simulate,
    simulate_bench,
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
        #[arg(long, default_value_t = 5)]
        repeats: usize,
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
        #[arg(long, default_value_t = 5)]
        repeats: usize,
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
        BenchWhat::Discovery { repeats } => {
            let results = discovery_bench(repeats)?;
            println!("| measurement | batch | ms per call | per second |");
            println!("|---|---|---|---|");
            for r in &results {
                let unit = if r.what.starts_with("rollout") {
                    "keypoint-graph steps/s"
                } else {
                    "graphs/s"
                };
                println!(
                    "| {} | {} | {:.2} | {:.1} {unit} |",
                    r.what, r.batch, r.ms, r.per_sec
                );
            }
        }
        BenchWhat::Perception { repeats } => {
            let results = perception_bench(repeats)?;
            println!("| measurement | batch | ms per call | per second |");
            println!("|---|---|---|---|");
            for r in &results {
                let unit = if r.what.starts_with("training") {
                    "steps/s"
                } else {
                    "frames/s"
                };
                println!(
                    "| {} | {} | {:.2} | {:.1} {unit} |",
                    r.what, r.batch, r.ms, r.per_sec
                );
            }
            if let Some(mib) = peak_memory_mib() {
                println!("\npeak resident memory: {mib:.0} MiB");
            }
        }
    }
    Ok(())
}
