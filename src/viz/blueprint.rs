//! Default layouts shipped with recordings, so the viewer opens on something useful.

use rerun::blueprint::components::{LoopMode, PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintPanel, ContainerLike, GraphView, Grid, Horizontal, SelectionPanel,
    Spatial2DView, Tabs, TextDocumentView, TimePanel, TimeSeriesView, Vertical,
};

use super::paths;

/// Ground truth of an episode: frame with overlay | graph over speeds and the relation table.
pub fn ground_truth() -> Blueprint {
    Blueprint::new(
        Horizontal::new([
            Spatial2DView::new("Frame and true graph")
                .with_origin(paths::WORLD)
                .into(),
            Vertical::new([
                GraphView::new("True graph")
                    .with_origin(paths::GRAPH_TRUE)
                    .with_background(&graph_background())
                    .into(),
                TimeSeriesView::new("Speed")
                    .with_origin(paths::SPEED)
                    .into(),
                TextDocumentView::new("Relations")
                    .with_origin(paths::INFO_RELATIONS)
                    .into(),
            ])
            .with_row_shares([2.0, 2.0, 1.5])
            .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
}

/// A training run: loss curves over the fixed validation pair's images.
pub fn training() -> Blueprint {
    Blueprint::new(
        Vertical::new([
            TimeSeriesView::new("Loss")
                .with_contents(["/train/loss", "/train/valid_loss"])
                .into(),
            Horizontal::new([
                Spatial2DView::new("Source")
                    .with_origin("/train/sample/source")
                    .into(),
                Spatial2DView::new("Target and heatmaps")
                    .with_contents(["/train/sample/target", "/train/sample/heatmaps"])
                    .into(),
                Spatial2DView::new("Reconstruction")
                    .with_origin("/train/sample/reconstruction")
                    .into(),
            ])
            .into(),
        ])
        .with_row_shares([1.0, 1.0]),
    )
    .with_auto_views(false)
}

/// Dynamics training curves: loss | validation likelihood and edge accuracy.
pub fn dynamics_training() -> Blueprint {
    Blueprint::new(
        Vertical::new([
            TimeSeriesView::new("Loss")
                .with_contents(["/train/loss", "/train/valid_nll"])
                .into(),
            TimeSeriesView::new("Validation edge accuracy")
                .with_contents(["/train/valid_edge_accuracy"])
                .into(),
        ])
        .with_row_shares([1.0, 1.0]),
    )
    .with_auto_views(false)
}

/// One branch's view in an inspection layout.
#[derive(Debug, Clone)]
pub struct BranchPane {
    /// The branch's name: its entities sit under `world/rollout/NAME`.
    pub name: String,
    /// The view's title (the name and its edits).
    pub title: String,
    /// Whether the branch's graph is edited: the video, which shows what really happened,
    /// is dimmed under it.
    pub edited: bool,
    /// The branch's colour in the plots.
    pub color: [u8; 4],
}

/// Opacity of the video under an edited branch.
const EDITED_FRAME_OPACITY: f32 = 0.45;

/// The 2-D view of one branch: the video with the observation's overlays (keypoints and
/// inferred graph, drawn until the prediction starts) and this branch's entities only.
pub fn branch_view(pane: &BranchPane) -> ContainerLike {
    let view = Spatial2DView::new(pane.title.clone())
        .with_origin(paths::WORLD)
        .with_contents([
            format!("+ /{}/**", paths::FRAME),
            format!("+ /{}/**", paths::rollout_branch(&pane.name)),
        ]);
    if pane.edited {
        view.with_override(
            format!("/{}", paths::FRAME),
            &rerun::EncodedImage::update_fields().with_opacity(EDITED_FRAME_OPACITY),
        )
        .into()
    } else {
        view.into()
    }
}

/// Inspections (`rollout`, `counterfactual`, `demo`, `session`): one 2-D view per branch
/// side by side (in a grid beyond three) over the same timeline, the errors against the truth
/// and the divergence from the factual prediction under them; on the right the inferred and
/// true graphs on the same layout, the belief in each chosen relation (`chosen`: its series)
/// as frames are observed, the legend and the tables. The time panel loops over `rollout`,
/// the predicted frames.
pub fn inspection(
    branches: &[BranchPane],
    chosen: &[String],
    rollout: std::ops::Range<usize>,
    has_truth: bool,
) -> Blueprint {
    let views: Vec<ContainerLike> = if branches.is_empty() {
        vec![
            Spatial2DView::new("Observed frames, keypoints and inferred graph")
                .with_origin(paths::WORLD)
                .with_contents([format!("+ /{}/**", paths::FRAME)])
                .into(),
        ]
    } else {
        branches.iter().map(branch_view).collect()
    };
    let columns = match views.len() {
        n @ 0..=3 => n.max(1),
        n => (n as f64).sqrt().ceil() as usize,
    };
    let scenes: ContainerLike = Grid::new(views).with_grid_columns(columns as u32).into();
    let error: ContainerLike =
        TimeSeriesView::new("Error against the truth (mean squared, normalised units)")
            .with_contents([format!("+ /{}/**", paths::ERROR)])
            .into();
    // The divergence needs a second branch to diverge.
    let plots: ContainerLike = if branches.len() > 1 {
        Horizontal::new([
            error,
            TimeSeriesView::new("Moved from the factual prediction (mean distance)")
                .with_contents([format!("+ /{}/**", paths::DIVERGENCE)])
                .into(),
        ])
        .into()
    } else {
        error
    };
    let background = graph_background();
    let mut graphs = vec![GraphView::new("Inferred graph")
        .with_origin(paths::GRAPH_INFERRED)
        .with_background(&background)
        .into()];
    if has_truth {
        graphs.push(
            GraphView::new("True graph")
                .with_origin(paths::GRAPH_TRUE)
                .with_background(&background)
                .into(),
        );
    }
    let tables: ContainerLike = Tabs::new([
        TextDocumentView::new("Legend")
            .with_origin(paths::INFO_LEGEND)
            .into(),
        TextDocumentView::new("Graph")
            .with_origin(paths::INFO_GRAPH)
            .into(),
        TextDocumentView::new("Branches")
            .with_origin(paths::INFO_BRANCHES)
            .into(),
        TextDocumentView::new("Phase")
            .with_origin(paths::INFO_PHASE)
            .into(),
    ])
    .into();
    let belief: ContainerLike =
        TimeSeriesView::new("Belief in each chosen relation as frames are observed")
            .with_contents(chosen.iter().map(|c| format!("+ /{c}")))
            .into();
    let first = rerun::time::TimeInt::new_temporal(rollout.start as i64);
    let last =
        rerun::time::TimeInt::new_temporal(rollout.end.saturating_sub(1).max(rollout.start) as i64);
    Blueprint::new(
        Horizontal::new([
            Vertical::new([scenes, plots])
                .with_row_shares([3.0, 1.2])
                .into(),
            Vertical::new([Horizontal::new(graphs).into(), belief, tables])
                .with_row_shares([1.6, 1.0, 1.4])
                .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
    .with_time_panel(
        TimePanel::new()
            .with_state(PanelState::Collapsed)
            .with_timeline(paths::TIMELINE_FRAME)
            .with_time_selection(first..=last)
            .with_loop_mode(LoopMode::Selection)
            .with_play_state(PlayState::Playing),
    )
}

/// Background of graph views: the frames' light grey, so that relation colours (a dark rod
/// above all) read the same as over the frames.
fn graph_background() -> rerun::external::re_sdk_types::blueprint::archetypes::GraphBackground {
    rerun::external::re_sdk_types::blueprint::archetypes::GraphBackground::new()
        .with_color([215u8, 215, 215, 255])
}

/// Keypoints on a video: frame with keypoints, trails and heatmaps | reconstruction from frame 0.
pub fn keypoints() -> Blueprint {
    Blueprint::new(
        Horizontal::new([
            Spatial2DView::new("Frame, keypoints and heatmaps")
                .with_origin(paths::WORLD)
                .into(),
            Spatial2DView::new("Reconstruction from frame 0")
                .with_origin(paths::RECONSTRUCTION)
                .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
}
