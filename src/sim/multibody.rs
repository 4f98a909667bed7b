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

use glam::DVec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use serde::{Deserialize, Serialize};

use super::forces::{ForceProcess, SoftBoundary};
use crate::data::edit::Edit;
use crate::data::episode::Episode;
use crate::data::relation::{self, Relation, RelationKind, MAX_LENGTH};
use crate::error::{Error, Result};

/// The most balls a world may hold (more do not fit 30 apart in the initial square).
pub const MAX_BALLS: usize = 20;
/// The longest episode (frames).
pub const MAX_FRAMES: usize = 100_000;

/// Everything that defines a Multi-Body episode distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiBodyConfig {
    /// Balls per episode (at least 2).
    pub num_balls: usize,
    /// Frames per episode.
    pub num_frames: usize,
    /// Seconds per frame, one rapier step (the reference: 1/50).
    pub dt_secs: f64,
    /// Ball radius (world units): drawn in the frames and used for the moment of inertia; balls do
    /// not collide.
    pub radius: f64,
    /// Mass of every ball.
    pub mass: f64,
    /// Probability of none, spring, rod for each pair; sums to 1.
    pub relation_probs: [f64; 3],
    /// Stiffness `k` of every spring, in Hooke's law `F = -k (|d| - L) d / |d|`.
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
    /// The random force process ("action") on the actuated balls.
    pub forces: ForceProcess,
    /// The soft walls that keep the balls in view.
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
        if !(2..=MAX_BALLS).contains(&self.num_balls) {
            return bad(format!(
                "2 to {MAX_BALLS} balls are simulated, got {}",
                self.num_balls
            ));
        }
        if !(1..=MAX_FRAMES).contains(&self.num_frames) {
            return bad(format!(
                "an episode has 1 to {MAX_FRAMES} frames, got {}",
                self.num_frames
            ));
        }
        if !(self.dt_secs.is_finite() && self.dt_secs > 0.0 && self.dt_secs <= 1.0) {
            return bad(format!(
                "time step must be in (0, 1] s, got {}",
                self.dt_secs
            ));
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
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi && hi <= MAX_LENGTH) {
            return bad(format!(
                "spring rest length range must satisfy 0 < min <= max <= {MAX_LENGTH}, got [{lo}, {hi}]"
            ));
        }
        for (name, v) in [
            ("mass", self.mass),
            ("radius", self.radius),
            ("spring stiffness", self.spring_stiffness),
            ("init range", self.init_range),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1e4) {
                return bad(format!("{name} must be in (0, 10000], got {v}"));
            }
        }
        for (name, v) in [
            ("initial impulse", self.init_impulse),
            ("initial distance", self.min_init_distance),
        ] {
            if !(v.is_finite() && (0.0..=1e4).contains(&v)) {
                return bad(format!("{name} must be in [0, 10000], got {v}"));
            }
        }
        if !(self.rod_slack.is_finite() && self.rod_slack >= 0.0 && self.rod_slack <= MAX_LENGTH) {
            return bad(format!(
                "rod slack must be in [0, {MAX_LENGTH}], got {}",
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
    /// Initial ball positions (world units, y up).
    pub positions: Vec<DVec2>,
    /// Initial impulse of each ball; it starts with velocity `impulse / mass`.
    pub impulses: Vec<DVec2>,
    /// The relation of every pair, in the reference's pair order (a rod's length is its pair's
    /// initial distance).
    pub relations: Vec<Relation>,
}

/// Draws a scene from `cfg` with `rng`.
pub fn sample_scene(cfg: &MultiBodyConfig, rng: &mut impl Rng) -> Result<Scene> {
    let mut positions: Vec<DVec2> = Vec::with_capacity(cfg.num_balls);
    let r = cfg.init_range;
    for b in 0..cfg.num_balls {
        let mut placed = false;
        for _ in 0..MAX_PLACEMENT_TRIES {
            let p = DVec2::new(rng.random_range(-r..r), rng.random_range(-r..r));
            if positions
                .iter()
                .all(|q| p.distance(*q) >= cfg.min_init_distance)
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
            RelationKind::Rod => positions[i].distance(positions[j]),
        };
        relations.push(Relation { i, j, kind, param });
    }
    let k = cfg.init_impulse;
    let impulses = (0..cfg.num_balls)
        .map(|_| {
            if k > 0.0 {
                DVec2::new(rng.random_range(-k..k), rng.random_range(-k..k))
            } else {
                DVec2::ZERO
            }
        })
        .collect();
    Ok(Scene {
        positions,
        impulses,
        relations,
    })
}

/// Rapier's vector (its own glam, in `Real`) from ours, component by component.
fn to_rapier(v: DVec2) -> Vector {
    Vector::new(v.x as Real, v.y as Real)
}

/// Our vector from rapier's, component by component.
fn from_rapier(v: Vector) -> DVec2 {
    DVec2::new(v.x as f64, v.y as f64)
}

/// Forces to apply instead of the random process: `forces[t][b]`, laid out as
/// `Episode::actions` are, e.g. a recorded episode's actions when its truth is re-simulated
/// under an edited graph.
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
                    .translation(to_rapier(*p))
                    .linvel(to_rapier(*j / cfg.mass))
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
    pub fn positions(&self) -> Vec<DVec2> {
        self.balls
            .iter()
            .map(|h| from_rapier(self.world.bodies[*h].translation()))
            .collect()
    }

    /// Ball velocities.
    pub fn velocities(&self) -> Vec<DVec2> {
        self.balls
            .iter()
            .map(|h| from_rapier(self.world.bodies[*h].linvel()))
            .collect()
    }

    /// Advances one step with external `forces` per ball.
    pub fn step(&mut self, forces: &[DVec2]) {
        let positions = self.positions();
        let mut total: Vec<DVec2> = forces.to_vec();
        for rel in self
            .relations
            .iter()
            .filter(|r| r.kind == RelationKind::Spring)
        {
            let d = positions[rel.i] - positions[rel.j];
            let len = d.length();
            if len > 1e-9 {
                let f = -self.cfg.spring_stiffness * (len - rel.param) / len;
                total[rel.i] += f * d;
                total[rel.j] -= f * d;
            }
        }
        for (b, h) in self.balls.iter().enumerate() {
            let impulse = self.cfg.boundary.impulse(positions[b]);
            let body = &mut self.world.bodies[*h];
            body.reset_forces(false);
            body.add_force(to_rapier(total[b]), false);
            body.apply_impulse(to_rapier(impulse), false);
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
                let d = x[i] - x[j];
                let len = d.length();
                if len < 1e-9 {
                    continue;
                }
                let target = len.clamp(rod.param - slack, rod.param + slack);
                if (target - len).abs() <= 1e-9 {
                    continue;
                }
                violated = true;
                // Divided, not `normalize`d: that multiplies by 1 / len, which rounds differently.
                let n = d / len;
                // Equal split between two balls of equal mass keeps the centre of mass fixed.
                let shift = 0.5 * (target - len);
                let v_rel = (v[i] - v[j]).dot(n);
                // Cancel only the relative velocity that leads further out of the band.
                let cancel = if (len > target && v_rel > 0.0) || (len < target && v_rel < 0.0) {
                    0.5 * v_rel
                } else {
                    0.0
                };
                x[i] += shift * n;
                x[j] -= shift * n;
                v[i] -= cancel * n;
                v[j] += cancel * n;
            }
            if !violated {
                break;
            }
        }
        for (b, h) in self.balls.iter().enumerate() {
            let body = &mut self.world.bodies[*h];
            body.set_translation(to_rapier(x[b]), false);
            body.set_linvel(to_rapier(v[b]), false);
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

/// The true ball positions of `episode` (simulated from `scene` under `cfg`) under `edits` of keypoint
/// pairs (`ball_to_node[b]`: the keypoint that follows ball `b`), re-simulated by rapier
/// from the same scene and forces, the edit acting from frame `from` on. A relation an edit
/// gives no length to keeps its own when its kind stays, and otherwise starts at the balls'
/// distance at `from`.
pub fn resimulate_with_edits(
    cfg: &MultiBodyConfig,
    scene: &Scene,
    episode: &Episode,
    ball_to_node: &[usize],
    from: usize,
    edits: &[Edit],
) -> Result<Vec<Vec<[f64; 2]>>> {
    let mut relations: Vec<Relation> = episode.relations.clone();
    let mut node_ball = std::collections::HashMap::new();
    for (b, &k) in ball_to_node.iter().enumerate() {
        node_ball.insert(k, b);
    }
    for e in edits {
        let (Some(&a), Some(&b)) = (node_ball.get(&e.i), node_ball.get(&e.j)) else {
            return Err(Error::invalid(format!(
                "keypoint {} or {} follows no ball, so the edit cannot be re-simulated",
                e.i, e.j
            )));
        };
        let r = &mut relations[relation::pair_index(a, b)];
        let distance = {
            let (p, q) = (episode.position(from, a), episode.position(from, b));
            (p[0] - q[0]).hypot(p[1] - q[1])
        };
        r.param = match (e.kind, e.param) {
            (RelationKind::None, _) => 0.0,
            (_, Some(v)) => v,
            (k, None) if k == r.kind => r.param,
            _ => distance,
        };
        r.kind = e.kind;
    }
    let edited = resimulate_edited(cfg, scene, &episode.actions, from, &relations)?;
    Ok((0..edited.num_frames())
        .map(|t| edited.positions(t))
        .collect())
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
    let mut force = vec![DVec2::ZERO; n];
    let mut applied = vec![DVec2::ZERO; n];
    let mut previous: Option<Vec<DVec2>> = None;
    for t in 0..cfg.num_frames {
        let x = world.positions();
        let velocity: Vec<DVec2> = (0..n)
            .map(|b| {
                previous
                    .as_ref()
                    .map_or(DVec2::ZERO, |p| (x[b] - p[b]) / cfg.dt_secs)
            })
            .collect();
        match schedule {
            Some(s) => {
                for (b, f) in force.iter_mut().enumerate() {
                    *f = s
                        .get(t)
                        .and_then(|row| row.get(b))
                        .copied()
                        .map_or(DVec2::ZERO, DVec2::from);
                }
            }
            None => {
                for (b, f) in force.iter_mut().enumerate() {
                    cfg.forces.advance(b, f, velocity[b], rng);
                }
            }
        }
        states.push(
            (0..n)
                .map(|b| [x[b].x, x[b].y, velocity[b].x, velocity[b].y])
                .collect(),
        );
        actions.push(force.iter().map(|f| f.to_array()).collect());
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
