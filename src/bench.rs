//! Throughput measurements behind `vcdn bench` and `cargo bench`: simulation and rendering
//! frames per second, the Fabric world, the Ball Transporter (detection and training steps)
//! and causal discovery (graph inference, refinement, rollouts). Each returns its numbers; the
//! callers print them.

use crate::error::{Error, Result};
use crate::sim::generate::{self, GenerateOptions};
use crate::sim::multibody::MultiBodyConfig;

/// One measurement.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimulateBench {
    /// Side of the rendered square frames, in pixels.
    pub size: u32,
    /// Worker threads the generation ran on (1, or every core).
    pub threads: usize,
    /// Frames simulated, rendered and written in all (episodes times frames per episode).
    pub frames: usize,
    /// Wall-clock seconds of the whole generation.
    pub secs: f64,
    /// Throughput: `frames / secs`.
    pub frames_per_sec: f64,
}

/// Measures simulate + render + write throughput for each size, on 1 thread and on all cores.
pub fn simulate_bench(episodes: usize, frames: usize, sizes: &[u32]) -> Result<Vec<SimulateBench>> {
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut thread_counts = vec![1];
    if all > 1 {
        thread_counts.push(all);
    }
    let mut out = Vec::new();
    for &size in sizes {
        for &threads in &thread_counts {
            let dir = tempfile::tempdir().map_err(Error::internal)?;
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
                .build()
                .map_err(Error::internal)?;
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

/// The cloth measurements of one episode.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ClothBench {
    /// The episode's garment, lowercase (`shirt`, `pants` or `towel`).
    pub garment: String,
    /// Particles of the garment's grid.
    pub particles: usize,
    /// Distance constraints between the particles.
    pub constraints: usize,
    /// Frames simulated (and rendered at each size).
    pub frames: usize,
    /// Physics alone.
    pub sim_frames_per_sec: f64,
    /// Rendering alone, per frame size.
    pub render_frames_per_sec: Vec<(u32, f64)>,
}

/// Simulates `episodes` cloth episodes of `frames` frames on this thread and renders them.
pub fn cloth_bench(episodes: usize, frames: usize) -> Result<Vec<ClothBench>> {
    use crate::sim::cloth::{simulate, ClothConfig};
    use crate::sim::cloth_render::render_cloth;
    let config = ClothConfig {
        num_frames: frames,
        ..Default::default()
    };
    let mut out = Vec::new();
    for e in 0..episodes {
        let start = std::time::Instant::now();
        let ep = simulate(&config, generate::episode_seed(1, e))?;
        let sim = start.elapsed().as_secs_f64();
        let mut render = Vec::new();
        for size in [64u32, 400] {
            let start = std::time::Instant::now();
            for t in 0..ep.num_frames() {
                std::hint::black_box(render_cloth(&ep, t, size));
            }
            render.push((size, ep.num_frames() as f64 / start.elapsed().as_secs_f64()));
        }
        out.push(ClothBench {
            garment: format!("{:?}", ep.garment.kind).to_lowercase(),
            particles: ep.num_particles(),
            constraints: ep.constraints.len(),
            frames: ep.num_frames(),
            sim_frames_per_sec: ep.num_frames() as f64 / sim,
            render_frames_per_sec: render,
        });
    }
    Ok(out)
}

/// Prints cloth measurements as a markdown table.
pub fn print_cloth(results: &[ClothBench]) {
    println!("| garment | particles | constraints | physics frames/s | render 64 px frames/s | render 400 px frames/s |");
    println!("|---|---|---|---|---|---|");
    for r in results {
        let at = |s: u32| {
            r.render_frames_per_sec
                .iter()
                .find(|(z, _)| *z == s)
                .map_or(f64::NAN, |(_, v)| *v)
        };
        println!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} |",
            r.garment,
            r.particles,
            r.constraints,
            r.sim_frames_per_sec,
            at(64),
            at(400)
        );
    }
}

/// The machine a measurement ran on: what every figure must be quoted with.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Machine {
    /// The CPU's model name (`/proc/cpuinfo`), or the architecture where that is unknown.
    pub cpu: String,
    /// The SIMD path the kernels run on (`avx512`, `avx2` or `scalar`; see `VCDN_SIMD`).
    pub simd: &'static str,
    /// Worker threads.
    pub threads: usize,
    /// The arithmetic ceiling of that path on those threads: GFLOP/s of independent
    /// register-only FMAs ([`vcdn_kernels::fma_peak_gflops`], best of 5), the roof every
    /// GFLOP/s figure is read against.
    pub fma_peak_gflops: f64,
}

