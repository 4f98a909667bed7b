//! Arguments and printing shared by several subcommands (no subcommand imports another).

use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::Device;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use rerun::RecordingStream;

use crate::data::dataset::{list_episodes, Dataset, EpisodeEntry};
use crate::inspect::graph::NamedPair;
use crate::inspect::source::{SimulationSpec, Source, SourceSpec, World};
use crate::inspect::{Branch, InspectOptions, Inspection, Models};
use crate::model::checkpoint::{load_perception, Checkpoint, LoadedPerception, PERCEPTION_FILE};
use crate::model::tracks::{load_tracks_selecting, Track};
use crate::viz::paths;
use crate::viz::recording::{Recording, Sink};

/// Where to send a Rerun recording; the flags of `rerun::clap::RerunArgs`, except that
/// `--save` writes atomically (a temporary file renamed into place when complete).
#[derive(Debug, Clone, Default, Args)]
pub struct RecordingArgs {
    /// Write the recording to this .rrd file (open it with `rerun FILE.rrd`).
    #[arg(long, value_name = "FILE.rrd")]
    pub save: Option<PathBuf>,
    /// Start a Rerun viewer and stream to it (needs `rerun` on PATH: pip install rerun-sdk==0.36.3).
    #[arg(long)]
    pub spawn: bool,
    /// Stream to a running Rerun viewer (default URL rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub connect: Option<String>,
    /// Write the recording stream to standard output (pipe it into `rerun -`).
    #[arg(long)]
    pub stdout: bool,
}

impl RecordingArgs {
    /// The chosen sink; `default` applies when no flag was given.
    pub fn sink(&self, default: Option<Sink>) -> Option<Sink> {
        if self.stdout {
            Some(Sink::Stdout)
        } else if let Some(path) = &self.save {
            Some(Sink::Save(path.clone()))
        } else if let Some(url) = &self.connect {
            Some(Sink::Connect((!url.is_empty()).then(|| url.clone())))
        } else if self.spawn {
            Some(Sink::Spawn)
        } else {
            default
        }
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>10} [{bar:40.cyan/blue}] {pos}/{len} ({per_sec}, ETA {eta})",
        )
        .expect("static progress template")
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// What a training shows as it runs, the same for every module: a progress bar (where there is
/// no terminal, a background run writing a log, a line every 50 steps instead), lines above
/// it, and the curves in the Rerun recording. A failing recording does not stop the training:
/// its first error is kept and fails the run once the checkpoint is written.
pub struct TrainingProgress {
    bar: ProgressBar,
    rec: Option<Recording>,
    error: Option<anyhow::Error>,
}

impl TrainingProgress {
    /// For a run of `total` steps with `done` done, recording into `rec`. A resumed run's bar
    /// starts at its step, so that the ETA is the rate of this run's steps (the bar counting
    /// the resumed steps as done in no time had every ETA of a resumed run at zero).
    pub fn new(total: usize, done: usize, rec: Option<Recording>) -> Self {
        let bar = progress(total as u64, "training");
        bar.set_position(done as u64);
        bar.reset_eta();
        TrainingProgress {
            bar,
            rec,
            error: None,
        }
    }

    /// Training step `step` of `total` with loss `loss` (shown with `digits` decimals).
    pub fn step(&mut self, step: usize, total: usize, loss: f64, digits: usize) {
        self.bar.set_length(total as u64);
        self.bar.set_position(step as u64);
        self.bar.set_message(format!("loss {loss:.digits$}"));
        if self.bar.is_hidden() && (step.is_multiple_of(50) || step == total) {
            let eta = self.bar.eta().as_secs();
            eprintln!(
                "step {step}/{total}: loss {loss:.0$} (ETA {1}h{2:02}m)",
                digits + 1,
                eta / 3600,
                eta / 60 % 60
            );
        }
        self.record(step, |rec| {
            Ok(rec.log(paths::TRAIN_LOSS, &rerun::Scalars::single(loss))?)
        });
    }

