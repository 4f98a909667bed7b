//! The Fabric world: a garment (shirt, pants or towel) lying on a table, seen from above, as a
//! grid of particles held by structural, shear and bending distance constraints, solved by
//! position-based dynamics (Müller et al. 2007) with table friction and particle-particle
//! repulsion so that the cloth crumples instead of passing through itself. Every
//! `drag_every` frames one of 8 control points on the contour is picked and dragged by a
//! random displacement over those frames, as the reference does with NVIDIA FleX.
//!
//! World units: the camera sees `[-VIEW_HALF, VIEW_HALF]^2`, y up. One random stream per
//! episode (ChaCha8), so the same seed gives the same episode.

use glam::{DVec2, I64Vec2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::data::cloth::{
    ClothAction, ClothEpisode, Constraint, ConstraintKind, Garment, GarmentKind, Stiffness,
    VIEW_HALF,
};
use crate::error::{Error, Result};

/// Number of control points on the contour.
pub const CONTROL_POINTS: usize = 8;

impl Garment {
    /// A random garment of `kind` (sizes varied per episode).
    pub fn random(kind: GarmentKind, rng: &mut impl Rng) -> Self {
        let mut u = |a: f64, b: f64| rng.random_range(a..b);
        match kind {
            GarmentKind::Towel => {
                let (w, h) = (u(26.0, 46.0), u(22.0, 40.0));
                Garment {
                    kind,
                    sizes: vec![("width".into(), w), ("height".into(), h)],
                    parts: vec![[-w / 2.0, -h / 2.0, w / 2.0, h / 2.0]],
                    cuts: Vec::new(),
                }
            }
            GarmentKind::Shirt => {
                let (bw, bh) = (u(22.0, 32.0), u(26.0, 38.0));
                let (sl, sw) = (u(8.0, 20.0), u(7.0, 10.0));
                let (nw, nd) = (u(6.0, 10.0), u(2.5, 4.5));
                Garment {
                    kind,
                    sizes: vec![
                        ("body_width".into(), bw),
                        ("body_height".into(), bh),
                        ("sleeve_length".into(), sl),
                        ("sleeve_width".into(), sw),
                    ],
                    parts: vec![
                        [-bw / 2.0, -bh / 2.0, bw / 2.0, bh / 2.0],
                        [-bw / 2.0 - sl, bh / 2.0 - sw, -bw / 2.0, bh / 2.0],
                        [bw / 2.0, bh / 2.0 - sw, bw / 2.0 + sl, bh / 2.0],
                    ],
                    cuts: vec![[-nw / 2.0, bh / 2.0 - nd, nw / 2.0, bh / 2.0 + 1.0]],
                }
            }
            GarmentKind::Pants => {
                let (ww, wh) = (u(22.0, 32.0), u(6.0, 10.0));
                let (ll, lw) = (u(18.0, 34.0), u(9.0, 13.0));
                let lw = lw.min(ww / 2.0 - 1.5);
                let top = (wh + ll) / 2.0;
                Garment {
                    kind,
                    sizes: vec![
                        ("waist_width".into(), ww),
                        ("waist_height".into(), wh),
                        ("leg_length".into(), ll),
                        ("leg_width".into(), lw),
                    ],
                    parts: vec![
                        [-ww / 2.0, top - wh, ww / 2.0, top],
                        [-ww / 2.0, top - wh - ll, -ww / 2.0 + lw, top - wh + 0.5],
                        [ww / 2.0 - lw, top - wh - ll, ww / 2.0, top - wh + 0.5],
                    ],
                    cuts: Vec::new(),
                }
            }
        }
    }

    /// Whether `p` (garment frame) lies on the cloth.
    pub fn contains(&self, p: DVec2) -> bool {
        let inside = |r: &[f64; 4]| p.x >= r[0] && p.x <= r[2] && p.y >= r[1] && p.y <= r[3];
        self.parts.iter().any(inside) && !self.cuts.iter().any(inside)
    }
}

/// Options of the Fabric world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClothConfig {
    /// Frames per episode.
    pub num_frames: usize,
    /// Seconds per frame (the reference: 1/60).
    pub dt_secs: f64,
    /// Solver substeps per frame.
    pub substeps: usize,
    /// Constraint iterations per substep.
    pub iterations: usize,
    /// Grid spacing of the particles (world units).
    pub spacing: f64,
    /// Garments to draw from (uniformly).
    pub garments: Vec<GarmentKind>,
    /// Range `[lo, hi]` (within [0, 1]) the per-episode structural stiffness is drawn from,
    /// uniformly.
    pub structural_range: [f64; 2],
    /// Range `[lo, hi]` (within [0, 1]) the per-episode shear stiffness is drawn from, uniformly.
    pub shear_range: [f64; 2],
    /// Range `[lo, hi]` (within [0, 1]) the per-episode bending stiffness is drawn from, uniformly.
    pub bending_range: [f64; 2],
    /// Air damping: velocities decay as `exp(-damping dt)`.
    pub damping: f64,
    /// Table friction (Coulomb, kinetic): the deceleration it can apply to a particle
    /// (world units / s^2); slow particles stop, so the far side of a dragged cloth lags.
    pub friction: f64,
    /// A new control point is dragged every this many frames.
    pub drag_every: usize,
    /// Largest drag displacement (world units).
    pub max_drag: f64,
}

