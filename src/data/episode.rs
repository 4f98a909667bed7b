//! One Multi-Body episode: per-frame ball states, the random forces applied, and the
//! relation graph that drove the motion.
//!
//! Two on-disk formats hold the same numbers:
//! - JSON (`N.json`), the format vcdn writes, field for field the reference demo files'
//!   (`states`, `actions`, `relations`, plus `*_doc` strings), with vcdn extras (`radius`).
//! - The reference's HDF5 (`N.h5`): datasets `states` `[T, B, 4]`, `actions` `[T, B, 2]`,
//!   `attrs` `[T, B, 1]` (radius), `rels` `[T, P, 2]` (`[type, param]` per pair, constant in time).
//!
//! Coordinates are world units with y up; velocities are finite differences
//! `(x_t - x_{t-1}) / dt` (zero at frame 0), as in the reference.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::relation::{self, Relation, RelationKind};
use crate::error::{Error, Result};

/// Ball radius of the Multi-Body environment (world units).
pub const DEFAULT_RADIUS: f64 = 6.0;

/// Ground truth of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Where the episode came from (free text).
    pub source: String,
    /// Seconds per frame.
    pub dt_secs: f64,
    /// Ball radius in world units.
    pub radius: f64,
    /// `states[t][b] = [x, y, vx, vy]`.
    pub states: Vec<Vec<[f64; 4]>>,
    /// `actions[t][b] = [fx, fy]`, the random force applied during step `t -> t+1`.
    pub actions: Vec<Vec<[f64; 2]>>,
    /// One entry per unordered pair in [`relation::pairs`] order.
    pub relations: Vec<Relation>,
}

impl Episode {
    /// Number of balls.
    pub fn num_balls(&self) -> usize {
        self.states.first().map_or(0, Vec::len)
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.states.len()
    }

    /// Position of ball `b` at frame `t`.
    pub fn position(&self, t: usize, b: usize) -> [f64; 2] {
        let s = self.states[t][b];
        [s[0], s[1]]
    }

    /// Positions of all balls at frame `t`.
    pub fn positions(&self, t: usize) -> Vec<[f64; 2]> {
        (0..self.num_balls()).map(|b| self.position(t, b)).collect()
    }

    /// The relation between balls `a` and `b` (`a != b`).
    pub fn relation(&self, a: usize, b: usize) -> &Relation {
        &self.relations[relation::pair_index(a, b)]
    }

    /// Checks shapes and values; `what` names the episode in the error.
    pub fn validate(&self, what: &Path) -> Result<()> {
        let fail = |m: String| Err(Error::format(what, m));
        let n = self.num_balls();
        if self.states.is_empty() {
            return fail("episode has no frames".into());
        }
        if n < 2 {
            return fail(format!("episode has {n} balls, at least 2 are needed"));
        }
        if let Some(t) = self.states.iter().position(|s| s.len() != n) {
            return fail(format!(
                "frame {t} has {} balls, frame 0 has {n}",
                self.states[t].len()
            ));
        }
        if self.actions.len() != self.states.len() {
            return fail(format!(
                "{} action frames for {} state frames",
                self.actions.len(),
                self.states.len()
            ));
        }
        if let Some(t) = self.actions.iter().position(|a| a.len() != n) {
            return fail(format!(
                "action frame {t} has {} balls, expected {n}",
                self.actions[t].len()
            ));
        }
        // Finite, and within what a physical episode can hold: positions within 10,000 world
        // units of the centre (the view spans +-80), speeds and forces below 10^6.
        let finite = |v: &[f64]| {
            v.iter().enumerate().all(|(k, x)| {
                x.is_finite() && x.abs() <= if k < 2 && v.len() == 4 { 1e4 } else { 1e6 }
            })
        };
        if let Some(t) = self
            .states
            .iter()
            .position(|s| !s.iter().all(|v| finite(v)))
        {
            return fail(format!(
                "frame {t} holds a non-finite or out-of-range state (positions within 10000, speeds below 1e6)"
            ));
        }
        if let Some(t) = self
            .actions
            .iter()
            .position(|s| !s.iter().all(|v| finite(v)))
        {
            return fail(format!(
                "action frame {t} holds a non-finite or out-of-range force (below 1e6)"
            ));
        }
        if !(self.dt_secs.is_finite() && self.dt_secs > 0.0 && self.dt_secs <= 1.0) {
            return fail(format!("dt_secs must be in (0, 1], got {}", self.dt_secs));
        }
        if !(self.radius.is_finite() && self.radius > 0.0 && self.radius <= 100.0) {
            return fail(format!("radius must be in (0, 100], got {}", self.radius));
        }
        relation::validate(&self.relations, n).or_else(|e| fail(e.to_string()))
    }

