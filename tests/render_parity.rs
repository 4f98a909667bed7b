//! Renderer parity: re-rendering the reference ground truth reproduces the reference's own
//! frames within a mean absolute difference of 0.13 grey levels on every frame (about ten
//! times the worst frame measured, 0.013; the mean over the 2,500 frames is 0.011).

mod common;

use vcdn::data::episode::Episode;
use vcdn::data::video::load_image;
use vcdn::sim::render::{render_frame, View};

#[test]
fn rerendered_reference_episodes_match_the_reference_frames() {
    let Some(reference) = common::reference_dir("renderer parity") else {
        return;
    };
    let demo = reference.join("ball/demo");
    let mut checked = 0;
    for n in 0..5 {
        let path = demo.join(format!("{n}.h5"));
        if !path.exists() {
            continue;
        }
        let episode = Episode::read(&path).unwrap();
        let (mut worst, mut sum) = (0.0f64, 0.0f64);
        for t in 0..episode.num_frames() {
            let reference_frame = load_image(&demo.join(format!("{n}/fig_{t}.png"))).unwrap();
            let ours = render_frame(
                &episode.positions(t),
                episode.radius,
                View::new(reference_frame.width()),
            );
            assert_eq!(ours.dimensions(), reference_frame.dimensions());
            let mad = ours
                .as_raw()
                .iter()
                .zip(reference_frame.as_raw())
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / ours.as_raw().len() as f64;
            assert!(
                mad <= 0.13,
                "episode {n} frame {t}: mean absolute difference {mad:.3} grey levels"
            );
            worst = worst.max(mad);
            sum += mad;
            checked += 1;
        }
        eprintln!(
            "episode {n}: mean MAD {:.4}, worst frame MAD {worst:.4} grey levels",
            sum / episode.num_frames() as f64
        );
    }
    assert!(
        checked >= 500,
        "reference frames missing: only {checked} checked"
    );
}