impl Default for ClothConfig {
    fn default() -> Self {
        ClothConfig {
            num_frames: 300,
            dt_secs: 1.0 / 60.0,
            substeps: 3,
            iterations: 16,
            spacing: 2.5,
            garments: GarmentKind::ALL.to_vec(),
            structural_range: [0.95, 1.0],
            shear_range: [0.75, 1.0],
            bending_range: [0.1, 0.6],
            damping: 2.0,
            friction: 600.0,
            drag_every: 5,
            max_drag: 8.0,
        }
    }
}

impl ClothConfig {
    /// Checks that the options make a simulable world: at least 1 frame and 1 garment, a spacing in
    /// (0.5, 10], stiffness ranges within [0, 1], positive dt and non-negative damping, friction
    /// and drag.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::invalid(m));
        if !(1..=crate::sim::multibody::MAX_FRAMES).contains(&self.num_frames) {
            return bad(format!(
                "an episode has 1 to {} frames, got {}",
                crate::sim::multibody::MAX_FRAMES,
                self.num_frames
            ));
        }
        if self.garments.is_empty() {
            return bad("at least one garment kind is needed".into());
        }
        if !(self.spacing > 0.5 && self.spacing <= 10.0) {
            return bad(format!(
                "cloth spacing must be in (0.5, 10], got {}",
                self.spacing
            ));
        }
        if !(1..=1000).contains(&self.drag_every)
            || !(1..=100).contains(&self.substeps)
            || !(1..=1000).contains(&self.iterations)
        {
            return bad(format!(
                "drag interval 1..=1000, substeps 1..=100 and iterations 1..=1000, got {}, {} and {}",
                self.drag_every, self.substeps, self.iterations
            ));
        }
        for (name, r) in [
            ("structural", self.structural_range),
            ("shear", self.shear_range),
            ("bending", self.bending_range),
        ] {
            if !(0.0 <= r[0] && r[0] <= r[1] && r[1] <= 1.0) {
                return bad(format!(
                    "{name} stiffness range must lie in [0, 1], got {r:?}"
                ));
            }
        }
        if !(self.dt_secs > 0.0
            && self.friction >= 0.0
            && self.damping >= 0.0
            && self.max_drag >= 0.0)
        {
            return bad("dt must be positive; damping, friction and drag non-negative".into());
        }
        Ok(())
    }
}

/// The particle grid of a garment: rest positions, constraints, triangles, contour.
struct Mesh {
    rest: Vec<DVec2>,
    constraints: Vec<Constraint>,
    triangles: Vec<[usize; 3]>,
    contour: Vec<usize>,
}

