//! The Multi-Body world: balls connected by springs and rods on a frictionless plane,
//! integrated by rapier2d.
//!
//! Per frame `t`, in the order the reference's released data shows (its one-step motion
//! of every rod-free ball is reproduced to 1e-6 by these rules, see `tests/reference_physics.rs`):
//! 1. record `x_t` and the finite-difference velocity `v_t = (x_t - x_{t-1}) / dt` (0 at t = 0);
//! 2. draw the random force `a_t` of each actuated ball from `a_{t-1}` and `v_t`
//!    (see [`super::forces`]) and record it as `actions[t]`;
//! 3. apply the force drawn one frame earlier, `a_{t-1}` (zero at t = 0), and Hooke's law
//!    `F = -k (|d| - L) d / |d|` for every spring as forces, the soft-boundary impulse at
//!    `x_t`, and step rapier by `dt` (one semi-implicit Euler step: `v += F / m dt`, `x += v dt`);
//! 4. enforce every rod's band `d0 - slack <= |x_i - x_j| <= d0 + slack`.
//!
//! Springs are explicit forces rather than rapier spring joints because rapier solves
//! joints as soft (implicit) constraints, which damp an undamped spring; the reference's
//! Pymunk spring is explicit. Rods need their own treatment because rapier's rope and
//! generic joints enforce only the maximum distance: after each step, a few Gauss-Seidel
//! sweeps project each violating pair back onto the band (mass-weighted, so momentum is
//! kept) and cancel the relative velocity that points out of it (an inelastic bound, as
//! Pymunk's slide joint).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use serde::{Deserialize, Serialize};

use super::forces::{ForceProcess, SoftBoundary};
use crate::data::episode::Episode;
use crate::data::relation::{self, Relation, RelationKind};
use crate::error::{Error, Result};

/// Everything that defines a Multi-Body episode distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiBodyConfig {
    pub num_balls: usize,
    pub num_frames: usize,
    pub dt_secs: f64,
    pub radius: f64,
    pub mass: f64,
    /// Probability of none, spring, rod for each pair; sums to 1.
    pub relation_probs: [f64; 3],
    pub spring_stiffness: f64,
    /// Rest lengths are drawn uniformly from this range.
    pub spring_rest_range: [f64; 2],
    /// A rod keeps its pair within `d0 +- rod_slack` of the initial distance `d0`.
    pub rod_slack: f64,
    /// Initial positions are uniform in `[-init_range, init_range]^2`.
    pub init_range: f64,
    /// Initial positions are at least this far apart.
    pub min_init_distance: f64,
    /// The initial impulse is uniform in `[-init_impulse, init_impulse]` per axis.
    pub init_impulse: f64,
    pub forces: ForceProcess,
    pub boundary: SoftBoundary,
}

impl Default for MultiBodyConfig {
    fn default() -> Self {
        MultiBodyConfig {
            num_balls: 5,
            num_frames: 500,
            dt_secs: 1.0 / 50.0,
            radius: 6.0,
            mass: 1.0,
            relation_probs: [1.0 / 3.0; 3],
            spring_stiffness: 20.0,
            spring_rest_range: [10.0, 120.0],
            rod_slack: 5.0,
            init_range: 60.0,
            min_init_distance: 30.0,
            init_impulse: 200.0,
            forces: ForceProcess::default(),
            boundary: SoftBoundary::default(),
        }
    }
}

/// Most sweeps of rod projection per step: one suffices unless rods share balls, and the
/// sweeps stop as soon as every rod is within its band.
const ROD_SWEEPS: usize = 64;
/// Tries to place one ball before the placement is declared impossible.
const MAX_PLACEMENT_TRIES: usize = 10_000;