/// The CPU, SIMD path, thread count and FMA peak of this process (the peak takes about
/// 0.1 s to measure).
pub fn machine() -> Machine {
    // Virtual machines often report a generic model name ("Intel(R) Xeon(R) Processor"):
    // family and model numbers tell the generations apart.
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let cpu = match (field("model name"), field("cpu family"), field("model")) {
        (Some(name), Some(family), Some(model)) => {
            format!("{name} (family {family}, model {model})")
        }
        (Some(name), _, _) => name,
        _ => std::env::consts::ARCH.to_string(),
    };
    let threads = rayon::current_num_threads();
    Machine {
        cpu,
        simd: vcdn_kernels::isa().name(),
        threads,
        fma_peak_gflops: vcdn_kernels::fma_peak_gflops(vcdn_kernels::isa(), threads, 5),
    }
}

/// One perception or discovery measurement.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PerceptionBench {
    /// What was measured, in words (e.g. `keypoint detection`).
    pub what: String,
    /// Batch size of each call: frames detected, training pairs, or rollouts.
    pub batch: usize,
    /// Median milliseconds per call.
    pub ms: f64,
    /// Frames per second (detection) or steps per second (training).
    pub per_sec: f64,
    /// Convolution operations per call, in GFLOP, where counted
    /// ([`PerceptionConfig::conv_flops`](crate::model::perception::PerceptionConfig::conv_flops)).
    pub gflop: Option<f64>,
}

