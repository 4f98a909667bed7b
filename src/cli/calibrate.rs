//! `vcdn calibrate`: fit the temperature of a checkpoint's graph posterior on validation
//! episodes with ground truth, so that a relation said to be 80% sure is right about 80% of
//! the time, and write it into the checkpoint's `config.json` with what it was fitted on.

use std::path::PathBuf;

use anyhow::Context as _;
use candle_core::Device;
use clap::Args;

use super::common::{
    dynamics_section_mut, eval_entries, leaves_out_unused, perception_source, progress,
    recorded_command, tracks_detected_by, KeypointsFrom,
};
use crate::data::relation::RelationKind;
use crate::eval::calibration::{fit_posterior, mean_nll, reliability, Scored};
use crate::eval::keypoints::{fit_subpixel, SubpixelFit};
use crate::model::checkpoint::{load_perception, PerceptionSection};
use crate::model::checkpoint::{Checkpoint, CheckpointConfig};
use crate::model::discovery::{infer_graphs, load_causal, Variant};
use crate::model::refine::{ParamRange, RefineConfig};
use crate::model::subpixel::{AxisMap, Subpixel};

/// Arguments of `vcdn calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Checkpoint folder with inference + dynamics weights and graph refinement; its
    /// config.json gets the fitted temperature.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset folder of validation episodes with ground truth (its `valid/` part when it has
    /// one), never the episodes results are reported on.
    #[arg(long)]
    pub data: PathBuf,
    /// Where the keypoints come from.
    #[arg(long, value_enum, default_value_t = KeypointsFrom::Perception)]
    pub keypoints: KeypointsFrom,
    /// Perception checkpoint for --keypoints perception (default: the checkpoint's own).
    #[arg(long)]
    pub perception: Option<PathBuf>,
    /// Observed frame counts (from frame 0) the graphs are inferred from: the temperature is
    /// fitted over all of them, so that probabilities keep their meaning as frames arrive.
    #[arg(long, value_delimiter = ',', default_value = "20,40,60,80,100",
          value_parser = super::common::ranges::count(2, 100_000))]
    pub observed: Vec<usize>,
    /// Search the edge parameters of pairs of the `--search` relations by the likelihood,
    /// this many steps of 0.1 keypoint units either side of the inference module's (0: off;
    /// default: the checkpoint's setting). Written into the checkpoint with the fit.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=20))]
    pub param_search: Option<u32>,
    /// The relations whose parameters `--param-search` searches, e.g. `spring` (default: the
    /// checkpoint's setting; every relation when it has none).
    #[arg(long, value_delimiter = ',')]
    pub search: Option<Vec<String>>,
    /// The range a relation's parameter may take when the likelihood scores it, as
    /// `KIND=MIN:MAX` in keypoint units (world units / 80), repeatable, e.g.
    /// `spring=0.125:1.5` for the rest lengths of `vcdn simulate`'s default
    /// `--rest-range 10,120` (default: the checkpoint's setting; `KIND=any` removes it).
    /// Written into the checkpoint with the fit.
    #[arg(long = "param-range", value_name = "KIND=MIN:MAX")]
    pub param_range: Vec<String>,
    /// Score each searched relation by its likelihood averaged over this many lengths
    /// across its `--param-range` instead of at its best length (0: its best; default: the
    /// checkpoint's setting), so that a relation the frames do not pin to a length gains
    /// nothing by fitting one. Needs `--param-search` and a range. Written into the
    /// checkpoint with the fit.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=64))]
    pub marginal: Option<u32>,
    /// `fit`: first fit the perception's sub-pixel refinement on the same episodes (each
    /// keypoint moved to its ball's colour centroid and mapped into the dynamics'
    /// coordinates: the maps are fitted, the perception's other refinement settings kept,
    /// the Ball's where it has none), then the posterior on the refined keypoints; `off`:
    /// detect without one.
    /// Default: the checkpoint's setting. Written into the checkpoint's perception section.
    /// Only for the checkpoint's own perception.
    #[arg(long, value_enum)]
    pub subpixel: Option<SubpixelAction>,
    /// Fit the temperature and the floor only, keeping the checkpoint's type offsets.
    #[arg(long)]
    pub no_bias: bool,
    /// Rounds of refinement and fit: each round after the first refines the episodes again
    /// under the posterior the round before fitted (its type offsets change some choices,
    /// and with them the other pairs' scores).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=5))]
    pub rounds: u32,
    /// Print the fit without writing it.
    #[arg(long)]
    pub dry_run: bool,
}

