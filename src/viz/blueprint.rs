//! Default layouts shipped with recordings, so the viewer opens on something useful.

use rerun::blueprint::{
    Blueprint, GraphView, Horizontal, Spatial2DView, TextDocumentView, TimeSeriesView, Vertical,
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

/// Rollouts: frame with keypoints, inferred graph and trajectories | inferred and true graphs
/// above errors and edge probabilities, the phase note below.
pub fn rollout() -> Blueprint {
    Blueprint::new(
        Horizontal::new([
            Vertical::new([
                Spatial2DView::new("Frames, inferred graph, predicted vs true futures")
                    .with_origin(paths::WORLD)
                    .into(),
                TextDocumentView::new("Phase")
                    .with_origin(paths::INFO_PHASE)
                    .into(),
            ])
            .with_row_shares([5.0, 1.0])
            .into(),
            Vertical::new([
                Horizontal::new([
                    GraphView::new("Inferred graph")
                        .with_origin(paths::GRAPH_INFERRED)
                        .into(),
                    GraphView::new("True graph")
                        .with_origin(paths::GRAPH_TRUE)
                        .into(),
                ])
                .into(),
                TimeSeriesView::new("Rollout error (squared, normalised units)")
                    .with_origin("/plots/error")
                    .into(),
                TimeSeriesView::new("Edge-type probabilities as frames are observed")
                    .with_origin("/plots/edge_probability")
                    .into(),
            ])
            .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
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
}