impl MultiBodyConfig {
    /// Checks every field; the error names the offending one.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::invalid(m));
        if self.num_balls < 2 {
            return bad(format!(
                "at least 2 balls are needed, got {}",
                self.num_balls
            ));
        }
        if self.num_frames == 0 {
            return bad("an episode needs at least 1 frame, got 0".into());
        }
        if !(self.dt_secs.is_finite() && self.dt_secs > 0.0) {
            return bad(format!("time step must be positive, got {}", self.dt_secs));
        }
        let p = self.relation_probs;
        if p.iter().any(|v| !v.is_finite() || *v < 0.0)
            || (p.iter().sum::<f64>() - 1.0).abs() > 1e-6
        {
            return bad(format!(
                "relation probabilities must be non-negative and sum to 1, got {} + {} + {} = {}",
                p[0],
                p[1],
                p[2],
                p.iter().sum::<f64>()
            ));
        }
        let [lo, hi] = self.spring_rest_range;
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi) {
            return bad(format!(
                "spring rest length range must satisfy 0 < min <= max, got [{lo}, {hi}]"
            ));
        }
        for (name, v) in [
            ("mass", self.mass),
            ("radius", self.radius),
            ("spring stiffness", self.spring_stiffness),
            ("init range", self.init_range),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be positive, got {v}"));
            }
        }
        if !(self.rod_slack.is_finite() && self.rod_slack >= 0.0) {
            return bad(format!(
                "rod slack must be non-negative, got {}",
                self.rod_slack
            ));
        }
        Ok(())
    }
}

/// The random choices that start an episode: where balls are, how they are connected,
/// how they are pushed. Counterfactuals re-simulate from the same scene with edited relations.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub positions: Vec<[f64; 2]>,
    pub impulses: Vec<[f64; 2]>,
    pub relations: Vec<Relation>,
}