/// Peak resident memory of this process so far, in MiB (Linux; `None` elsewhere).
pub fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn median_ms(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let start = std::time::Instant::now();
        f()?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// Measures the Ball Transporter: detection at batch 1 and 64, Adam training steps at 16 and 32.
pub fn perception_bench(repeats: usize) -> Result<Vec<PerceptionBench>> {
    use crate::model::perception::{PerceptionConfig, Transporter};
    use crate::train::perception::{PerceptionRun, PerceptionTrainOptions};
    use candle_core::{Device, Tensor};
    let device = Device::Cpu;
    let options = PerceptionTrainOptions {
        architecture: PerceptionConfig::ball(),
        steps: usize::MAX,
        batch: 16,
        lr: 1e-3,
        seed: 0,
        valid_every: 0,
        checkpoint_every: 0,
        valid_pairs: 0,
        pairs: Default::default(),
        inv_std_warmup: None,
        consistency: 0.0,
        revive_dead: false,
        appearance: 0.0,
        augment_codec: false,
    };
    let dir = tempfile::tempdir().map_err(Error::internal)?;
    let mut run = PerceptionRun::new(dir.path(), options, &device)?;
    let mut out = Vec::new();
    // Detection runs the inference path of a loaded checkpoint: BatchNorm folded once.
    let (detect_flops, train_flops) = PerceptionConfig::ball().conv_flops();
    let mut inference = run.model.clone();
    inference.freeze()?;
    for batch in [1usize, 64] {
        let x = Tensor::randn(0f32, 1.0, (batch, 3, 64, 64), &device)?;
        let ms = median_ms(repeats, || Ok(inference.keypoints(&x).map(|_| ())?))?;
        out.push(PerceptionBench {
            what: "keypoint detection".into(),
            batch,
            ms,
            per_sec: batch as f64 * 1e3 / ms,
            gflop: Some(batch as f64 * detect_flops / 1e9),
        });
    }
    for batch in [16usize, 32] {
        let s = Tensor::randn(0f32, 1.0, (batch, 3, 64, 64), &device)?;
        let t = Tensor::randn(0f32, 1.0, (batch, 3, 64, 64), &device)?;
        let ms = median_ms(repeats, || {
            let rec = run.model.reconstruct(&s, &t, true)?;
            let loss = Transporter::loss(&rec.output, &t)?;
            run.adam.step(&loss.backward()?)?;
            Ok(())
        })?;
        out.push(PerceptionBench {
            what: "training step (forward, backward, Adam)".into(),
            batch,
            ms,
            per_sec: 1e3 / ms,
            gflop: Some(batch as f64 * train_flops / 1e9),
        });
    }
    Ok(out)
}

/// Measures the inference + dynamics model at the shipped sizes with the Ball Transporter:
/// a graph from 100 frames (detection included, and without it), and rollout steps at batch
/// 1 and 64.
pub fn discovery_bench(repeats: usize) -> Result<Vec<PerceptionBench>> {
    use crate::model::discovery::{CausalConfig, CausalModel, Variant};
    use crate::model::graph::{seeded_linear_init, Topology};
    use crate::model::perception::{PerceptionConfig, Transporter};
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};
    let device = Device::Cpu;
    let pvars = VarMap::new();
    let mut perception = Transporter::new(
        PerceptionConfig::ball(),
        VarBuilder::from_varmap(&pvars, DType::F32, &device),
    )?;
    perception.freeze()?;
    // The variables, seeded; the model then runs on their values as constants.
    let varmap = VarMap::new();
    CausalModel::new(
        CausalConfig::ball(),
        Variant::Full,
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
    )?;
    seeded_linear_init(&varmap, 0)?;
    // Constant weights, as a loaded checkpoint gives (variables would keep the training path).
    let constants = crate::model::graph::constant_weights(&varmap);
    let model = CausalModel::new(
        CausalConfig::ball(),
        Variant::Full,
        VarBuilder::from_tensors(constants, DType::F32, &device),
    )?;
    let n = PerceptionConfig::ball().num_keypoints;
    let topology = Topology::new(n, &device)?;
    let frames = Tensor::randn(0f32, 1.0, (100, 3, 64, 64), &device)?;
    let mut out = Vec::new();
    let graph_of = |kp: &Tensor| -> Result<()> {
        let act = kp.zeros_like()?;
        model
            .posterior(&topology, kp, &act)?
            .logits
            .to_vec3::<f32>()?;
        Ok(())
    };
    let ms = median_ms(repeats, || {
        let kp = perception.keypoints(&frames)?.unsqueeze(0)?;
        graph_of(&kp)
    })?;
    out.push(PerceptionBench {
        what: "graph from 100 frames, detection included".into(),
        batch: 1,
        ms,
        per_sec: 1e3 / ms,
        gflop: None,
    });
    // Seeded keypoints, so that refinement makes the same number of passes in every run.
    let kp = seeded_keypoints(1, 100, n, 0, &device)?;
    let ms = median_ms(repeats, || graph_of(&kp))?;
    out.push(PerceptionBench {
        what: "graph from 100 frames of keypoints".into(),
        batch: 1,
        ms,
        per_sec: 1e3 / ms,
        gflop: None,
    });
    // Refinement scores candidate graphs by rollouts over the observed frames, from the
    // inference module's proposal until no pair changes (at least one sweep, at most the
    // configured number).
    let track = crate::model::tracks::Track::from_keypoints(
        "bench".into(),
        kp.squeeze(0)?
            .to_vec3::<f32>()?
            .into_iter()
            .map(|f| f.into_iter().map(|p| [p[0], p[1]]).collect())
            .collect(),
    );
    let refine = model.config.refine.clone().unwrap_or_default();
    let mut proposer = model.clone();
    proposer.config.refine = None;
    let proposal = crate::model::discovery::infer_graphs(&proposer, &[&track], 0, 100, &device)?;
    let mut passes = 0;
    let ms = median_ms(repeats, || {
        let refined = crate::model::refine::refine_types(
            &model.dynamics,
            &model.config.prior,
            &refine,
            &track,
            0..100,
            crate::model::refine::Proposal {
                types: &proposal[0].types,
                params: &proposal[0].params,
            },
            &device,
        )?;
        passes = refined.map_or(0, |r| r.passes);
        Ok(())
    })?;
    out.push(PerceptionBench {
        what: format!(
            "refinement of a graph from 100 frames ({}-step rollouts, stride {}, {passes} passes over the pairs)",
            refine.rollout, refine.stride
        ),
        batch: 1,
        ms,
        per_sec: 1e3 / ms,
        gflop: None,
    });
    let h = model.dynamics.config.history;
    for batch in [1usize, 64] {
        let kp = seeded_keypoints(batch, 100, n, batch as u64, &device)?;
        let act = kp.zeros_like()?;
        let post = model.posterior(&topology, &kp, &act)?;
        let graph = model.hard_graph(&post, &mut rand::rng())?;
        let hist = kp.narrow(1, 0, h)?;
        let steps = 40;
        let acts = act.narrow(1, 0, h + steps - 1)?;
        let ms = median_ms(repeats, || {
            let p = model
                .dynamics
                .rollout(&topology, &hist, &acts, &graph, steps)?;
            p[steps - 1].mean.to_vec3::<f32>()?;
            Ok(())
        })?;
        out.push(PerceptionBench {
            what: "rollout step (40-step rollout)".into(),
            batch,
            ms: ms / steps as f64,
            per_sec: (batch * steps) as f64 * 1e3 / ms,
            gflop: None,
        });
    }
    Ok(out)
}

/// Keypoints `[batch, frames, n, 2]` drawn from N(0, 0.3^2) with a seeded generator.
fn seeded_keypoints(
    batch: usize,
    frames: usize,
    n: usize,
    seed: u64,
    device: &candle_core::Device,
) -> Result<candle_core::Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f32> = (0..batch * frames * n * 2)
        .map(|_| 0.3 * rng.sample::<f32, _>(rand_distr::StandardNormal))
        .collect();
    Ok(candle_core::Tensor::from_vec(
        values,
        (batch, frames, n, 2),
        device,
    )?)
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
