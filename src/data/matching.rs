//! Keypoints against ground truth: match keypoints to balls by the assignment with least
//! squared position error over the whole episode, then report the mean squared error in the
//! reference's normalised coordinates, ground truth `(x / 80, -y / 80)` against keypoints in
//! [-1, 1] (x rightward, y downward), averaged over frames, balls and both coordinates.

/// Ground-truth world position in the reference's normalised keypoint coordinates.
pub fn normalised_truth(p: [f64; 2]) -> [f64; 2] {
    [p[0] / 80.0, -p[1] / 80.0]
}

/// Result of matching keypoints to balls.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct KeypointMatch {
    /// `ball_to_keypoint[b]` is the keypoint matched to ball `b`.
    pub ball_to_keypoint: Vec<usize>,
    /// Mean squared error over frames, balls and coordinates.
    pub mse: f64,
}

/// Matches `keypoints[t][k]` to `truth[t][b]` (both normalised), `K >= B`, exactly (search
/// over all injective assignments with pruning; fine for the 5-10 objects of V-CDN).
pub fn match_keypoints(
    keypoints: &[Vec<[f64; 2]>],
    truth: &[Vec<[f64; 2]>],
) -> Option<KeypointMatch> {
    let frames = keypoints.len().min(truth.len());
    let (k, b) = (keypoints.first()?.len(), truth.first()?.len());
    if frames == 0 || k < b || b == 0 {
        return None;
    }
    // cost[ball][kp] = summed squared error over frames.
    let cost: Vec<Vec<f64>> = (0..b)
        .map(|ball| {
            (0..k)
                .map(|kp| {
                    (0..frames)
                        .map(|t| {
                            let (p, q) = (keypoints[t][kp], truth[t][ball]);
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
                        })
                        .sum()
                })
                .collect()
        })
        .collect();
    let mut best = (f64::INFINITY, Vec::new());
    let mut current = Vec::with_capacity(b);
    let mut used = vec![false; k];
    search(&cost, &mut current, &mut used, 0.0, &mut best);
    Some(KeypointMatch {
        ball_to_keypoint: best.1,
        mse: best.0 / (frames * b * 2) as f64,
    })
}

fn search(
    cost: &[Vec<f64>],
    current: &mut Vec<usize>,
    used: &mut [bool],
    acc: f64,
    best: &mut (f64, Vec<usize>),
) {
    if acc >= best.0 {
        return;
    }
    let ball = current.len();
    if ball == cost.len() {
        *best = (acc, current.clone());
        return;
    }
    for kp in 0..used.len() {
        if !used[kp] {
            used[kp] = true;
            current.push(kp);
            search(cost, current, used, acc + cost[ball][kp], best);
            current.pop();
            used[kp] = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_permutation_and_its_error() {
        let truth = vec![vec![[0.0, 0.0], [0.5, 0.5], [-0.5, 0.2]]; 4];
        let kps: Vec<Vec<[f64; 2]>> = truth
            .iter()
            .map(|f| vec![[f[2][0] + 0.1, f[2][1]], f[0], f[1]])
            .collect();
        let m = match_keypoints(&kps, &truth).unwrap();
        assert_eq!(m.ball_to_keypoint, vec![1, 2, 0]);
        assert!((m.mse - 0.01 / 6.0).abs() < 1e-12);
        assert!(match_keypoints(&kps[..0], &truth).is_none());
    }

    #[test]
    fn normalises_like_the_reference() {
        assert_eq!(normalised_truth([40.0, 20.0]), [0.5, -0.25]);
    }
}