    /// A line above the bar (on stderr where the bar is hidden: a hidden bar drops it).
    pub fn println(&self, line: &str) {
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }

    /// Logs into the recording (if any) at training step `step`, keeping the first error.
    pub fn record(
        &mut self,
        step: usize,
        log: impl FnOnce(&RecordingStream) -> anyhow::Result<()>,
    ) {
        let Some(rec) = &self.rec else { return };
        rec.rec.set_time_sequence(paths::TIMELINE_STEP, step as i64);
        if let Err(e) = log(&rec.rec) {
            self.error.get_or_insert(e);
        }
    }

    /// Clears the bar and closes the recording; the recording's first error fails the run.
    pub fn finish(self) -> anyhow::Result<()> {
        self.bar.finish_and_clear();
        if let Some(e) = self.error {
            return Err(e.context("training finished, but the recording failed"));
        }
        if let Some(rec) = self.rec {
            rec.finish()?;
        }
        Ok(())
    }
}

/// `--checkpoint PATH`, or the shipped Ball checkpoint built into the binary.
pub fn checkpoint_or_shipped(path: Option<&Path>) -> anyhow::Result<Checkpoint> {
    Ok(Checkpoint::or_shipped(path)?)
}

/// Parses `A..B` against `len` frames into a half-open range (either end may be left out); a
/// malformed or impossible range is a usage error.
pub fn parse_range(spec: &str, len: usize) -> anyhow::Result<Range<usize>> {
    let usage = |m: String| -> anyhow::Error { crate::Error::usage(m).into() };
    let (a, b) = spec.split_once("..").ok_or_else(|| {
        usage(format!(
            "malformed frame range '{spec}' (expected A..B, e.g. 0..100)"
        ))
    })?;
    let num = |s: &str, default: usize| -> anyhow::Result<usize> {
        if s.trim().is_empty() {
            Ok(default)
        } else {
            s.trim().parse().map_err(|_| {
                usage(format!(
                    "malformed frame range '{spec}': '{s}' is not a frame number"
                ))
            })
        }
    };
    let (a, b) = (num(a, 0)?, num(b, len)?);
    if a >= b || b > len {
        return Err(usage(format!(
            "frame range {a}..{b} is empty or beyond the video's {len} frames"
        )));
    }
    Ok(a..b)
}

/// `--video PATH` or `--simulate [--seed S] [--balls N] [--sim-frames T] [--size PX] [--env E]`.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    /// Video to inspect: a frame folder (a dataset's `DIR/N` brings its episode `DIR/N.json`
    /// along), an animated GIF, or a video file (through ffmpeg).
    #[arg(long, conflicts_with = "simulate")]
    pub video: Option<PathBuf>,
    /// Simulate a fresh Multi-Body episode instead (ground truth included).
    #[arg(long)]
    pub simulate: bool,
    /// Seed of the simulated episode.
    #[arg(long, default_value_t = 0, requires = "simulate")]
    pub seed: u64,
    /// Balls of the simulated episode.
    #[arg(long, default_value_t = 5, requires = "simulate", value_parser = ranges::count(2, crate::sim::multibody::MAX_BALLS as u64))]
    pub balls: usize,
    /// Frames of the simulated episode.
    #[arg(long, default_value_t = 150, requires = "simulate", value_parser = ranges::count(1, crate::sim::multibody::MAX_FRAMES as u64))]
    pub sim_frames: usize,
    /// Frame size of the simulated episode (pixels).
    #[arg(long, default_value_t = 110, requires = "simulate", value_parser = ranges::frame_size())]
    pub size: u32,
    /// World of the simulated episode: ball (Multi-Body, with ground truth and
    /// re-simulated counterfactuals) or cloth (a garment dragged on a table; the drags are
    /// the actions).
    #[arg(long, default_value = "ball", value_parser = ["ball", "cloth"], requires = "simulate")]
    pub env: String,
}

