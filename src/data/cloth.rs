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
    Shirt,
    Pants,
    Towel,
}

impl GarmentKind {
    pub const ALL: [GarmentKind; 3] = [GarmentKind::Shirt, GarmentKind::Pants, GarmentKind::Towel];
}

/// A garment's outline: a union of axis-aligned rectangles minus cut-outs, in the garment's
/// own frame (world units), with the sizes that made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Garment {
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
    Structural,
    Shear,
    Bending,
}

/// A distance constraint between two particles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Constraint {
    pub a: usize,
    pub b: usize,
    pub rest: f64,
    pub kind: ConstraintKind,
}

/// Stiffness of each family (0..1 per solver iteration, as in PBD).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stiffness {
    pub structural: f64,
    pub shear: f64,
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
    pub env: String,
    pub garment: Garment,
    pub stiffness: Stiffness,
    pub dt_secs: f64,
    pub spacing: f64,
    /// Rest positions (garment frame, world units) of every particle.
    pub rest: Vec<[f64; 2]>,
    /// Triangles of the cloth surface (particle indices, counter-clockwise at rest).
    pub triangles: Vec<[usize; 3]>,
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
    pub fn num_frames(&self) -> usize {
        self.positions.len()
    }

    pub fn num_particles(&self) -> usize {
        self.rest.len()
    }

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