    /// Reads an episode from `N.json` or `N.h5` (by extension).
    pub fn read(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("json") => Self::read_json(path),
            Some("h5") | Some("hdf5") => Self::read_hdf5(path),
            _ => Err(Error::format(
                path,
                "not an episode file (expected N.json or N.h5)",
            )),
        }
    }

    /// Reads the JSON format.
    pub fn read_json(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let file: EpisodeJson = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(path, format!("malformed episode JSON: {e}")))?;
        let episode = Episode {
            source: file.source.unwrap_or_default(),
            dt_secs: file.dt_secs,
            radius: file.radius.unwrap_or(DEFAULT_RADIUS),
            states: file.states,
            actions: file.actions,
            relations: file.relations,
        };
        if let Some(n) = file.num_balls {
            if n != episode.num_balls() {
                return Err(Error::format(
                    path,
                    format!(
                        "num_balls says {n}, the states hold {}",
                        episode.num_balls()
                    ),
                ));
            }
        }
        episode.validate(path)?;
        Ok(episode)
    }

    /// Reads the reference's HDF5 format.
    pub fn read_hdf5(path: &Path) -> Result<Self> {
        let h5 =
            |e: hdf5_reader::error::Error| Error::format(path, format!("unreadable HDF5: {e}"));
        let file = hdf5_reader::Hdf5File::open(path).map_err(h5)?;
        let read = |name: &str, last: u64| -> Result<(Vec<usize>, Vec<f64>)> {
            let ds = file
                .dataset(name)
                .map_err(|e| Error::format(path, format!("dataset '{name}': {e}")))?;
            let shape: Vec<usize> = ds.shape().iter().map(|&d| d as usize).collect();
            if shape.len() != 3 || shape[2] as u64 != last {
                return Err(Error::format(
                    path,
                    format!("dataset '{name}' has shape {shape:?}, expected [T, N, {last}]"),
                ));
            }
            let mut data = vec![0.0f64; shape.iter().product()];
            ds.read_into(&mut data)
                .map_err(|e| Error::format(path, format!("dataset '{name}': {e}")))?;
            Ok((shape, data))
        };
        let (s_shape, states) = read("states", 4)?;
        let (a_shape, actions) = read("actions", 2)?;
        let (r_shape, rels) = read("rels", 2)?;
        let (frames, balls) = (s_shape[0], s_shape[1]);
        if a_shape[..2] != s_shape[..2] || r_shape[0] != frames {
            return Err(Error::format(
                path,
                format!("dataset shapes disagree: states {s_shape:?}, actions {a_shape:?}, rels {r_shape:?}"),
            ));
        }
        if r_shape[1] != relation::num_pairs(balls) {
            return Err(Error::format(
                path,
                format!(
                    "'rels' lists {} pairs, {balls} balls need {}",
                    r_shape[1],
                    relation::num_pairs(balls)
                ),
            ));
        }
        let radius = match file.dataset("attrs") {
            Ok(ds) if !ds.shape().is_empty() && ds.shape().iter().product::<u64>() > 0 => {
                let mut data = vec![0.0f64; ds.shape().iter().product::<u64>() as usize];
                ds.read_into(&mut data)
                    .map_err(|e| Error::format(path, format!("dataset 'attrs': {e}")))?;
                data[0]
            }
            _ => DEFAULT_RADIUS,
        };
        let mut relations = Vec::with_capacity(r_shape[1]);
        for (k, (i, j)) in relation::pairs(balls).enumerate() {
            let (code, param) = (rels[2 * k], rels[2 * k + 1]);
            let kind = (code.fract() == 0.0)
                .then(|| RelationKind::from_code(code as i64))
                .flatten()
                .ok_or_else(|| {
                    Error::format(
                        path,
                        format!("pair ({i}, {j}) has unknown relation type {code}"),
                    )
                })?;
            relations.push(Relation { i, j, kind, param });
        }
        let episode = Episode {
            source: format!("reference HDF5 {}", path.display()),
            dt_secs: 0.02,
            radius,
            states: (0..frames)
                .map(|t| {
                    (0..balls)
                        .map(|b| {
                            let o = (t * balls + b) * 4;
                            [states[o], states[o + 1], states[o + 2], states[o + 3]]
                        })
                        .collect()
                })
                .collect(),
            actions: (0..frames)
                .map(|t| {
                    (0..balls)
                        .map(|b| {
                            [
                                actions[(t * balls + b) * 2],
                                actions[(t * balls + b) * 2 + 1],
                            ]
                        })
                        .collect()
                })
                .collect(),
            relations,
        };
        episode.validate(path)?;
        Ok(episode)
    }

    /// Serialises to the JSON format (numbers rounded to 6 decimals, as the reference does).
    pub fn to_json(&self) -> Vec<u8> {
        let round = |v: f64| (v * 1e6).round() / 1e6;
        let file = EpisodeJson {
            source: Some(self.source.clone()),
            dt_secs: self.dt_secs,
            num_balls: Some(self.num_balls()),
            radius: Some(self.radius),
            frames: Some(format!(
                "fig_{{t}}.png, t = 0..{}",
                self.num_frames().saturating_sub(1)
            )),
            states_doc: Some(STATES_DOC.into()),
            states: self
                .states
                .iter()
                .map(|f| f.iter().map(|s| s.map(round)).collect())
                .collect(),
            actions_doc: Some(ACTIONS_DOC.into()),
            actions: self
                .actions
                .iter()
                .map(|f| f.iter().map(|a| a.map(round)).collect())
                .collect(),
            relations_doc: Some(RELATIONS_DOC.into()),
            relations: self
                .relations
                .iter()
                .map(|r| Relation {
                    param: round(r.param),
                    ..*r
                })
                .collect(),
        };
        // Serialising plain numbers and strings cannot fail.
        serde_json::to_vec(&file).expect("episode JSON serialisation")
    }
}