impl SourceArgs {
    /// What to inspect.
    pub fn spec(&self) -> anyhow::Result<SourceSpec> {
        match (&self.video, self.simulate) {
            (Some(path), _) => Ok(SourceSpec::Video(path.clone())),
            (None, true) => Ok(SourceSpec::Simulated(SimulationSpec {
                world: if self.env == "cloth" {
                    World::Cloth
                } else {
                    World::Ball
                },
                seed: self.seed,
                balls: self.balls,
                frames: self.sim_frames,
                size: self.size,
            })),
            (None, false) => anyhow::bail!("give a source: --video PATH or --simulate"),
        }
    }

    /// Opens the video or runs the simulation.
    pub fn open(&self) -> anyhow::Result<Source> {
        Ok(Source::open(&self.spec()?)?)
    }
}

/// Arguments shared by the inspection commands.
#[derive(Debug, Clone, Args)]
pub struct InspectArgs {
    /// Checkpoint folder with perception and inference + dynamics weights (default: the
    /// shipped Ball checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The video or simulated episode to inspect.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Frames the graph is inferred from, `A..B` (default `0..100`, shortened to leave room
    /// for the history and one predicted frame).
    #[arg(long, value_name = "A..B")]
    pub observe: Option<String>,
    /// History frames before the rollout (must be the model's; default the model's).
    #[arg(long, value_parser = ranges::count(2, 50))]
    pub history: Option<usize>,
    /// Predicted frames.
    #[arg(long, default_value_t = 40, value_parser = ranges::count(1, 10_000))]
    pub steps: usize,
}

impl InspectArgs {
    /// Loads the models of `--checkpoint` (the shipped Ball checkpoint by default): quick, so
    /// that commands check what depends on them before the source is opened.
    pub fn models(&self) -> anyhow::Result<Models> {
        let checkpoint = checkpoint_or_shipped(self.checkpoint.as_deref())?;
        Ok(Models::load(&checkpoint, &candle_core::Device::Cpu)?)
    }

    /// Loads the models, opens the source, detects keypoints and infers the graph.
    pub fn prepare(&self) -> anyhow::Result<Inspection> {
        self.inspect(self.models()?, true)
    }

    /// Opens the source, detects keypoints with `models` and infers the graph, with or
    /// without the checkpoint's refinement.
    pub fn inspect(&self, models: Models, refine: bool) -> anyhow::Result<Inspection> {
        let source = self.source.open()?;
        let observe = match &self.observe {
            Some(spec) => Some(parse_range(spec, source.frames.len())?),
            None => None,
        };
        let options = InspectOptions {
            observe,
            history: self.history,
            steps: self.steps,
            refine,
        };
        prepare(models, source, &options)
    }
}

/// The edits `specs` (`I-J=RELATION[:KEY=VALUE]`) over the keypoints `models` detect.
pub fn parse_edits(
    specs: &[String],
    models: &Models,
) -> anyhow::Result<Vec<crate::data::edit::Edit>> {
    let nodes = models.perception.config.num_keypoints;
    specs
        .iter()
        .map(|e| {
            crate::data::edit::Edit::parse(e, nodes)
                .map_err(|err| crate::Error::usage(err.to_string()).into())
        })
        .collect()
}

/// An error before any work when `--baseline` is asked of a checkpoint without one.
pub fn require_baseline(models: &Models) -> anyhow::Result<()> {
    if models.baseline.is_none() {
        anyhow::bail!(
            "{} has no baseline weights (train them with `vcdn train dynamics --variant baseline`)",
            models.checkpoint.label()
        );
    }
    Ok(())
}

/// [`Inspection::prepare`] with a progress bar over the keypoint detection.
pub fn prepare(
    models: Models,
    source: Source,
    options: &InspectOptions,
) -> anyhow::Result<Inspection> {
    let bar = progress(source.frames.len() as u64, "keypoints");
    let ins = Inspection::prepare(models, source, options, &mut |n| bar.inc(n as u64));
    bar.finish_and_clear();
    Ok(ins?)
}

