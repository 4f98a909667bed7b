//! Build a Multi-Body scene by hand (a triangle of two springs and a rod), simulate it with
//! vcdn's rapier2d world, and write its ground truth to a Rerun recording.
//!
//! ```sh
//! cargo run --release --example custom_world -- recordings/custom_world.rrd
//! rerun recordings/custom_world.rrd
//! ```

use glam::DVec2;
use rand::SeedableRng;
use vcdn::data::relation::{Relation, RelationKind};
use vcdn::io::encode_png;
use vcdn::sim::multibody::{self, MultiBodyConfig, Scene};
use vcdn::sim::render::{render_frame, View};
use vcdn::viz::{blueprint, episode, recording};

fn main() -> anyhow::Result<()> {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "recordings/custom_world.rrd".into());
    let cfg = MultiBodyConfig {
        num_balls: 3,
        num_frames: 300,
        ..Default::default()
    };
    let scene = Scene {
        positions: vec![
            DVec2::new(-30.0, -20.0),
            DVec2::new(30.0, -20.0),
            DVec2::new(0.0, 35.0),
        ],
        impulses: vec![
            DVec2::new(0.0, 80.0),
            DVec2::new(-60.0, 0.0),
            DVec2::new(40.0, -40.0),
        ],
        relations: vec![
            Relation {
                i: 1,
                j: 0,
                kind: RelationKind::Spring,
                param: 40.0,
            },
            Relation {
                i: 2,
                j: 0,
                kind: RelationKind::Rod,
                param: 63.8,
            },
            Relation {
                i: 2,
                j: 1,
                kind: RelationKind::Spring,
                param: 90.0,
            },
        ],
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let ep = multibody::run(&cfg, &scene, None, &mut rng)?;
    let view = View::new(110);
    let frames: Vec<Vec<u8>> = (0..ep.num_frames())
        .map(|t| encode_png(&render_frame(&ep.positions(t), ep.radius, view)))
        .collect();
    let rec = recording::Recording::open(
        &recording::Sink::Save(out.clone().into()),
        "custom world",
        blueprint::ground_truth(),
    )?;
    episode::log_episode(&rec.rec, &ep, &frames, view)?;
    rec.finish()?;
    println!("wrote {out}; open it with `rerun {out}`");
    Ok(())
}
