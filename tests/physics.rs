//! Physics of the Multi-Body world: spring frequency, rod bands, long-run stability.

use glam::DVec2;
use rand::SeedableRng;
use vcdn::data::relation::{Relation, RelationKind};
use vcdn::sim::forces::Actuated;
use vcdn::sim::multibody::{self, MultiBodyConfig, MultiBodyWorld, Scene};

#[test]
fn a_lone_spring_pair_oscillates_at_sqrt_k_over_mu() {
    let mut cfg = MultiBodyConfig {
        num_balls: 2,
        num_frames: 1000,
        ..Default::default()
    };
    cfg.forces.actuated = Actuated::None;
    cfg.boundary.enabled = false;
    let rest = 50.0;
    let scene = Scene {
        positions: vec![DVec2::new(-35.0, 0.0), DVec2::new(35.0, 0.0)],
        impulses: vec![DVec2::ZERO; 2],
        relations: vec![Relation {
            i: 1,
            j: 0,
            kind: RelationKind::Spring,
            param: rest,
        }],
    };
    let mut world = MultiBodyWorld::new(&cfg, &scene).unwrap();
    // Times (s) at which the extension crosses zero upward, interpolated within a step.
    let mut crossings = Vec::new();
    let mut prev = 20.0f64;
    for t in 1..=cfg.num_frames {
        world.step(&[DVec2::ZERO; 2]);
        let p = world.positions();
        let ext = ((p[1][0] - p[0][0]).powi(2) + (p[1][1] - p[0][1]).powi(2)).sqrt() - rest;
        if prev < 0.0 && ext >= 0.0 {
            let frac = prev / (prev - ext);
            crossings.push((t as f64 - 1.0 + frac) * cfg.dt_secs);
        }
        prev = ext;
    }
    assert!(
        crossings.len() >= 10,
        "only {} oscillations",
        crossings.len()
    );
    let period = (crossings.last().unwrap() - crossings[0]) / (crossings.len() - 1) as f64;
    let mu = cfg.mass * cfg.mass / (2.0 * cfg.mass);
    let omega_expected = (cfg.spring_stiffness / mu).sqrt();
    let omega = 2.0 * std::f64::consts::PI / period;
    let rel = (omega - omega_expected).abs() / omega_expected;
    eprintln!(
        "omega measured {omega:.4} rad/s, expected {omega_expected:.4} (error {:.3}%)",
        rel * 100.0
    );
    assert!(rel < 0.02, "omega {omega} vs {omega_expected}");
}

#[test]
fn every_rod_stays_within_its_band_over_500_default_frames() {
    let cfg = MultiBodyConfig::default();
    let mut rods_seen = 0;
    let mut worst = 0.0f64;
    for seed in 0..40 {
        let ep = multibody::simulate(&cfg, seed).unwrap();
        for rel in ep.relations.iter().filter(|r| r.kind == RelationKind::Rod) {
            rods_seen += 1;
            for t in 0..ep.num_frames() {
                let (a, b) = (ep.position(t, rel.i), ep.position(t, rel.j));
                let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
                worst = worst.max((d - rel.param).abs());
                assert!(
                    (rel.param - 5.5..=rel.param + 5.5).contains(&d),
                    "seed {seed} rod {}-{} frame {t}: distance {d:.3}, d0 {:.3}",
                    rel.i,
                    rel.j,
                    rel.param
                );
            }
        }
    }
    eprintln!("{rods_seen} rods, worst |d - d0| = {worst:.3}");
    assert!(rods_seen > 50, "too few rods sampled: {rods_seen}");
    // Rods must actually be exercised: some reach the edge of their band.
    assert!(
        worst > 4.0,
        "rods never approached their bounds (worst {worst})"
    );
}

