//! The command line: one file per subcommand (and [`common`] for the arguments and printing
//! several share). Each parses its arguments, calls the library and prints; none holds domain
//! logic, and none imports another subcommand's file.

use clap::{Parser, Subcommand};

pub mod bench;
pub mod calibrate;
pub mod common;
pub mod counterfactual;
pub mod demo;
pub mod eval;
pub mod figure;
pub mod infer;
pub mod keypoints;
pub mod render;
pub mod rollout;
pub mod session;
pub mod simulate;
pub mod train;
pub mod view;

/// vcdn: discover the causal structure of physical systems from video (V-CDN), and inspect
/// every stage of it in Rerun.
#[derive(Debug, Parser)]
#[command(name = "vcdn", version, about, long_about = None)]
pub struct Cli {
    /// The subcommand to run, with its arguments.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The tour: simulate a fresh episode, run the shipped checkpoints, record the rollout and
    /// one counterfactual in recordings/demo.rrd.
    Demo(demo::DemoArgs),
    /// Simulate Multi-Body (rapier2d) or, with --env cloth, Fabric episodes and render their
    /// frames, in the reference's dataset layout (OUT/N/fig_T.png, OUT/N.json,
    /// OUT/manifest.json).
    Simulate(simulate::SimulateArgs),
    /// Render the ground truth of an episode (vcdn or reference N.json, reference N.h5) to frames.
    Render(render::RenderArgs),
    /// Show the ground truth of an episode in Rerun (frames, balls, true graph, trails, speeds).
    View(view::ViewArgs),
    /// Detect keypoints on a video with a perception checkpoint (JSON and/or Rerun).
    Keypoints(keypoints::KeypointsArgs),
    /// Infer the causal graph of a video: per keypoint pair, the probability of each relation
    /// and the edge parameter.
    Infer(infer::InferArgs),
    /// Infer the graph of an episode, roll the dynamics out and record predicted versus true
    /// futures.
    Rollout(rollout::RolloutArgs),
    /// Edit edges of the inferred graph and re-roll from the same history (re-simulating the
    /// truth of simulated episodes); factual and counterfactual side by side.
    Counterfactual(counterfactual::CounterfactualArgs),
    /// An interactive counterfactual session: edit edges, re-roll, compare branches.
    Session(session::SessionArgs),
    /// Measure a checkpoint against ground truth on a dataset folder, from pixels.
    Eval(eval::EvalArgs),
    /// Fit the temperature of a checkpoint's graph posterior on validation episodes, so that
    /// its edge probabilities are calibrated.
    Calibrate(calibrate::CalibrateArgs),
    /// Paper-style figures (PNG, SVG, GIF): keypoint panels, discovery-and-prediction
    /// panels, counterfactual panels, evaluation curves.
    Figure(figure::FigureArgs),
    /// Train a module resumably: perception (Transporter keypoints) or dynamics (the
    /// inference and dynamics modules, or the no-inference baseline).
    // Boxed: the training options are by far the largest arguments.
    Train(Box<train::TrainArgs>),
    /// Measure throughput: simulation and rendering, the Fabric world, the Transporter
    /// (detection, training steps) and causal discovery (graphs, refinement, rollouts).
    Bench(bench::BenchArgs),
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    crate::interrupt::install();
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Render(args) => render::run(args),
        Command::View(args) => view::run(args),
        Command::Keypoints(args) => keypoints::run(args),
        Command::Infer(args) => infer::run(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Counterfactual(args) => counterfactual::run(args),
        Command::Session(args) => session::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Figure(args) => figure::run(args),
        Command::Train(args) => train::run(*args),
        Command::Bench(args) => bench::run(args),
    }
}
