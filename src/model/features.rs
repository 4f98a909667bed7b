//! What the inference and dynamics modules see of the keypoints: the unit scales that make
//! network inputs of order one, and the per-edge geometry both graph networks are built on.

use candle_core::{Result, Tensor, D};

use super::graph::Topology;

/// Keypoints live in [-1, 1]; one frame moves them by a few hundredths. Velocities are
/// multiplied by this so that network inputs are of order one.
pub const VELOCITY_SCALE: f64 = 20.0;
/// Forces reach 1000 in the Multi-Body world; actions are divided by this.
pub const ACTION_SCALE: f64 = 1000.0;
/// The dynamics' unit of a change of velocity: its decoder's output is divided by this (a
/// frame's change of velocity is a few thousandths of the [-1, 1] keypoint range), errors are
/// measured in it, and the inference module's accelerations are multiplied by it.
pub const ACCELERATION_SCALE: f64 = 200.0;

/// The length of each vector along the last dimension, kept as a dimension of 1 (never 0, so
/// that it can divide).
pub fn lengths(v: &Tensor) -> Result<Tensor> {
    (v.sqr()?.sum_keepdim(D::Minus1)? + 1e-8)?.sqrt()
}

/// Per-edge features of one frame: sender minus receiver position (2), distance (1), sender
/// minus receiver velocity (2). `pos`, `vel`: `[B, N, 2]`.
pub fn edge_features(topology: &Topology, pos: &Tensor, vel: &Tensor) -> Result<Tensor> {
    let (pr, ps) = topology.ends(pos)?;
    let (vr, vs) = topology.ends(vel)?;
    let d = (ps - pr)?;
    let dist = lengths(&d)?;
    Tensor::cat(&[&d, &dist, &(vs - vr)?], D::Minus1)
}

/// The moving average of `frames` `[B, T, ...]` over `2 w + 1` frames along dimension 1, the
/// first and last frame repeated beyond the ends (`w = 0`: unchanged).
pub fn moving_average(frames: &Tensor, w: usize) -> Result<Tensor> {
    if w == 0 {
        return Ok(frames.clone());
    }
    let t = frames.dim(1)?;
    let padded = frames.pad_with_same(1, w, w)?;
    let mut sum = padded.narrow(1, 0, t)?;
    for k in 1..=2 * w {
        sum = (sum + padded.narrow(1, k, t)?)?;
    }
    sum / (2 * w + 1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_moving_average_keeps_lines_inside_and_repeats_the_ends() {
        let dev = Device::Cpu;
        // x = t, y = 10 - 2t over 8 frames, one keypoint.
        let v: Vec<f32> = (0..8)
            .flat_map(|t| [t as f32, 10.0 - 2.0 * t as f32])
            .collect();
        let frames = Tensor::from_vec(v.clone(), (1, 8, 1, 2), &dev).unwrap();
        let out: Vec<f32> = moving_average(&frames, 2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(out.len(), v.len());
        for t in 2..6 {
            assert!((out[2 * t] - v[2 * t]).abs() < 1e-5);
            assert!((out[2 * t + 1] - v[2 * t + 1]).abs() < 1e-5);
        }
        // Frame 0 averages 0, 0, 0, 1, 2.
        assert!((out[0] - 0.6).abs() < 1e-5, "{}", out[0]);
        let same: Vec<f32> = moving_average(&frames, 0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(same, v);
    }
}