fn build_mesh(g: &Garment, h: f64) -> Result<Mesh> {
    // The bounding box of the parts.
    let (mut lo, mut hi) = (DVec2::MAX, DVec2::MIN);
    for r in &g.parts {
        lo = lo.min(DVec2::new(r[0], r[1]));
        hi = hi.max(DVec2::new(r[2], r[3]));
    }
    let cells = ((hi - lo) / h).floor().as_i64vec2() + 1;
    let mut index = std::collections::HashMap::new();
    let mut rest = Vec::new();
    for j in 0..cells.y {
        for i in 0..cells.x {
            let p = lo + DVec2::new(i as f64, j as f64) * h;
            if g.contains(p) {
                index.insert((i, j), rest.len());
                rest.push(p);
            }
        }
    }
    if rest.len() < 4 {
        return Err(Error::invalid(format!(
            "the garment is too small for a grid spacing of {h}: {} particles",
            rest.len()
        )));
    }
    let mut constraints = Vec::new();
    let families: [(ConstraintKind, &[(i64, i64)]); 3] = [
        (ConstraintKind::Structural, &[(1, 0), (0, 1)]),
        (ConstraintKind::Shear, &[(1, 1), (1, -1)]),
        (ConstraintKind::Bending, &[(2, 0), (0, 2)]),
    ];
    let mut keys: Vec<(i64, i64)> = index.keys().copied().collect();
    keys.sort_by_key(|&(i, j)| (j, i));
    for &(i, j) in &keys {
        let a = index[&(i, j)];
        for (kind, offsets) in families {
            for &(di, dj) in offsets {
                if let Some(&b) = index.get(&(i + di, j + dj)) {
                    let d = ((di * di + dj * dj) as f64).sqrt() * h;
                    constraints.push(Constraint {
                        a,
                        b,
                        rest: d,
                        kind,
                    });
                }
            }
        }
    }
    let mut triangles = Vec::new();
    let mut contour = Vec::new();
    for &(i, j) in &keys {
        let a = index[&(i, j)];
        if let (Some(&b), Some(&c), Some(&d)) = (
            index.get(&(i + 1, j)),
            index.get(&(i + 1, j + 1)),
            index.get(&(i, j + 1)),
        ) {
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
        let neighbours = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .filter(|(di, dj)| index.contains_key(&(i + di, j + dj)))
            .count();
        if neighbours < 4 {
            contour.push(a);
        }
    }
    Ok(Mesh {
        rest,
        constraints,
        triangles,
        contour,
    })
}

/// The `n` contour particles that stick out furthest in `n` evenly spaced directions from
/// the centroid (distinct where the contour allows).
fn pick_control_points(rest: &[DVec2], contour: &[usize], n: usize) -> Vec<usize> {
    let c = centroid(rest);
    let mut picked: Vec<usize> = Vec::with_capacity(n);
    for k in 0..n {
        let dir = DVec2::from_angle(std::f64::consts::TAU * k as f64 / n as f64);
        let best = contour
            .iter()
            .copied()
            .filter(|p| !picked.contains(p))
            .max_by(|&p, &q| {
                let score = |i: usize| (rest[i] - c).dot(dir);
                score(p).total_cmp(&score(q))
            });
        if let Some(b) = best {
            picked.push(b);
        }
    }
    picked
}

fn centroid(pts: &[DVec2]) -> DVec2 {
    pts.iter().sum::<DVec2>() / pts.len().max(1) as f64
}

/// The PBD state of one cloth.
pub struct ClothSim {
    /// Current particle positions, `pos[p]` (world units, y up).
    pub pos: Vec<DVec2>,
    /// Rest distances along the cloth from each grip used so far, for its tethers.
    tethers: std::collections::HashMap<usize, Vec<f64>>,
    vel: Vec<DVec2>,
    inv_mass: Vec<f64>,
    constraints: Vec<Constraint>,
    stiffness: Stiffness,
    /// Pairs closer than this (and not joined by a structural or shear constraint) repel.
    min_distance: f64,
    /// Particles joined by a structural or shear constraint (skipped by the repulsion).
    joined: Vec<Vec<usize>>,
    config: ClothConfig,
}

impl ClothSim {
    fn new(
        pos: Vec<DVec2>,
        constraints: Vec<Constraint>,
        stiffness: Stiffness,
        config: &ClothConfig,
    ) -> Self {
        let n = pos.len();
        let mut joined = vec![Vec::new(); n];
        for c in &constraints {
            if c.kind != ConstraintKind::Bending {
                joined[c.a].push(c.b);
                joined[c.b].push(c.a);
            }
        }
        ClothSim {
            tethers: Default::default(),
            vel: vec![DVec2::ZERO; n],
            inv_mass: vec![1.0; n],
            pos,
            constraints,
            stiffness,
            min_distance: 0.9 * config.spacing,
            joined,
            config: config.clone(),
        }
    }

    /// Advances one frame; `drag` moves particle `p` by `delta` over the frame, kinematically.
    pub fn step(&mut self, drag: Option<(usize, DVec2)>) {
        let sub = self.config.substeps;
        let dt = self.config.dt_secs / sub as f64;
        let decay = (-self.config.damping * dt).exp();
        let slow = self.config.friction * dt;
        let per_iter =
            |k: f64| 1.0 - (1.0 - k.clamp(0.0, 1.0)).powf(1.0 / self.config.iterations as f64);
        let (ks, kh, kb) = (
            per_iter(self.stiffness.structural),
            per_iter(self.stiffness.shear),
            per_iter(self.stiffness.bending),
        );
        if let Some((p, _)) = drag {
            self.inv_mass[p] = 0.0;
        }
        for _ in 0..sub {
            let prev = self.pos.clone();
            if let Some((p, _)) = drag {
                // The grip moves with the hand only, not with its own momentum.
                self.vel[p] = DVec2::ZERO;
            }
            for (p, v) in self.pos.iter_mut().zip(self.vel.iter_mut()) {
                // Table friction takes up to `friction * dt` of the speed (a slow particle
                // stops), then air damping; applied to velocities so that constraint
                // corrections are never undone.
                let speed = v.length();
                let keep = if speed <= slow {
                    0.0
                } else {
                    (1.0 - slow / speed) * decay
                };
                *v *= keep;
                *p += *v * dt;
            }
            if let Some((p, delta)) = drag {
                self.pos[p] += delta / sub as f64;
            }
            for _ in 0..self.config.iterations {
                for c in &self.constraints {
                    let k = match c.kind {
                        ConstraintKind::Structural => ks,
                        ConstraintKind::Shear => kh,
                        ConstraintKind::Bending => kb,
                    };
                    project_distance(&mut self.pos, &self.inv_mass, c.a, c.b, c.rest, k);
                }
                self.repel();
                if let Some((p, _)) = drag {
                    self.tether(p);
                }
            }
            for ((v, p), q) in self.vel.iter_mut().zip(&self.pos).zip(&prev) {
                *v = (*p - *q) / dt;
            }
        }
        if let Some((p, _)) = drag {
            self.inv_mass[p] = 1.0;
            // The grip lets go without flinging the point.
            self.vel[p] = DVec2::ZERO;
        }
    }

    /// Long-range attachments (Kim et al. 2012) to the grip `g`: no particle may be further
    /// from it than at rest, so a kinematic grip cannot stretch the cloth however many
    /// particles the solver has to reach.
    fn tether(&mut self, g: usize) {
        if !self.tethers.contains_key(&g) {
            let d = self.geodesic_from(g);
            self.tethers.insert(g, d);
        }
        let limits = &self.tethers[&g];
        let grip = self.pos[g];
        for (i, (p, &w)) in self.pos.iter_mut().zip(&self.inv_mass).enumerate() {
            if i == g || w == 0.0 || !limits[i].is_finite() {
                continue;
            }
            let limit = limits[i] * 1.02;
            let d = *p - grip;
            let len = d.length();
            if len > limit {
                *p = grip + d * (limit / len);
            }
        }
    }

    /// Rest distance from particle `g` to every particle along the cloth (Dijkstra over the
    /// structural and shear edges): across the gap between trouser legs, or from sleeve to
    /// sleeve, the straight line would tether what the cloth does not join.
    fn geodesic_from(&self, g: usize) -> Vec<f64> {
        let n = self.pos.len();
        let mut adj: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        for c in self
            .constraints
            .iter()
            .filter(|c| c.kind != ConstraintKind::Bending)
        {
            adj[c.a].push((c.b, c.rest));
            adj[c.b].push((c.a, c.rest));
        }
        let mut dist = vec![f64::INFINITY; n];
        let mut heap = std::collections::BinaryHeap::new();
        dist[g] = 0.0;
        // Max-heap on the negated distance, in fixed-point so that it orders exactly.
        heap.push((std::cmp::Reverse(0u64), g));
        while let Some((std::cmp::Reverse(key), i)) = heap.pop() {
            let d = key as f64 / 1e9;
            if d > dist[i] + 1e-9 {
                continue;
            }
            for &(j, w) in &adj[i] {
                let nd = dist[i] + w;
                if nd < dist[j] - 1e-12 {
                    dist[j] = nd;
                    heap.push((std::cmp::Reverse((nd * 1e9) as u64), j));
                }
            }
        }
        dist
    }

    /// Pushes apart particles closer than `min_distance` that no structural or shear
    /// constraint joins (a spatial hash with cells of that size).
    fn repel(&mut self) {
        let r = self.min_distance;
        let cell = |p: DVec2| (p / r).floor().as_i64vec2();
        let mut grid: std::collections::HashMap<I64Vec2, Vec<usize>> = Default::default();
        for (i, p) in self.pos.iter().enumerate() {
            grid.entry(cell(*p)).or_default().push(i);
        }
        for i in 0..self.pos.len() {
            let home = cell(self.pos[i]);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    let Some(list) = grid.get(&(home + I64Vec2::new(dx, dy))) else {
                        continue;
                    };
                    for &j in list {
                        if j <= i || self.joined[i].contains(&j) {
                            continue;
                        }
                        project_min_distance(&mut self.pos, &self.inv_mass, i, j, r);
                    }
                }
            }
        }
    }
}