/// The edit grammar, shown by `--help`.
pub const EDIT_HELP: &str = "Edits: I-J=RELATION[:KEY=VALUE]
  I, J       keypoint numbers (unordered, I != J)
  RELATION   none | spring | rod
  KEY=VALUE  spring: rest=LENGTH; rod: length=LENGTH (world units, the frame spans 160);
             left out, the inferred parameter is kept, or a new relation takes the
             keypoints' current distance
Examples: --edit 1-3=spring:rest=60 --edit 0-2=none";

/// Prints the branches' errors against the truth per step (every 10th step) and, given the
/// `factual` branch, how far each other branch's prediction moved from it (mean distance
/// over keypoints, normalised units).
pub fn print_errors(branches: &[&Branch], factual: Option<&Branch>) {
    let moved: Vec<(&str, Vec<f64>)> = match factual {
        Some(f) => branches
            .iter()
            .filter(|b| b.name != f.name)
            .map(|b| (b.name.as_str(), b.mean_divergence(f)))
            .collect(),
        None => Vec::new(),
    };
    if branches.iter().all(|b| b.errors.is_empty()) && moved.is_empty() {
        return;
    }
    let mut header = String::from("| step |");
    for b in branches {
        header.push_str(&format!(" {} |", b.name));
    }
    for (name, _) in &moved {
        header.push_str(&format!(" {name} moved |"));
    }
    println!(
        "\n{header}\n|{}",
        "---|".repeat(branches.len() + moved.len() + 1)
    );
    let steps = branches
        .iter()
        .map(|b| b.errors.len().max(b.rollout.means.len()))
        .max()
        .unwrap_or(0);
    let cell = |v: Option<&f64>| v.map_or(" - |".into(), |e| format!(" {e:.5} |"));
    for s in (0..steps).filter(|s| *s == 0 || (s + 1) % 10 == 0 || s + 1 == steps) {
        let mut row = format!("| {} |", s + 1);
        for b in branches {
            row.push_str(&cell(b.errors.get(s)));
        }
        for (_, d) in &moved {
            row.push_str(&cell(d.get(s)));
        }
        println!("{row}");
    }
}

/// Prints a named graph as a table.
pub fn print_graph(pairs: &[NamedPair]) {
    println!("| pair | relation | confidence | length (world units) |\n|---|---|---|---|");
    for p in pairs {
        let len = p.param_world.map_or("-".into(), |v| format!("{v:.1}"));
        println!(
            "| {}-{} | {} | {:.0}% | {len} |",
            p.i,
            p.j,
            p.relation,
            100.0 * p.confidence()
        );
    }
}

/// Where the keypoints of training and evaluation come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KeypointsFrom {
    /// Detected on the frames by the perception checkpoint (--perception, or the checkpoint's own).
    Perception,
    /// The episodes' true ball positions (ablation).
    GroundTruth,
}

/// The perception checkpoint to detect with, if keypoints come from perception: `explicit`,
/// or the perception of `checkpoint`.
pub fn perception_source(
    from: KeypointsFrom,
    explicit: Option<&Path>,
    checkpoint: &Checkpoint,
) -> anyhow::Result<Option<Checkpoint>> {
    Ok(match from {
        KeypointsFrom::GroundTruth => None,
        KeypointsFrom::Perception => match explicit {
            Some(p) => Some(Checkpoint::open(p)?),
            None if checkpoint.read(PERCEPTION_FILE)?.is_some() => Some(checkpoint.clone()),
            None => anyhow::bail!(
                "no perception checkpoint: pass --perception CKPT, or --keypoints ground-truth ({} has no {PERCEPTION_FILE})",
                checkpoint.label()
            ),
        },
    })
}

/// Keypoint tracks of `entries` (detected by `perception`, cached in `cache_dir`, or the
/// true positions), with a progress bar; with `drop_unused`, detected keypoints that found
/// no object are left out (see [`load_tracks_selecting`]).
pub fn tracks_with_progress(
    entries: &[EpisodeEntry],
    perception: Option<&Checkpoint>,
    drop_unused: bool,
    cache_dir: &Path,
    device: &Device,
) -> anyhow::Result<Vec<Track>> {
    let loaded = perception.map(|p| load_perception(p, device)).transpose()?;
    tracks_detected_by(entries, loaded.as_ref(), drop_unused, cache_dir, device)
}

