//! Which keypoints of a detection have an object of their own: the one rule that the
//! sub-pixel step ([`super::subpixel`], to move a keypoint that doubles up) and the graph
//! ([`super::tracks`], to leave spare keypoints out) both follow.

/// Two used keypoints whose mean distance over the frames is below this (normalised units)
/// follow the same object: distinct balls (radius 0.075) cannot overlap for long, and a rod
/// keeps its pair at least 0.375 apart (the simulator's closest start).
pub const DUPLICATE_KEYPOINT_DISTANCE: f32 = 0.1;

/// Keypoint `k`'s median heatmap spread over the frames (infinite without frames).
pub fn median_spread(spread: &[Vec<f32>], k: usize) -> f32 {
    let mut v: Vec<f32> = spread.iter().map(|f| f[k]).collect();
    v.sort_by(f32::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f32::INFINITY)
}

/// The keypoints whose median heatmap spread over the frames is at most `unused_spread` (in
/// order): those that sit on an object.
pub fn used(spread: &[Vec<f32>], unused_spread: f32) -> Vec<usize> {
    let n = spread.first().map_or(0, Vec::len);
    (0..n)
        .filter(|&k| median_spread(spread, k) <= unused_spread)
        .collect()
}

/// The used keypoints ([`used`]) less duplicates: of keypoints at `positions[t][k]` that
/// follow the same object (mean distance below [`DUPLICATE_KEYPOINT_DISTANCE`]) the one with
/// the sharpest heatmap (least median spread) is kept. In order.
pub fn distinct(
    positions: &[Vec<[f32; 2]>],
    spread: &[Vec<f32>],
    unused_spread: f32,
) -> Vec<usize> {
    let median = |k: usize| median_spread(spread, k);
    let mut used = used(spread, unused_spread);
    used.sort_by(|&a, &b| median(a).total_cmp(&median(b)).then(a.cmp(&b)));
    let frames = positions.len().max(1) as f32;
    let mean_distance = |a: usize, b: usize| {
        positions
            .iter()
            .map(|f| ((f[a][0] - f[b][0]).powi(2) + (f[a][1] - f[b][1]).powi(2)).sqrt())
            .sum::<f32>()
            / frames
    };
    let mut kept: Vec<usize> = Vec::with_capacity(used.len());
    for k in used {
        if kept
            .iter()
            .all(|&j| mean_distance(j, k) >= DUPLICATE_KEYPOINT_DISTANCE)
        {
            kept.push(k);
        }
    }
    kept.sort_unstable();
    kept
}