fn project_distance(pos: &mut [DVec2], w: &[f64], a: usize, b: usize, rest: f64, k: f64) {
    let (wa, wb) = (w[a], w[b]);
    if wa + wb == 0.0 {
        return;
    }
    let d = pos[b] - pos[a];
    let len = d.length();
    if len < 1e-9 {
        return;
    }
    let corr = k * (len - rest) / (len * (wa + wb));
    pos[a] += wa * corr * d;
    pos[b] -= wb * corr * d;
}

fn project_min_distance(pos: &mut [DVec2], w: &[f64], a: usize, b: usize, r: f64) {
    let d = pos[b] - pos[a];
    let len2 = d.length_squared();
    if len2 >= r * r {
        return;
    }
    let (wa, wb) = (w[a], w[b]);
    if wa + wb == 0.0 {
        return;
    }
    let len = len2.sqrt().max(1e-9);
    // Coincident particles separate along a fixed direction (deterministic).
    let n = if len2 > 1e-18 { d / len } else { DVec2::X };
    let corr = (r - len) / (wa + wb);
    pos[a] -= wa * corr * n;
    pos[b] += wb * corr * n;
}

/// Simulates one episode with its own random stream.
pub fn simulate(config: &ClothConfig, seed: u64) -> Result<ClothEpisode> {
    config.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let kind = config.garments[rng.random_range(0..config.garments.len())];
    let garment = Garment::random(kind, &mut rng);
    let mesh = build_mesh(&garment, config.spacing)?;
    let mut u = |r: [f64; 2]| {
        if r[1] > r[0] {
            rng.random_range(r[0]..r[1])
        } else {
            r[0]
        }
    };
    let stiffness = Stiffness {
        structural: u(config.structural_range),
        shear: u(config.shear_range),
        bending: u(config.bending_range),
    };
    // Lay the garment down turned by a random angle, near the centre.
    let angle = rng.random_range(0.0..std::f64::consts::TAU);
    let shift = DVec2::new(rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0));
    let c = centroid(&mesh.rest);
    let rotation = DVec2::from_angle(angle);
    let start: Vec<DVec2> = mesh
        .rest
        .iter()
        .map(|&p| rotation.rotate(p - c) + shift)
        .collect();
    let control_points = pick_control_points(&mesh.rest, &mesh.contour, CONTROL_POINTS);
    let hue = rng.random_range(0..6usize);
    let color = FABRIC_COLORS[hue];
    let mut sim = ClothSim::new(start, mesh.constraints.clone(), stiffness, config);
    let mut positions = Vec::with_capacity(config.num_frames);
    let mut actions = Vec::with_capacity(config.num_frames);
    let mut current = ClothAction {
        control: 0,
        particle: control_points[0],
        delta: [0.0, 0.0],
    };
    for t in 0..config.num_frames {
        positions.push(sim.pos.iter().map(|p| p.as_vec2().to_array()).collect());
        if t % config.drag_every == 0 {
            let k = rng.random_range(0..control_points.len());
            let r = config.max_drag * rng.random_range(0.0f64..1.0).sqrt();
            let a = rng.random_range(0.0..std::f64::consts::TAU);
            // Keep the dragged point on the table: aim back inside when it would leave.
            let p = sim.pos[control_points[k]];
            let lim = VIEW_HALF * 0.8;
            // Per component with f64::clamp (glam's clamp is max-then-min, which treats NaN
            // differently).
            let target = (p + r * DVec2::from_angle(a)).map(|v| v.clamp(-lim, lim));
            current = ClothAction {
                control: k,
                particle: control_points[k],
                delta: ((target - p) / config.drag_every as f64).to_array(),
            };
        }
        actions.push(current);
        sim.step(Some((current.particle, DVec2::from(current.delta))));
    }
    Ok(ClothEpisode {
        env: "cloth".into(),
        garment,
        stiffness,
        dt_secs: config.dt_secs,
        spacing: config.spacing,
        rest: mesh.rest.iter().map(|p| p.to_array()).collect(),
        triangles: mesh.triangles,
        constraints: mesh.constraints,
        control_points,
        positions,
        actions,
        color,
    })
}