/// What `vcdn calibrate --subpixel` does to the perception's sub-pixel refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SubpixelAction {
    /// Fit it on the calibration episodes.
    Fit,
    /// Remove it.
    Off,
}

/// Runs `vcdn calibrate`.
pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let checkpoint = Checkpoint::Folder(args.checkpoint.clone());
    let mut loaded = load_causal(&checkpoint, Variant::Full, &device)?;
    let Some(base) = loaded.model.config.refine.clone() else {
        anyhow::bail!(
            "{}: the checkpoint refines no graphs (no `refine` settings), so there is no posterior temperature to fit",
            checkpoint.label()
        );
    };
    let names = loaded.relation_names.clone();
    let mut base = base;
    if let Some(steps) = args.param_search {
        base.param_search = steps as usize;
    }
    if let Some(kinds) = &args.search {
        base.searched_types = kinds
            .iter()
            .map(|name| learned_relation(name, &names, &format!("--search {name}"), "to search"))
            .collect::<anyhow::Result<_>>()?;
    }
    if let Some(points) = args.marginal {
        base.marginal = points as usize;
    }
    for spec in &args.param_range {
        let (edge_type, range) = parse_param_range(spec, &names)?;
        base.param_ranges.retain(|r| r.edge_type != edge_type);
        base.param_ranges.extend(range);
    }
    if base.marginal > 0 {
        for (t, name) in names.iter().enumerate().filter(|&(t, _)| base.searches(t)) {
            anyhow::ensure!(
                base.param_ranges.iter().any(|r| r.edge_type == t),
                "--marginal averages a relation's likelihood over its parameter's range, but the searched relation {} has none (give it one with --param-range {}=MIN:MAX)",
                name,
                name
            );
        }
    }
    let mut candidate = loaded.model.config.clone();
    candidate.refine = Some(base.clone());
    candidate.validate().map_err(anyhow::Error::msg)?;
    let perception = perception_source(args.keypoints, args.perception.as_deref(), &checkpoint)?;
    anyhow::ensure!(
        args.subpixel.is_none()
            || (args.perception.is_none() && args.keypoints == KeypointsFrom::Perception),
        "--subpixel changes the checkpoint's own perception: it cannot go with --perception or --keypoints ground-truth"
    );
    let entries = eval_entries(&args.data)?;
    anyhow::ensure!(
        !entries.is_empty(),
        "{} holds no episodes",
        args.data.display()
    );
    let mut loaded_perception = perception
        .as_ref()
        .map(|p| load_perception(p, &device))
        .transpose()?;
    let mut subpixel_fit: Option<SubpixelFit> = None;
    if let Some(action) = args.subpixel {
        let p = loaded_perception.take().context("checked: a perception")?;
        loaded_perception = Some(match action {
            SubpixelAction::Off => p.with_subpixel(None),
            SubpixelAction::Fit => {
                let bar = progress(entries.len() as u64, "sub-pixel fit");
                // Only the maps are fitted: the centroids are found with the checkpoint's own
                // settings (its colour weights, tracking), the Ball's where it has none.
                let settings = p
                    .model
                    .subpixel
                    .unwrap_or(Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY));
                let fit = fit_subpixel(&p, settings, &entries, &device, &mut || bar.inc(1))?;
                bar.finish_and_clear();
                println!(
                    "sub-pixel refinement fitted on {} keypoints of {} episodes ({} with a colour centroid): distance to the truth (RMS, keypoint units) {:.5} as detected, {:.5} through the detector map, {:.5} refined; image map x {:.5} {:+.5}, y {:.5} {:+.5}",
                    fit.keypoints,
                    fit.episodes,
                    fit.refined,
                    fit.rmse_detected,
                    fit.rmse_detector_map,
                    fit.rmse_refined,
                    fit.subpixel.image_to_keypoint.scale[0],
                    fit.subpixel.image_to_keypoint.offset[0],
                    fit.subpixel.image_to_keypoint.scale[1],
                    fit.subpixel.image_to_keypoint.offset[1],
                );
                let refined = p.with_subpixel(Some(fit.subpixel));
                subpixel_fit = Some(fit);
                refined
            }
        });
    }
    // The nodes `vcdn eval` and `infer` give the graph: a perception with keypoints to spare
    // leaves out those without a ball of their own.
    let drop_unused = match &loaded_perception {
        Some(p) => leaves_out_unused(p, &loaded, &checkpoint)?,
        None => false,
    };
    let tracks = tracks_detected_by(
        &entries,
        loaded_perception.as_ref(),
        drop_unused,
        &args.data.join(".vcdn-cache"),
        &device,
    )?;
    anyhow::ensure!(
        tracks.iter().all(|t| t.truth.is_some()),
        "{}: calibration needs every episode's true graph",
        args.data.display()
    );
    // The scores do not depend on the temperature, but the refinement's choices depend on the
    // type offsets, and every pair's scores on the others' choices: each round refines under
    // the posterior fitted by the round before.
    let scored = |config: &RefineConfig, loaded: &mut crate::model::discovery::LoadedCausal| {
        loaded.model.config.refine = Some(config.clone());
        let mut per_count: Vec<(usize, Vec<Scored>)> = Vec::new();
        for &obs in &args.observed {
            let group: Vec<&_> = tracks.iter().filter(|t| t.num_frames() >= obs).collect();
            let graphs = infer_graphs(&loaded.model, &group, 0, obs, &device)?;
            let mut here = Vec::new();
            for (g, t) in graphs.iter().zip(&group) {
                let evidence = g
                    .evidence
                    .as_ref()
                    .context("a refined graph carries its scores")?;
                let truth: Vec<Option<RelationKind>> = t
                    .truth
                    .as_ref()
                    .expect("checked")
                    .pairs
                    .iter()
                    .map(|p| p.map(|(k, _)| k))
                    .collect();
                here.extend(Scored::from_evidence(evidence, &truth));
            }
            eprintln!("{obs} observed frames: {} pairs on two balls", here.len());
            per_count.push((obs, here));
        }
        anyhow::Ok(per_count)
    };
    let all = |per_count: &[(usize, Vec<Scored>)]| -> Vec<Scored> {
        per_count
            .iter()
            .flat_map(|(_, p)| p.iter().cloned())
            .collect()
    };
    let first = scored(&base, &mut loaded)?;
    let mut pairs = all(&first);
    anyhow::ensure!(
        !pairs.is_empty(),
        "no pair of the episodes lies on two balls"
    );
    let mut fit = fit_posterior(&pairs, &base, &names, !args.no_bias);
    let mut per_count = first.clone();
    for round in 2..=args.rounds {
        eprintln!(
            "round {round}: refining under temperature {:.4} x windows^{}, floor {:.2}, offsets {:?}",
            fit.temperature, fit.temperature_exponent, fit.floor, fit.bias
        );
        per_count = scored(&fit, &mut loaded)?;
        pairs = all(&per_count);
        fit = fit_posterior(&pairs, &fit, &names, !args.no_bias);
    }
    let summary = |config: &RefineConfig, per_count: &[(usize, Vec<Scored>)]| {
        let rows: Vec<serde_json::Value> = per_count
            .iter()
            .map(|(obs, p)| {
                let r = reliability(
                    &p.iter()
                        .map(|x| x.judged(config, &names))
                        .collect::<Vec<_>>(),
                );
                serde_json::json!({
                    "observed_frames": obs, "pairs": r.pairs, "accuracy": r.accuracy,
                    "mean_confidence": r.mean_confidence, "ece": r.ece, "brier": r.brier,
                })
            })
            .collect();
        serde_json::json!({
            "temperature": config.temperature,
            "temperature_exponent": config.temperature_exponent,
            "floor": config.floor,
            "bias": config.bias,
            "nll": mean_nll(&all(per_count), config, &names),
            "per_observed": rows,
        })
    };
    let (before, after) = (summary(&base, &first), summary(&fit, &per_count));
    let offsets: Vec<String> = fit
        .bias
        .iter()
        .zip(&names)
        .map(|(b, n)| format!("{n} {b:+.2}"))
        .collect();
    println!(
        "fitted on {} pairs of {} episodes ({}): temperature {:.4} x windows^{}, floor {:.2}, type offsets [{}]\n",
        pairs.len(),
        tracks.len(),
        args.data.display(),
        fit.temperature,
        fit.temperature_exponent,
        fit.floor,
        offsets.join(", ")
    );
    println!("| observed frames | pairs | accuracy before / after | confidence before / after | ECE before / after | Brier before / after |\n|---|---|---|---|---|---|");
    for (b, a) in before["per_observed"]
        .as_array()
        .unwrap()
        .iter()
        .zip(after["per_observed"].as_array().unwrap())
    {
        let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "| {} | {} | {:.1}% / {:.1}% | {:.1}% / {:.1}% | {:.3} / {:.3} | {:.3} / {:.3} |",
            b["observed_frames"],
            b["pairs"],
            100.0 * f(b, "accuracy"),
            100.0 * f(a, "accuracy"),
            100.0 * f(b, "mean_confidence"),
            100.0 * f(a, "mean_confidence"),
            f(b, "ece"),
            f(a, "ece"),
            f(b, "brier"),
            f(a, "brier")
        );
    }
    if args.dry_run {
        return Ok(());
    }
    let mut cfg = CheckpointConfig::read(&args.checkpoint)?;
    // `--subpixel` (fit or off) rewrites the perception's refinement and its record.
    if let (Some(_), Some(p)) = (args.subpixel, &loaded_perception) {
        let section = cfg.perception.get_or_insert_with(|| PerceptionSection {
            architecture: p.config,
            subpixel: None,
            record: Default::default(),
        });
        section.subpixel = p.model.subpixel;
        match &subpixel_fit {
            Some(fit) => section.record.insert(
                "subpixel_calibration".into(),
                serde_json::json!({
                    "command": recorded_command(),
                    "data": args.data.display().to_string(),
                    "episodes": fit.episodes,
                    "keypoints": fit.keypoints,
                    "refined": fit.refined,
                    "rmse_detected": fit.rmse_detected,
                    "rmse_detector_map": fit.rmse_detector_map,
                    "rmse_refined": fit.rmse_refined,
                }),
            ),
            None => section.record.remove("subpixel_calibration"),
        };
    }
    let section = dynamics_section_mut(&mut cfg)?;
    let refine = section
        .get_mut("architecture")
        .and_then(|a| a.get_mut("refine"))
        .and_then(|r| r.as_object_mut())
        .context("the checkpoint's config.json has no architecture.refine settings")?;
    refine.insert("temperature".into(), fit.temperature.into());
    refine.insert("floor".into(), fit.floor.into());
    refine.insert(
        "temperature_exponent".into(),
        fit.temperature_exponent.into(),
    );
    let mut set = |key: &str, value: serde_json::Value, empty: bool| {
        if empty {
            refine.remove(key);
        } else {
            refine.insert(key.into(), value);
        }
    };
    set("bias", fit.bias.clone().into(), fit.bias.is_empty());
    set(
        "param_search",
        fit.param_search.into(),
        fit.param_search == 0,
    );
    set(
        "searched_types",
        fit.searched_types.clone().into(),
        fit.searched_types.is_empty(),
    );
    set(
        "param_ranges",
        serde_json::to_value(&fit.param_ranges)?,
        fit.param_ranges.is_empty(),
    );
    set("marginal", fit.marginal.into(), fit.marginal == 0);
    section.insert(
        "calibration".into(),
        serde_json::json!({
            "command": recorded_command(),
            "data": args.data.display().to_string(),
            "episodes": tracks.len(),
            "keypoints": perception.as_ref().map_or("ground truth".to_string(), Checkpoint::label),
            "observed_frames": args.observed,
            "rounds": args.rounds,
            "fit_bias": !args.no_bias,
            "before": before,
            "after": after,
        }),
    );
    cfg.write(&args.checkpoint)?;
    println!(
        "\nwrote the temperature into {}",
        args.checkpoint.join("config.json").display()
    );
    Ok(())
}