/// Whether detections of `perception` are to leave out the keypoints that find no ball of
/// their own before the graph of `loaded` (from `checkpoint`) is inferred: when the perception
/// has more keypoints than the dynamics was trained on (one made for videos of more balls),
/// it has keypoints left over on videos of fewer balls, as `vcdn eval` measures them. Fewer
/// keypoints than that is an error.
pub fn leaves_out_unused(
    perception: &LoadedPerception,
    loaded: &crate::model::discovery::LoadedCausal,
    checkpoint: &Checkpoint,
) -> anyhow::Result<bool> {
    let Some(trained) = loaded
        .section
        .record
        .get("num_keypoints")
        .and_then(|v| v.as_u64())
    else {
        return Ok(false);
    };
    let k = perception.config.num_keypoints as u64;
    anyhow::ensure!(
        k >= trained,
        "perception {} detects {k} keypoints, fewer than the {trained} the dynamics in {} was trained on",
        perception.checkpoint.label(),
        checkpoint.label()
    );
    Ok(k > trained)
}

/// [`tracks_with_progress`] with the perception already loaded.
pub fn tracks_detected_by(
    entries: &[EpisodeEntry],
    perception: Option<&LoadedPerception>,
    drop_unused: bool,
    cache_dir: &Path,
    device: &Device,
) -> anyhow::Result<Vec<Track>> {
    let bar = progress(entries.len() as u64, "keypoint tracks");
    let tracks = load_tracks_selecting(
        entries,
        perception,
        drop_unused,
        cache_dir,
        device,
        &mut || bar.inc(1),
    )?;
    bar.finish_and_clear();
    Ok(tracks)
}