/// Fabric colours episodes draw from.
const FABRIC_COLORS: [[u8; 3]; 6] = [
    [62, 84, 150],
    [150, 52, 52],
    [56, 120, 80],
    [190, 150, 60],
    [110, 70, 140],
    [70, 130, 150],
];

#[cfg(test)]
mod tests {
    use super::*;

    fn short(garments: Vec<GarmentKind>, frames: usize) -> ClothConfig {
        ClothConfig {
            num_frames: frames,
            garments,
            ..Default::default()
        }
    }

    #[test]
    fn garments_are_grids_with_contours_and_eight_control_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for kind in GarmentKind::ALL {
            let g = Garment::random(kind, &mut rng);
            let m = build_mesh(&g, 2.5).unwrap();
            assert!(m.rest.len() > 60, "{kind:?}: {} particles", m.rest.len());
            assert!(m.triangles.len() > m.rest.len() / 2);
            assert!(m.contour.len() < m.rest.len());
            let cps = pick_control_points(&m.rest, &m.contour, CONTROL_POINTS);
            assert_eq!(cps.len(), CONTROL_POINTS);
            assert!(cps.iter().all(|p| m.contour.contains(p)));
            for kind in [
                ConstraintKind::Structural,
                ConstraintKind::Shear,
                ConstraintKind::Bending,
            ] {
                assert!(m.constraints.iter().any(|c| c.kind == kind));
            }
        }
        // A shirt has a neckline cut and sleeves wider than its body.
        let shirt = Garment::random(GarmentKind::Shirt, &mut rng);
        let body = shirt.parts[0];
        assert!(!shirt.contains(DVec2::new(0.0, body[3] - 0.5)));
        assert!(shirt.contains(DVec2::new(body[0] - 1.0, body[3] - 1.0)));
        // Pants have a gap between the legs.
        let pants = Garment::random(GarmentKind::Pants, &mut rng);
        let leg = pants.parts[1];
        assert!(!pants.contains(DVec2::new(0.0, leg[1] + 1.0)));
    }

    #[test]
    fn a_dragged_point_pulls_its_neighbours_more_than_the_far_side() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let g = Garment::random(GarmentKind::Towel, &mut rng);
        let m = build_mesh(&g, 2.5).unwrap();
        let cfg = ClothConfig::default();
        let stiff = Stiffness {
            structural: 1.0,
            shear: 0.8,
            bending: 0.2,
        };
        let mut sim = ClothSim::new(m.rest.clone(), m.constraints.clone(), stiff, &cfg);
        // The bottom-left corner, pushed diagonally into the towel: the cloth near it gives
        // way, the far corner (held by the table's friction) barely moves.
        let grip = m.contour[0];
        for _ in 0..10 {
            sim.step(Some((grip, DVec2::splat(0.7))));
        }
        let moved = |i: usize| sim.pos[i].distance(m.rest[i]);
        let dist = |i: usize| m.rest[i].distance(m.rest[grip]);
        assert!(
            (moved(grip) - 98f64.sqrt()).abs() < 1e-9,
            "the grip follows the hand"
        );
        let near: Vec<usize> = (0..m.rest.len())
            .filter(|&i| i != grip && dist(i) < 3.0)
            .collect();
        let far = (0..m.rest.len())
            .max_by(|&a, &b| dist(a).total_cmp(&dist(b)))
            .unwrap();
        assert!(!near.is_empty());
        for &i in &near {
            assert!(moved(i) > 5.0, "neighbour {i} moved {}", moved(i));
            assert!(
                moved(i) > moved(far),
                "near {} vs far {}",
                moved(i),
                moved(far)
            );
        }
        // Without a drag nothing moves.
        let mut still = ClothSim::new(m.rest.clone(), m.constraints.clone(), stiff, &cfg);
        still.step(None);
        assert!(still
            .pos
            .iter()
            .zip(&m.rest)
            .all(|(p, q)| (*p - *q).abs().max_element() < 1e-12));
    }

    #[test]
    fn a_300_frame_episode_stays_finite_connected_and_barely_overlaps_itself() {
        for seed in 0..3u64 {
            let cfg = short(GarmentKind::ALL.to_vec(), 300);
            let ep = simulate(&cfg, seed).unwrap();
            assert_eq!(ep.num_frames(), 300);
            assert_eq!(ep.actions.len(), 300);
            let h = cfg.spacing;
            for (t, frame) in ep.positions.iter().enumerate() {
                assert!(frame.iter().all(|p| p[0].is_finite() && p[1].is_finite()));
                // Structural constraints hold: no edge torn (twice its rest length) and on
                // average edges stretch by less than 5%. Shorter projected edges are fine:
                // seen from above, that is the cloth wrinkling.
                let ratios: Vec<f64> = ep
                    .constraints
                    .iter()
                    .filter(|c| c.kind == ConstraintKind::Structural)
                    .map(|c| {
                        let (a, b) = (frame[c.a], frame[c.b]);
                        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() as f64 / c.rest
                    })
                    .collect();
                let worst = ratios.iter().copied().fold(0.0f64, f64::max);
                let stretch =
                    ratios.iter().map(|r| (r - 1.0).max(0.0)).sum::<f64>() / ratios.len() as f64;
                assert!(
                    worst < 2.0 && stretch < 0.05,
                    "seed {seed} frame {t}: structural edges stretched to {worst:.2} (worst), by {stretch:.3} on average"
                );
                // Folding through itself would put unrelated particles on top of each other.
                let close = (0..frame.len())
                    .filter(|&i| {
                        (0..frame.len()).any(|j| {
                            j != i && {
                                let d = ((frame[i][0] - frame[j][0]).powi(2)
                                    + (frame[i][1] - frame[j][1]).powi(2))
                                .sqrt() as f64;
                                d < 0.3 * h
                            }
                        })
                    })
                    .count();
                assert!(
                    close * 50 <= frame.len(),
                    "seed {seed} frame {t}: {close} of {} particles overlap",
                    frame.len()
                );
            }
            // The cloth moved, and stayed mostly in view.
            let first = &ep.positions[0];
            let last = &ep.positions[299];
            let moved = first
                .iter()
                .zip(last)
                .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
                .fold(0f32, f32::max);
            assert!(moved > 5.0, "seed {seed}: the cloth did not move");
            let inside = last
                .iter()
                .filter(|p| p[0].abs() < VIEW_HALF as f32 && p[1].abs() < VIEW_HALF as f32)
                .count();
            assert!(inside * 10 >= last.len() * 9);
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_episode() {
        let cfg = short(GarmentKind::ALL.to_vec(), 30);
        assert_eq!(
            simulate(&cfg, 5).unwrap().to_json(),
            simulate(&cfg, 5).unwrap().to_json()
        );
        assert_ne!(
            simulate(&cfg, 5).unwrap().to_json(),
            simulate(&cfg, 6).unwrap().to_json()
        );
    }

    #[test]
    fn bad_configs_are_rejected() {
        for cfg in [
            ClothConfig {
                num_frames: 0,
                ..Default::default()
            },
            ClothConfig {
                garments: vec![],
                ..Default::default()
            },
            ClothConfig {
                bending_range: [0.5, 1.5],
                ..Default::default()
            },
            ClothConfig {
                spacing: 0.0,
                ..Default::default()
            },
        ] {
            assert!(simulate(&cfg, 0).is_err());
        }
    }
}
