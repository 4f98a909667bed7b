//! The Fabric world's episodes as written to `N.json`: the garment, its particle grid and
//! constraints, particle positions per frame and the drag actions. Simulated by
//! `sim::cloth`; read here so that every layer can use them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Half the side of the square the camera sees (world units).
pub const VIEW_HALF: f64 = 50.0;
/// Which garments episodes use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GarmentKind {
    /// A T-shirt: a body with two sleeves, the neckline cut out.
    Shirt,
    /// Trousers: a waistband and two legs.
    Pants,
    /// A plain rectangle.
    Towel,
}

impl GarmentKind {
    /// Every garment kind (the Fabric world's default mix).
    pub const ALL: [GarmentKind; 3] = [GarmentKind::Shirt, GarmentKind::Pants, GarmentKind::Towel];
}

/// A garment's outline: a union of axis-aligned rectangles minus cut-outs, in the garment's
/// own frame (world units), with the sizes that made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Garment {
    /// Which garment this outline is.
    pub kind: GarmentKind,
    /// Named sizes (world units), e.g. `sleeve_length`.
    pub sizes: Vec<(String, f64)>,
    /// `[x0, y0, x1, y1]` rectangles whose union is the cloth.
    pub parts: Vec<[f64; 4]>,
    /// Rectangles cut out of the union (a shirt's neckline, the gap between trouser legs).
    pub cuts: Vec<[f64; 4]>,
}

/// Constraint families, with the grid offsets that make them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConstraintKind {
    /// Grid neighbours (offsets (1, 0) and (0, 1)): the cloth's resistance to stretching.
    Structural,
    /// Diagonal neighbours (offsets (1, 1) and (1, -1)): resistance to shearing.
    Shear,
    /// Particles two apart along the grid (offsets (2, 0) and (0, 2)): resistance to folding.
    Bending,
}

/// A distance constraint between two particles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Constraint {
    /// First particle (index into the episode's particles).
    pub a: usize,
    /// Second particle.
    pub b: usize,
    /// Rest distance between the two (world units).
    pub rest: f64,
    /// The family, which selects the stiffness.
    pub kind: ConstraintKind,
}

/// Stiffness of each family, in [0, 1] as in PBD (Müller et al. 2007): the fraction of a
/// constraint's error corrected over the `iterations` of one substep (each iteration applies
/// `1 - (1 - k)^(1 / iterations)`), so it does not depend on the iteration count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stiffness {
    /// Stiffness of the structural constraints.
    pub structural: f64,
    /// Stiffness of the shear constraints.
    pub shear: f64,
    /// Stiffness of the bending constraints.
    pub bending: f64,
}

/// The action of one frame: which control point is being dragged and by how much this frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClothAction {
    /// Index into the episode's `control_points`.
    pub control: usize,
    /// The dragged particle.
    pub particle: usize,
    /// Displacement applied during this frame (world units).
    pub delta: [f64; 2],
}

/// A simulated cloth episode, as written to `N.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClothEpisode {
    /// Always `"cloth"` (written first, which tells cloth episodes from Multi-Body ones).
    pub env: String,
    /// The garment's outline and sizes.
    pub garment: Garment,
    /// This episode's stiffness of each constraint family.
    pub stiffness: Stiffness,
    /// Seconds per frame.
    pub dt_secs: f64,
    /// Grid spacing of the particles at rest (world units).
    pub spacing: f64,
    /// Rest positions (garment frame, world units) of every particle.
    pub rest: Vec<[f64; 2]>,
    /// Triangles of the cloth surface (particle indices, counter-clockwise at rest).
    pub triangles: Vec<[usize; 3]>,
    /// Distance constraints between particles (structural, shear and bending).
    pub constraints: Vec<Constraint>,
    /// The 8 control points on the contour (particle indices).
    pub control_points: Vec<usize>,
    /// `positions[t][p]`, world units.
    pub positions: Vec<Vec<[f32; 2]>>,
    /// `actions[t]`: the drag acting during frame `t` (from `t` to `t + 1`).
    pub actions: Vec<ClothAction>,
    /// Base colour of the fabric.
    pub color: [u8; 3],
}

impl ClothEpisode {
    /// Frames in the episode.
    pub fn num_frames(&self) -> usize {
        self.positions.len()
    }

    /// Particles of the garment's grid.
    pub fn num_particles(&self) -> usize {
        self.rest.len()
    }

    /// The episode as the bytes of its `N.json` (`env` first, which `is_cloth_episode` relies on).
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("cloth episode serialisation")
    }
}

impl ClothEpisode {
    /// Reads a cloth episode JSON.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let ep: ClothEpisode = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(path, format!("not a cloth episode: {e}")))?;
        if ep.env != "cloth" {
            return Err(Error::format(
                path,
                format!("env is '{}', not 'cloth'", ep.env),
            ));
        }
        let n = ep.rest.len();
        let bad_index = ep.positions.iter().any(|f| f.len() != n)
            || ep.actions.iter().any(|a| a.particle >= n)
            || ep.control_points.iter().any(|&p| p >= n)
            || ep.actions.len() != ep.positions.len();
        if n == 0 || bad_index {
            return Err(Error::format(
                path,
                "inconsistent cloth episode (particle counts or indices do not agree)",
            ));
        }
        Ok(ep)
    }

    /// Normalised image coordinates of a world point: `(x, -y) / VIEW_HALF`, in [-1, 1]
    /// across the frame (x right, y down), like keypoints.
    pub fn normalised(p: [f32; 2]) -> [f32; 2] {
        [p[0] / VIEW_HALF as f32, -p[1] / VIEW_HALF as f32]
    }
}

/// Whether `path` holds a cloth episode (its JSON says `"env": "cloth"`), without parsing
/// the rest.
pub fn is_cloth_episode(path: &Path) -> bool {
    if path.extension().and_then(|e| e.to_str()) != Some("json") {
        return false;
    }
    let Ok(bytes) = std::fs::read(path) else {
        return false;
    };
    // The writer puts `env` first; look at the head only.
    let head = &bytes[..bytes.len().min(64)];
    std::str::from_utf8(head).is_ok_and(|h| h.contains("\"env\":\"cloth\""))
}