/// The learned edge type among the checkpoint's `names` of the relation called `name`, which
/// must be one with a parameter; errors start with `flag` and say what `purpose` needed it.
fn learned_relation(
    name: &str,
    names: &[RelationKind],
    flag: &str,
    purpose: &str,
) -> anyhow::Result<usize> {
    let kind = RelationKind::from_name(name.trim())?;
    anyhow::ensure!(
        kind != RelationKind::None,
        "{flag}: a pair without a relation has no parameter {purpose}"
    );
    names
        .iter()
        .position(|n| *n == kind)
        .filter(|&t| t != 0)
        .with_context(|| {
            format!(
                "{flag}: the checkpoint has no learned relation of that kind {purpose} (its types: {})",
                names.iter().map(|n| n.name()).collect::<Vec<_>>().join(", ")
            )
        })
}

/// One `--param-range KIND=MIN:MAX` (or `KIND=any`): the learned edge type of `KIND` among
/// the checkpoint's `names`, and its range (None: unbounded).
fn parse_param_range(
    spec: &str,
    names: &[RelationKind],
) -> anyhow::Result<(usize, Option<ParamRange>)> {
    let bad = || {
        anyhow::anyhow!(
            "--param-range {spec}: expected KIND=MIN:MAX with 0 < MIN <= MAX in keypoint units (e.g. spring=0.125:1.5), or KIND=any"
        )
    };
    let (name, range) = spec.split_once('=').ok_or_else(bad)?;
    let edge_type = learned_relation(
        name,
        names,
        &format!("--param-range {spec}"),
        "to hold in a range",
    )?;
    if range.trim() == "any" {
        return Ok((edge_type, None));
    }
    let (min, max) = range.split_once(':').ok_or_else(bad)?;
    let parse = |v: &str| v.trim().parse::<f64>().ok().filter(|v| v.is_finite());
    let (Some(min), Some(max)) = (parse(min), parse(max)) else {
        return Err(bad());
    };
    if !(min > 0.0 && min <= max) {
        return Err(bad());
    }
    Ok((
        edge_type,
        Some(ParamRange {
            edge_type,
            min,
            max,
        }),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_ranges_are_parsed_or_refused_in_one_line() {
        let names = [RelationKind::None, RelationKind::Rod, RelationKind::Spring];
        let (t, r) = parse_param_range("spring=0.125:1.5", &names).unwrap();
        assert_eq!(t, 2);
        assert_eq!(
            r,
            Some(ParamRange {
                edge_type: 2,
                min: 0.125,
                max: 1.5
            })
        );
        assert_eq!(parse_param_range("rod=any", &names).unwrap(), (1, None));
        for bad in [
            "spring",
            "spring=1.5",
            "spring=1.5:0.5",
            "spring=0:1",
            "spring=a:b",
            "spring=0.1:inf",
            "none=0.1:1",
            "cable=0.1:1",
        ] {
            let err = parse_param_range(bad, &names).unwrap_err().to_string();
            assert!(
                !err.contains('\n') && err.contains(bad.split('=').next().unwrap()),
                "{bad}: {err}"
            );
        }
    }
}
