//! `vcdn bench`: throughput measurements, also run by `cargo bench`.

use clap::{Args, Subcommand};

use crate::sim::generate::{self, GenerateOptions};
use crate::sim::multibody::MultiBodyConfig;

/// Arguments of `vcdn bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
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
}

/// One measurement.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimulateBench {
    pub size: u32,
    pub threads: usize,
    pub frames: usize,
    pub secs: f64,
    pub frames_per_sec: f64,
}

/// Measures simulate + render + write throughput for each size, on 1 thread and on all cores.
pub fn simulate_bench(
    episodes: usize,
    frames: usize,
    sizes: &[u32],
) -> anyhow::Result<Vec<SimulateBench>> {
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut thread_counts = vec![1];
    if all > 1 {
        thread_counts.push(all);
    }
    let mut out = Vec::new();
    for &size in sizes {
        for &threads in &thread_counts {
            let dir = tempfile::tempdir()?;
            let opts = GenerateOptions {
                config: MultiBodyConfig {
                    num_frames: frames,
                    ..Default::default()
                },
                episodes,
                seed: 1,
                size,
                valid_fraction: 0.0,
            };
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            let target = dir.path().join("data");
            let start = std::time::Instant::now();
            pool.install(|| generate::generate(&target, &opts, false, &|| ()))?;
            let secs = start.elapsed().as_secs_f64();
            let total = episodes * frames;
            out.push(SimulateBench {
                size,
                threads,
                frames: total,
                secs,
                frames_per_sec: total as f64 / secs,
            });
        }
    }
    Ok(out)
}

/// Prints measurements as a markdown table.
pub fn print_simulate(results: &[SimulateBench]) {
    println!("| frame size | threads | frames | seconds | frames/s |");
    println!("|---|---|---|---|---|");
    for r in results {
        println!(
            "| {0}x{0} | {1} | {2} | {3:.2} | {4:.0} |",
            r.size, r.threads, r.frames, r.secs, r.frames_per_sec
        );
    }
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
    }
    Ok(())
}