#[test]
fn ten_balls_for_ten_thousand_steps_stay_finite_and_bounded() {
    let mut cfg = MultiBodyConfig {
        num_balls: 10,
        num_frames: 10_000,
        ..Default::default()
    };
    cfg.forces.actuated = Actuated::All;
    let ep = multibody::simulate(&cfg, 7).unwrap();
    assert_eq!(ep.num_frames(), 10_000);
    for (t, frame) in ep.states.iter().enumerate() {
        for s in frame {
            assert!(s.iter().all(|v| v.is_finite()), "frame {t}: {s:?}");
            assert!(
                s[0].abs() < 200.0 && s[1].abs() < 200.0,
                "frame {t}: ball escaped to {s:?}"
            );
        }
    }
}

#[test]
fn simulation_is_deterministic_per_seed() {
    let cfg = MultiBodyConfig {
        num_frames: 200,
        ..Default::default()
    };
    let a = multibody::simulate(&cfg, 11).unwrap();
    let b = multibody::simulate(&cfg, 11).unwrap();
    let c = multibody::simulate(&cfg, 12).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.states, c.states);
}

#[test]
fn the_random_force_drives_only_the_actuated_balls_and_replays_exactly() {
    let cfg = MultiBodyConfig {
        num_frames: 120,
        ..Default::default()
    };
    let (scene, ep) = multibody::simulate_with_scene(&cfg, 5).unwrap();
    assert!(ep
        .actions
        .iter()
        .all(|a| a[1..].iter().all(|f| *f == [0.0, 0.0])));
    assert!(ep.actions.iter().any(|a| a[0] != [0.0, 0.0]));
    // Replaying the recorded forces from the same scene reproduces the episode exactly.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let replay = multibody::run(&cfg, &scene, Some(&ep.actions), &mut rng).unwrap();
    assert_eq!(replay.states, ep.states);
}

#[test]
fn counterfactual_resimulation_keeps_the_past_and_obeys_the_edited_graph() {
    let cfg = MultiBodyConfig {
        num_frames: 120,
        ..Default::default()
    };
    let (mut scene, _) = multibody::simulate_with_scene(&cfg, 9).unwrap();
    // Every pair a spring: every ball feels every other.
    for r in &mut scene.relations {
        r.kind = RelationKind::Spring;
        r.param = 50.0;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let ep = multibody::run(&cfg, &scene, None, &mut rng).unwrap();
    let from = 60;
    // An edit that changes nothing reproduces the episode exactly.
    let same =
        multibody::resimulate_edited(&cfg, &scene, &ep.actions, from, &scene.relations).unwrap();
    assert_eq!(same.states, ep.states);
    // Removing every relation: the past is untouched, the future differs, and the balls move
    // independently: pushing ball 0 differently after `from` leaves the others unchanged.
    let none: Vec<Relation> = scene
        .relations
        .iter()
        .map(|r| Relation {
            kind: RelationKind::None,
            param: 0.0,
            ..*r
        })
        .collect();
    let free = multibody::resimulate_edited(&cfg, &scene, &ep.actions, from, &none).unwrap();
    assert_eq!(free.states[..=from], ep.states[..=from]);
    assert_ne!(free.states[from + 5], ep.states[from + 5]);
    let mut pushed = ep.actions.clone();
    for row in &mut pushed[from..] {
        row[0] = [800.0, -600.0];
    }
    let free_pushed = multibody::resimulate_edited(&cfg, &scene, &pushed, from, &none).unwrap();
    let connected_pushed =
        multibody::resimulate_edited(&cfg, &scene, &pushed, from, &scene.relations).unwrap();
    let last = cfg.num_frames - 1;
    for b in 1..cfg.num_balls {
        assert_eq!(
            free_pushed.states[last][b], free.states[last][b],
            "ball {b} felt ball 0"
        );
        assert_ne!(
            connected_pushed.states[last][b], ep.states[last][b],
            "ball {b} did not feel ball 0 through its spring"
        );
    }
    assert_ne!(free_pushed.states[last][0], free.states[last][0]);
}