/// The command line as a checkpoint records it: `vcdn` and the arguments (not the path of
/// the binary that ran it).
pub fn recorded_command() -> String {
    std::iter::once("vcdn".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ")
}

/// On `--resume`: an option given on the command line must agree with the run's recorded
/// value, which the resumed run keeps.
pub fn agree<T: PartialEq + std::fmt::Debug>(
    flag: &str,
    given: Option<T>,
    recorded: T,
) -> anyhow::Result<T> {
    match given {
        Some(v) if v != recorded => Err(crate::Error::usage(format!(
            "{flag} {v:?} conflicts with the resumed run's {recorded:?} (a resumed run keeps its recorded options; start a new run to change it)"
        ))
        .into()),
        _ => Ok(recorded),
    }
}

/// [`agree`] for an option whose recorded value may be absent (its default).
pub fn agree_optional<T: PartialEq + std::fmt::Debug>(
    flag: &str,
    given: Option<T>,
    recorded: Option<T>,
) -> anyhow::Result<Option<T>> {
    match (given, recorded) {
        (Some(v), r) if Some(&v) != r.as_ref() => Err(crate::Error::usage(format!(
            "{flag} {v:?} conflicts with the resumed run's {} (a resumed run keeps its recorded options)",
            r.map_or("default".to_string(), |r| format!("{r:?}"))
        ))
        .into()),
        (_, r) => Ok(r),
    }
}

/// Prints where a recording was written, when it was written to a file.
pub fn report_saved(sink: &Sink) {
    if let Sink::Save(path) = sink {
        eprintln!(
            "wrote recording {} (open it with `rerun {}`)",
            path.display(),
            path.display()
        );
    }
}

/// Command-line values that are numbers within a range: each parser refuses what the work
/// could not use (exit code 2, before any work starts).
pub mod ranges {
    use clap::builder::RangedU64ValueParser;

    /// A whole number from `min` to `max`.
    pub fn count(min: u64, max: u64) -> RangedU64ValueParser<usize> {
        RangedU64ValueParser::new().range(min..=max)
    }

    /// A frame side in pixels (8 to 4096).
    pub fn frame_size() -> RangedU64ValueParser<u32> {
        RangedU64ValueParser::new().range(
            *crate::data::video::FRAME_SIDES.start() as u64
                ..=*crate::data::video::FRAME_SIDES.end() as u64,
        )
    }

    /// A finite number in `[min, max]`.
    pub fn number(min: f64, max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
        move |s: &str| {
            let v: f64 = s
                .trim()
                .parse()
                .map_err(|_| format!("'{s}' is not a number"))?;
            if !v.is_finite() {
                Err(format!("'{s}' is not a finite number"))
            } else if (min..=max).contains(&v) {
                Ok(v)
            } else {
                Err(format!(
                    "{v} is out of range: give a number from {min} to {max}"
                ))
            }
        }
    }

    /// A finite number in `(0, max]`.
    pub fn positive(max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
        move |s: &str| {
            let v = number(0.0, max)(s)?;
            if v > 0.0 {
                Ok(v)
            } else {
                Err(format!(
                    "{v} is out of range: give a positive number up to {max}"
                ))
            }
        }
    }
}

/// The episodes of a dataset folder to evaluate on: `valid/` of a split one, else all.
pub fn eval_entries(data: &Path) -> anyhow::Result<Vec<EpisodeEntry>> {
    let dataset = Dataset::open(data)?;
    Ok(if dataset.valid.is_empty() {
        dataset.train
    } else {
        list_episodes(&data.join("valid"))?
    })
}

/// The inference + dynamics section of a checkpoint's config, to record into.
pub fn dynamics_section_mut(
    cfg: &mut crate::model::checkpoint::CheckpointConfig,
) -> anyhow::Result<&mut serde_json::Map<String, serde_json::Value>> {
    use anyhow::Context as _;
    cfg.other
        .get_mut(crate::model::discovery::Variant::Full.section())
        .and_then(|v| v.as_object_mut())
        .context("the checkpoint's config.json has no dynamics section")
}

/// The data change a resumed stage records, `[before, after]`, or `None` when its datasets
/// are the ones the run last trained on (the first stage's `data`, or the latest change).
/// Datasets are compared by folder and manifest, not by how their description is formatted.
pub fn resumed_data_change(
    record: &serde_json::Map<String, serde_json::Value>,
    data: &serde_json::Value,
) -> Option<serde_json::Value> {
    let key = |data: &serde_json::Value| -> Vec<(String, String)> {
        let one = |d: &serde_json::Value| {
            (
                d["root"].as_str().unwrap_or_default().to_string(),
                d["manifest"].to_string(),
            )
        };
        match data.get("datasets").and_then(|d| d.as_array()) {
            Some(many) => many.iter().map(one).collect(),
            None => vec![one(data)],
        }
    };
    let now = record
        .get("resume_commands")
        .and_then(|r| r.as_array())
        .and_then(|r| r.iter().rev().find_map(|c| c["changed"].get("data")))
        .map(|d| d[1].clone())
        .or_else(|| record.get("data").cloned());
    (now.as_ref().map(key) != Some(key(data)))
        .then(|| serde_json::json!([now.unwrap_or(serde_json::Value::Null), data]))
}

/// Records a resumed stage in the run's `config.json` record (`resume_commands`: the step it
/// starts at, its command and what it changed), after checking that the stage has steps left:
/// every command that shaped the weights stays on record.
pub fn record_resumed_stage(
    record: &mut serde_json::Map<String, serde_json::Value>,
    out: &Path,
    step: usize,
    total: usize,
    changed: serde_json::Map<String, serde_json::Value>,
) -> anyhow::Result<()> {
    if step >= total {
        return Err(crate::Error::usage(format!(
            "the run in {} is complete at step {step} of {total}: pass --steps with a larger total to continue it",
            out.display(),
        ))
        .into());
    }
    let resumed = record
        .entry("resume_commands")
        .or_insert_with(|| serde_json::json!([]));
    if let Some(list) = resumed.as_array_mut() {
        list.push(serde_json::json!({
            "at_step": step,
            "command": recorded_command(),
            "changed": changed,
        }));
    }
    Ok(())
}