const STATES_DOC: &str =
    "per frame, per ball: x, y, vx, vy in world units (y up); vx, vy are finite differences";
const ACTIONS_DOC: &str = "per frame, per ball: random force fx, fy applied that step";
const RELATIONS_DOC: &str = "one entry per unordered pair (i, j), i > j: type 0 = none, 1 = spring (param = rest length), 2 = rod (param = length)";

/// The JSON layout, shared with the reference demo files.
#[derive(Serialize, Deserialize)]
struct EpisodeJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    source: Option<String>,
    dt_secs: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    num_balls: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    radius: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frames: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    states_doc: Option<String>,
    states: Vec<Vec<[f64; 4]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    actions_doc: Option<String>,
    actions: Vec<Vec<[f64; 2]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    relations_doc: Option<String>,
    relations: Vec<Relation>,
}

/// The frame folder that belongs to an episode file: `N.json` -> `N/`.
pub fn frames_dir(episode_path: &Path) -> PathBuf {
    episode_path.with_extension("")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Episode {
        Episode {
            source: "test".into(),
            dt_secs: 0.02,
            radius: 6.0,
            states: vec![vec![[0.0, 1.0, 0.0, 0.0], [2.0, 3.0, 0.0, 0.0]]; 3],
            actions: vec![vec![[0.5, -0.5], [0.0, 0.0]]; 3],
            relations: vec![Relation {
                i: 1,
                j: 0,
                kind: RelationKind::Spring,
                param: 40.0,
            }],
        }
    }

    #[test]
    fn json_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("0.json");
        std::fs::write(&path, tiny().to_json()).unwrap();
        assert_eq!(Episode::read(&path).unwrap(), tiny());
    }

    #[test]
    fn truncated_json_is_a_format_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("0.json");
        let bytes = tiny().to_json();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = Episode::read(&path).unwrap_err().to_string();
        assert!(err.contains("malformed episode JSON"), "{err}");
    }

    #[test]
    fn inconsistent_shapes_are_rejected() {
        let mut e = tiny();
        e.actions.pop();
        assert!(e
            .validate(Path::new("x.json"))
            .unwrap_err()
            .to_string()
            .contains("action frames"));
        let mut e = tiny();
        e.relations.clear();
        assert!(e.validate(Path::new("x.json")).is_err());
    }
}
