//! The Multi-Body world against the reference's own physics engine (Pymunk): from every state
//! of the released demo episodes, one step of vcdn's world lands every rod-free ball where the
//! reference's did, within 6e-5 world units (about ten times the worst error measured, 6.3e-6). (Rods differ by design: the reference's soft slide joint lets the distance
//! stray to about d0 - 13 .. d0 + 9, vcdn's stays within d0 +- 5.)

mod common;

use glam::DVec2;
use vcdn::data::episode::Episode;
use vcdn::data::relation::RelationKind;
use vcdn::sim::forces::Actuated;
use vcdn::sim::multibody::{MultiBodyConfig, MultiBodyWorld, Scene};

#[test]
fn one_step_of_vcdn_physics_matches_the_reference_for_rod_free_balls() {
    let Some(reference) = common::reference_dir("reference physics parity") else {
        return;
    };
    let mut cfg = MultiBodyConfig::default();
    cfg.forces.actuated = Actuated::None;
    let (mut checked, mut worst) = (0usize, 0.0f64);
    for n in 0..5 {
        let ep = Episode::read(&reference.join(format!("ball/demo/{n}.h5"))).unwrap();
        let on_rod: Vec<bool> = (0..ep.num_balls())
            .map(|b| {
                ep.relations
                    .iter()
                    .any(|r| r.kind == RelationKind::Rod && (r.i == b || r.j == b))
            })
            .collect();
        for t in 1..ep.num_frames() - 1 {
            let scene = Scene {
                positions: ep.positions(t).into_iter().map(DVec2::from).collect(),
                impulses: ep.states[t]
                    .iter()
                    .map(|s| DVec2::new(s[2], s[3]))
                    .collect(),
                relations: ep.relations.clone(),
            };
            let mut world = MultiBodyWorld::new(&cfg, &scene).unwrap();
            // The reference applies the force drawn at frame t - 1 during step t -> t + 1.
            let forces: Vec<DVec2> = ep.actions[t - 1].iter().copied().map(DVec2::from).collect();
            world.step(&forces);
            for (b, p) in world
                .positions()
                .iter()
                .enumerate()
                .filter(|(b, _)| !on_rod[*b])
            {
                let truth = ep.position(t + 1, b);
                let err = (p[0] - truth[0]).abs().max((p[1] - truth[1]).abs());
                assert!(
                    err < 6e-5,
                    "episode {n} frame {t} ball {b}: {p:?} vs {truth:?}"
                );
                worst = worst.max(err);
                checked += 1;
            }
        }
    }
    eprintln!("{checked} one-step predictions, worst error {worst:.2e} world units");
    assert!(checked > 1000, "too few rod-free balls checked: {checked}");
}