/// Draws a scene from `cfg` with `rng`.
pub fn sample_scene(cfg: &MultiBodyConfig, rng: &mut impl Rng) -> Result<Scene> {
    let mut positions: Vec<[f64; 2]> = Vec::with_capacity(cfg.num_balls);
    let r = cfg.init_range;
    for b in 0..cfg.num_balls {
        let mut placed = false;
        for _ in 0..MAX_PLACEMENT_TRIES {
            let p = [rng.random_range(-r..r), rng.random_range(-r..r)];
            if positions
                .iter()
                .all(|q| dist(p, *q) >= cfg.min_init_distance)
            {
                positions.push(p);
                placed = true;
                break;
            }
        }
        if !placed {
            return Err(Error::invalid(format!(
                "cannot place ball {b} of {} at least {} apart within +-{r}",
                cfg.num_balls, cfg.min_init_distance
            )));
        }
    }
    let mut relations = Vec::with_capacity(relation::num_pairs(cfg.num_balls));
    for (i, j) in relation::pairs(cfg.num_balls) {
        let u: f64 = rng.random();
        let [p_none, p_spring, _] = cfg.relation_probs;
        let kind = if u < p_none {
            RelationKind::None
        } else if u < p_none + p_spring {
            RelationKind::Spring
        } else {
            RelationKind::Rod
        };
        // Always draw the rest length, so that the stream of draws is the same whatever the kind.
        let [lo, hi] = cfg.spring_rest_range;
        let rest = if hi > lo {
            rng.random_range(lo..hi)
        } else {
            lo
        };
        let param = match kind {
            RelationKind::None => 0.0,
            RelationKind::Spring => rest,
            RelationKind::Rod => dist(positions[i], positions[j]),
        };
        relations.push(Relation { i, j, kind, param });
    }
    let k = cfg.init_impulse;
    let impulses = (0..cfg.num_balls)
        .map(|_| {
            if k > 0.0 {
                [rng.random_range(-k..k), rng.random_range(-k..k)]
            } else {
                [0.0, 0.0]
            }
        })
        .collect();
    Ok(Scene {
        positions,
        impulses,
        relations,
    })
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn vec2(v: [f64; 2]) -> Vector {
    Vector::new(v[0] as Real, v[1] as Real)
}

fn arr(v: Vector) -> [f64; 2] {
    [v.x as f64, v.y as f64]
}

/// Forces to apply instead of the random process: `forces[t][b]`, e.g. a recorded
/// episode's actions when its truth is re-simulated under an edited graph.
pub type ForceSchedule = Vec<Vec<[f64; 2]>>;

/// A running Multi-Body world.
pub struct MultiBodyWorld {
    cfg: MultiBodyConfig,
    world: PhysicsWorld,
    balls: Vec<RigidBodyHandle>,
    relations: Vec<Relation>,
}

impl MultiBodyWorld {
    /// Builds the world for `scene` (its impulses already applied).
    pub fn new(cfg: &MultiBodyConfig, scene: &Scene) -> Result<Self> {
        cfg.validate()?;
        relation::validate(&scene.relations, scene.positions.len())?;
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = cfg.dt_secs as Real;
        // No contacts or joints live in rapier here, so one solver iteration is exactly one
        // semi-implicit Euler step; and balls may move faster than rapier's default cap.
        world.integration_parameters.num_solver_iterations = 1;
        world.integration_parameters.normalized_max_linear_velocity = Real::MAX;
        let inertia = 0.5 * cfg.mass * cfg.radius * cfg.radius;
        let balls = scene
            .positions
            .iter()
            .zip(&scene.impulses)
            .map(|(p, j)| {
                let body = RigidBodyBuilder::dynamic()
                    .translation(vec2(*p))
                    .linvel(vec2([j[0] / cfg.mass, j[1] / cfg.mass]))
                    .additional_mass_properties(MassProperties::new(
                        Vector::ZERO,
                        cfg.mass as Real,
                        inertia as Real,
                    ))
                    .can_sleep(false);
                world.insert_body(body)
            })
            .collect::<Vec<_>>();
        // Rapier derives effective masses at the next step; impulses applied before the first
        // step would otherwise meet an infinite mass and be dropped.
        for h in &balls {
            let colliders = &world.colliders;
            world.bodies[*h].recompute_mass_properties_from_colliders(colliders);
        }
        Ok(MultiBodyWorld {
            cfg: cfg.clone(),
            world,
            balls,
            relations: scene.relations.clone(),
        })
    }

    /// Ball positions.
    pub fn positions(&self) -> Vec<[f64; 2]> {
        self.balls
            .iter()
            .map(|h| arr(self.world.bodies[*h].translation()))
            .collect()
    }

    /// Ball velocities.
    pub fn velocities(&self) -> Vec<[f64; 2]> {
        self.balls
            .iter()
            .map(|h| arr(self.world.bodies[*h].linvel()))
            .collect()
    }

    /// Advances one step with external `forces` per ball.
    pub fn step(&mut self, forces: &[[f64; 2]]) {
        let positions = self.positions();
        let mut total: Vec<[f64; 2]> = forces.to_vec();
        for rel in self
            .relations
            .iter()
            .filter(|r| r.kind == RelationKind::Spring)
        {
            let (pi, pj) = (positions[rel.i], positions[rel.j]);
            let d = [pi[0] - pj[0], pi[1] - pj[1]];
            let len = dist(pi, pj);
            if len > 1e-9 {
                let f = -self.cfg.spring_stiffness * (len - rel.param) / len;
                for axis in 0..2 {
                    total[rel.i][axis] += f * d[axis];
                    total[rel.j][axis] -= f * d[axis];
                }
            }
        }
        for (b, h) in self.balls.iter().enumerate() {
            let impulse = self.cfg.boundary.impulse(positions[b]);
            let body = &mut self.world.bodies[*h];
            body.reset_forces(false);
            body.add_force(vec2(total[b]), false);
            body.apply_impulse(vec2(impulse), false);
        }
        self.world.step();
        self.enforce_rods();
    }

    /// Projects rod pairs back into their bands (see the module doc).
    fn enforce_rods(&mut self) {
        let rods: Vec<Relation> = self
            .relations
            .iter()
            .filter(|r| r.kind == RelationKind::Rod)
            .copied()
            .collect();
        if rods.is_empty() {
            return;
        }
        let mut x = self.positions();
        let mut v = self.velocities();
        let slack = self.cfg.rod_slack;
        for _ in 0..ROD_SWEEPS {
            let mut violated = false;
            for rod in &rods {
                let (i, j) = (rod.i, rod.j);
                let d = [x[i][0] - x[j][0], x[i][1] - x[j][1]];
                let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
                if len < 1e-9 {
                    continue;
                }
                let target = len.clamp(rod.param - slack, rod.param + slack);
                if (target - len).abs() <= 1e-9 {
                    continue;
                }
                violated = true;
                let n = [d[0] / len, d[1] / len];
                // Equal split between two balls of equal mass keeps the centre of mass fixed.
                let shift = 0.5 * (target - len);
                let v_rel = (v[i][0] - v[j][0]) * n[0] + (v[i][1] - v[j][1]) * n[1];
                // Cancel only the relative velocity that leads further out of the band.
                let cancel = if (len > target && v_rel > 0.0) || (len < target && v_rel < 0.0) {
                    0.5 * v_rel
                } else {
                    0.0
                };
                for axis in 0..2 {
                    x[i][axis] += shift * n[axis];
                    x[j][axis] -= shift * n[axis];
                    v[i][axis] -= cancel * n[axis];
                    v[j][axis] += cancel * n[axis];
                }
            }
            if !violated {
                break;
            }
        }
        for (b, h) in self.balls.iter().enumerate() {
            let body = &mut self.world.bodies[*h];
            body.set_translation(vec2(x[b]), false);
            body.set_linvel(vec2(v[b]), false);
        }
    }
}

/// Simulates one episode from `seed`.
pub fn simulate(cfg: &MultiBodyConfig, seed: u64) -> Result<Episode> {
    simulate_with_scene(cfg, seed).map(|(_, episode)| episode)
}

/// Simulates one episode from `seed` and returns the scene it started from, so that it can
/// be re-simulated (e.g. with edited relations and the recorded forces).
pub fn simulate_with_scene(cfg: &MultiBodyConfig, seed: u64) -> Result<(Scene, Episode)> {
    cfg.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scene = sample_scene(cfg, &mut rng)?;
    let episode = run(cfg, &scene, None, &mut rng)?;
    Ok((scene, episode))
}

/// Runs `scene` for `cfg.num_frames` frames; forces come from `schedule` when given (frames
/// beyond it get zero force), otherwise from the random process driven by `rng`.
pub fn run(
    cfg: &MultiBodyConfig,
    scene: &Scene,
    schedule: Option<&ForceSchedule>,
    rng: &mut impl Rng,
) -> Result<Episode> {
    run_with_switch(cfg, scene, schedule, rng, None)
}

/// The counterfactual truth: re-simulates `scene` with the forces `schedule` (an episode's
/// recorded actions), under its own relations up to frame `from`, and under `edited` from
/// then on, so frames `..=from` are the factual ones and the edit acts from the step
/// `from -> from + 1`. The episode's `relations` are the edited ones.
pub fn resimulate_edited(
    cfg: &MultiBodyConfig,
    scene: &Scene,
    schedule: &ForceSchedule,
    from: usize,
    edited: &[Relation],
) -> Result<Episode> {
    relation::validate(edited, scene.positions.len())?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut episode = run_with_switch(cfg, scene, Some(schedule), &mut rng, Some((from, edited)))?;
    episode.relations = edited.to_vec();
    Ok(episode)
}

fn run_with_switch(
    cfg: &MultiBodyConfig,
    scene: &Scene,
    schedule: Option<&ForceSchedule>,
    rng: &mut impl Rng,
    switch: Option<(usize, &[Relation])>,
) -> Result<Episode> {
    let mut world = MultiBodyWorld::new(cfg, scene)?;
    let n = cfg.num_balls.min(scene.positions.len());
    let mut states = Vec::with_capacity(cfg.num_frames);
    let mut actions = Vec::with_capacity(cfg.num_frames);
    let mut force = vec![[0.0f64; 2]; n];
    let mut applied = vec![[0.0f64; 2]; n];
    let mut previous: Option<Vec<[f64; 2]>> = None;
    for t in 0..cfg.num_frames {
        let x = world.positions();
        let state: Vec<[f64; 4]> = (0..n)
            .map(|b| {
                let v = previous.as_ref().map_or([0.0, 0.0], |p| {
                    [
                        (x[b][0] - p[b][0]) / cfg.dt_secs,
                        (x[b][1] - p[b][1]) / cfg.dt_secs,
                    ]
                });
                [x[b][0], x[b][1], v[0], v[1]]
            })
            .collect();
        match schedule {
            Some(s) => {
                for (b, f) in force.iter_mut().enumerate() {
                    *f = s
                        .get(t)
                        .and_then(|row| row.get(b))
                        .copied()
                        .unwrap_or([0.0, 0.0]);
                }
            }
            None => {
                for (b, f) in force.iter_mut().enumerate() {
                    cfg.forces.advance(b, f, [state[b][2], state[b][3]], rng);
                }
            }
        }
        states.push(state);
        actions.push(force.clone());
        if let Some((from, edited)) = switch {
            if t == from {
                world.relations = edited.to_vec();
            }
        }
        // The force drawn at frame t acts during the step from t + 1 to t + 2.
        world.step(&applied);
        applied.clone_from(&force);
        previous = Some(x);
    }
    Ok(Episode {
        source: "vcdn Multi-Body simulation (rapier2d)".into(),
        dt_secs: cfg.dt_secs,
        radius: cfg.radius,
        states,
        actions,
        relations: scene.relations.clone(),
    })
}
