//! Keypoint tracks: what the inference and dynamics modules consume. A track holds keypoint
//! positions per frame (in the perception's [-1, 1] coordinates, x right, y down), the
//! actions mapped to keypoints, and, for simulated or reference episodes, the ground truth
//! aligned to the keypoints (which keypoint is which ball, the true relations).
//!
//! Tracks come from ground truth (`x / 80, -y / 80`, the ablation) or from a perception
//! checkpoint. Detections are cached on disk beside the data (`DATA/.vcdn-cache/`), keyed by
//! a hash of the perception weights and of the episode list, so that training runs and
//! evaluations detect each frame once.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use super::checkpoint::{fnv1a, read_safetensors, safetensors_bytes, LoadedPerception};
use super::perception::{LOST_KEYPOINT_SPREAD, UNUSED_KEYPOINT_SPREAD};
use super::spares::{self, median_spread};
use crate::data::cloth::{is_cloth_episode, ClothEpisode, VIEW_HALF};
use crate::data::dataset::EpisodeEntry;
use crate::data::episode::Episode;
use crate::data::matching::{match_keypoints, normalised_truth};
use crate::data::relation::{self, RelationKind};
use crate::data::video::Video;
use crate::error::{Error, Result};
use crate::io::write_atomic;

/// Ground truth aligned to a track's keypoints.
#[derive(Debug, Clone)]
pub struct TrackTruth {
    /// `ball_to_node[b]`: the keypoint that follows ball `b`.
    pub ball_to_node: Vec<usize>,
    /// True ball positions per frame, normalised like keypoints.
    pub balls: Vec<Vec<[f32; 2]>>,
    /// Per unordered keypoint pair (reference order): the true relation and its parameter
    /// (world units) when both keypoints follow a ball.
    pub pairs: Vec<Option<(RelationKind, f64)>>,
    /// Keypoint-to-ball mean squared error of the matching.
    pub keypoint_mse: f64,
}

/// Keypoints (and actions) of one episode or video.
#[derive(Debug, Clone)]
pub struct Track {
    /// What the track is of, for messages and reports (a dataset episode's index `N`, or the
    /// source's name).
    pub name: String,
    /// `[T][N]` keypoint positions (of a detection, with the frames where a keypoint lost its
    /// object filled in: see [`found_keypoints`]).
    pub keypoints: Vec<Vec<[f32; 2]>>,
    /// `[T][N]`: whether keypoint `k` lost its object in frame `t` (its position there is
    /// filled in, not seen). All false for ground truth and for plain keypoint lists.
    pub lost: Vec<Vec<bool>>,
    /// `[T][N]` forces on each keypoint's ball (zero where unknown).
    pub actions: Vec<Vec<[f32; 2]>>,
    /// Ground truth aligned to the keypoints, for simulated or reference episodes (for cloth, the
    /// keypoints as their own reference and no true graph); `None` for a plain video.
    pub truth: Option<TrackTruth>,
}

impl Track {
    /// Frames `T` of the track.
    pub fn num_frames(&self) -> usize {
        self.keypoints.len()
    }

    /// Keypoints `N` per frame (0 for an empty track).
    pub fn num_nodes(&self) -> usize {
        self.keypoints.first().map_or(0, Vec::len)
    }

    /// Whether some keypoint lost its object in one of `frames`.
    pub fn any_lost(&self, frames: std::ops::Range<usize>) -> bool {
        self.lost[frames].iter().flatten().any(|&l| l)
    }

    /// The track with `lost` (`[T][N]`, see [`found_keypoints`]) as its lost frames, cut to
    /// the track's frames.
    pub fn marking_lost(mut self, mut lost: Vec<Vec<bool>>) -> Self {
        lost.truncate(self.num_frames());
        debug_assert_eq!(lost.len(), self.num_frames());
        self.lost = lost;
        self
    }

    /// Frames `range` with each keypoint at the true position of the ball it follows (a
    /// keypoint that follows no ball keeps its own position); `None` without ground truth.
    pub fn truth_at_nodes(&self, range: std::ops::Range<usize>) -> Option<Vec<Vec<[f32; 2]>>> {
        let truth = self.truth.as_ref()?;
        Some(
            range
                .map(|t| {
                    let mut frame = self.keypoints[t].clone();
                    for (b, &node) in truth.ball_to_node.iter().enumerate() {
                        frame[node] = truth.balls[t][b];
                    }
                    frame
                })
                .collect(),
        )
    }

    /// A track without ground truth (a plain video), no actions.
    pub fn from_keypoints(name: String, keypoints: Vec<Vec<[f32; 2]>>) -> Self {
        let actions = keypoints.iter().map(|f| vec![[0.0; 2]; f.len()]).collect();
        let lost = keypoints.iter().map(|f| vec![false; f.len()]).collect();
        Track {
            name,
            keypoints,
            actions,
            lost,
            truth: None,
        }
    }

    /// The ground truth of `episode` as its own track: node `b` is ball `b`.
    pub fn ground_truth(name: String, episode: &Episode) -> Self {
        let balls: Vec<Vec<[f32; 2]>> = episode
            .states
            .iter()
            .map(|f| {
                f.iter()
                    .map(|s| {
                        let p = normalised_truth([s[0], s[1]]);
                        [p[0] as f32, p[1] as f32]
                    })
                    .collect()
            })
            .collect();
        let n = episode.num_balls();
        let mut track = Track::from_keypoints(name, balls.clone());
        track.attach_truth(episode, (0..n).collect(), 0.0);
        track
    }

    /// Detected keypoints of `episode`'s frames, aligned to its balls by the least-error
    /// assignment over the whole episode.
    pub fn detected(
        name: String,
        keypoints: Vec<Vec<[f32; 2]>>,
        episode: &Episode,
    ) -> Result<Self> {
        let frames = keypoints.len().min(episode.num_frames());
        let as64 = |f: &Vec<[f32; 2]>| f.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
        let kp: Vec<Vec<[f64; 2]>> = keypoints[..frames].iter().map(as64).collect();
        let truth: Vec<Vec<[f64; 2]>> = (0..frames)
            .map(|t| {
                episode
                    .positions(t)
                    .into_iter()
                    .map(normalised_truth)
                    .collect()
            })
            .collect();
        let m = match_keypoints(&kp, &truth).ok_or_else(|| {
            Error::invalid(format!(
                "{name}: {} keypoints cannot be matched to {} balls",
                keypoints.first().map_or(0, Vec::len),
                episode.num_balls()
            ))
        })?;
        let mut track = Track::from_keypoints(name, keypoints[..frames].to_vec());
        track.attach_truth(episode, m.ball_to_keypoint, m.mse);
        Ok(track)
    }

    fn attach_truth(&mut self, episode: &Episode, ball_to_node: Vec<usize>, mse: f64) {
        let n = self.num_nodes();
        let frames = self.num_frames();
        let mut node_to_ball = vec![None; n];
        for (b, &k) in ball_to_node.iter().enumerate() {
            node_to_ball[k] = Some(b);
        }
        for t in 0..frames {
            for (k, ball) in node_to_ball.iter().enumerate() {
                if let Some(b) = ball {
                    let a = episode.actions[t][*b];
                    self.actions[t][k] = [a[0] as f32, -a[1] as f32];
                }
            }
        }
        let pairs = relation::pairs(n)
            .map(|(i, j)| match (node_to_ball[i], node_to_ball[j]) {
                (Some(a), Some(b)) => {
                    let r = episode.relation(a, b);
                    Some((r.kind, r.param))
                }
                _ => None,
            })
            .collect();
        let balls = (0..frames)
            .map(|t| {
                episode
                    .positions(t)
                    .into_iter()
                    .map(|p| {
                        let q = normalised_truth(p);
                        [q[0] as f32, q[1] as f32]
                    })
                    .collect()
            })
            .collect();
        self.truth = Some(TrackTruth {
            ball_to_node,
            balls,
            pairs,
            keypoint_mse: mse,
        });
    }

    /// The cloth ground-truth ablation: `k` particles spread over the garment (farthest-point
    /// sampling of the rest shape) as keypoints.
    pub fn cloth_ground_truth(name: String, episode: &ClothEpisode, k: usize) -> Self {
        let picked = farthest_points(&episode.rest, k);
        let keypoints = episode
            .positions
            .iter()
            .map(|f| {
                picked
                    .iter()
                    .map(|&p| ClothEpisode::normalised(f[p]))
                    .collect()
            })
            .collect();
        let mut track = Track::from_keypoints(name, keypoints);
        track.attach_cloth(episode);
        track
    }

    /// Detected keypoints of a cloth episode's frames.
    pub fn cloth_detected(
        name: String,
        mut keypoints: Vec<Vec<[f32; 2]>>,
        episode: &ClothEpisode,
    ) -> Self {
        keypoints.truncate(episode.num_frames());
        let mut track = Track::from_keypoints(name, keypoints);
        track.attach_cloth(episode);
        track
    }

    /// Cloth actions and truth: each frame's drag acts on the keypoint nearest the grip, as
    /// its displacement per frame in the units of the modules' velocity inputs (so that
    /// dividing by `ACTION_SCALE` gives `VELOCITY_SCALE` x normalised displacement). There is
    /// no true graph; the keypoints are their own reference for rollout errors.
    fn attach_cloth(&mut self, episode: &ClothEpisode) {
        use super::features::{ACTION_SCALE, VELOCITY_SCALE};
        let scale = (VELOCITY_SCALE * ACTION_SCALE) as f32 / VIEW_HALF as f32;
        for t in 0..self.num_frames() {
            let a = &episode.actions[t];
            let grip = ClothEpisode::normalised(episode.positions[t][a.particle]);
            let nearest = self.keypoints[t]
                .iter()
                .enumerate()
                .min_by(|(_, p), (_, q)| {
                    let d = |r: &[f32; 2]| (r[0] - grip[0]).powi(2) + (r[1] - grip[1]).powi(2);
                    d(p).total_cmp(&d(q))
                })
                .map(|(k, _)| k);
            if let Some(k) = nearest {
                self.actions[t][k] = [a.delta[0] as f32 * scale, -a.delta[1] as f32 * scale];
            }
        }
        let n = self.num_nodes();
        self.truth = Some(TrackTruth {
            ball_to_node: (0..n).collect(),
            balls: self.keypoints.clone(),
            pairs: vec![None; relation::num_pairs(n)],
            keypoint_mse: 0.0,
        });
    }

    /// Frames `start..start + len` as tensors `[1, len, N, 2]`: keypoints and actions.
    pub fn window(&self, start: usize, len: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        Ok((
            frames_tensor(&self.keypoints[start..start + len], device)?,
            frames_tensor(&self.actions[start..start + len], device)?,
        ))
    }
}

/// Keypoints the cloth ground-truth ablation follows (the reference's cloth model has 10).
pub const CLOTH_KEYPOINTS: usize = 10;

/// `k` indices of `pts` spread out by farthest-point sampling, starting from the point
/// nearest the centroid (deterministic).
fn farthest_points(pts: &[[f64; 2]], k: usize) -> Vec<usize> {
    let n = pts.len();
    if n == 0 {
        return Vec::new();
    }
    let c = pts.iter().fold([0.0, 0.0], |a, p| {
        [a[0] + p[0] / n as f64, a[1] + p[1] / n as f64]
    });
    let d2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let first = (0..n)
        .min_by(|&i, &j| d2(pts[i], c).total_cmp(&d2(pts[j], c)))
        .expect("n > 0");
    let mut picked = vec![first];
    let mut nearest: Vec<f64> = pts.iter().map(|p| d2(*p, pts[first])).collect();
    while picked.len() < k.min(n) {
        let next = (0..n)
            .max_by(|&i, &j| nearest[i].total_cmp(&nearest[j]))
            .expect("n > 0");
        picked.push(next);
        for (i, d) in nearest.iter_mut().enumerate() {
            *d = d.min(d2(pts[i], pts[next]));
        }
    }
    picked
}

/// The ground truth behind a track: a Multi-Body or a Fabric episode.
enum EpisodeTruth {
    Ball(Episode),
    Cloth(ClothEpisode),
}

/// `[T][N]` points as a `[1, T, N, 2]` tensor.
pub fn frames_tensor(frames: &[Vec<[f32; 2]>], device: &Device) -> Result<Tensor> {
    let t = frames.len();
    let n = frames.first().map_or(0, Vec::len);
    let flat: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.iter().flatten().copied())
        .collect();
    Tensor::from_vec(flat, (1, t, n, 2), device).map_err(Error::from)
}

/// Tracks of `entries` (episodes with ground truth) from `source`. Detected keypoints are
/// read from or written to the cache in `cache_dir`; `on_episode` is called once per episode
/// (for progress).
pub fn load_tracks(
    entries: &[EpisodeEntry],
    perception: Option<&LoadedPerception>,
    cache_dir: &Path,
    device: &Device,
    on_episode: &mut dyn FnMut(),
) -> Result<Vec<Track>> {
    load_tracks_selecting(entries, perception, false, cache_dir, device, on_episode)
}

/// The keypoints of a detection that sit on an object: those whose median heatmap spread
/// over the frames is at most [`UNUSED_KEYPOINT_SPREAD`] (in order). A video with fewer
/// objects than the perception has keypoints leaves the others unused.
pub fn used_keypoints(spread: &[Vec<f32>]) -> Vec<usize> {
    spares::used(spread, UNUSED_KEYPOINT_SPREAD)
}

/// Which keypoints of a detection find no object (`!used`, see [`used_keypoints`]), one flag
/// per keypoint, as the recordings and figures draw them faint.
pub fn spare_keypoints(spread: &[Vec<f32>]) -> Vec<bool> {
    let used = used_keypoints(spread);
    (0..spread.first().map_or(0, Vec::len))
        .map(|k| !used.contains(&k))
        .collect()
}

/// Detected keypoints with the frames where a keypoint lost its object (its heatmap spread
/// above [`LOST_KEYPOINT_SPREAD`], and not `recovered[t][k]` by its colour: see
/// [`crate::model::perception::Detections::recovered`]) filled in, and which those are
/// (`lost[t][k]`). A lost
/// keypoint lands somewhere else and jumps back when its ball returns; a jump like that
/// reads as a huge acceleration to the inference module and the dynamics. The filled
/// position is linear in time between the nearest frames where the keypoint was found (held
/// at the first or last of them at the track's ends). A keypoint that is unused (see
/// [`used_keypoints`]) has no object to lose: it keeps its detections and is never marked.
pub fn found_keypoints(
    mut keypoints: Vec<Vec<[f32; 2]>>,
    spread: &[Vec<f32>],
    recovered: &[Vec<bool>],
) -> (Vec<Vec<[f32; 2]>>, Vec<Vec<bool>>) {
    let lost = lost_keypoints(spread, recovered);
    for k in used_keypoints(spread) {
        let found: Vec<usize> = (0..keypoints.len()).filter(|&t| !lost[t][k]).collect();
        for t in (0..keypoints.len()).filter(|&t| lost[t][k]) {
            let after = found.partition_point(|&f| f < t);
            keypoints[t][k] = match (after.checked_sub(1).map(|i| found[i]), found.get(after)) {
                (Some(a), Some(&b)) => {
                    let w = (t - a) as f32 / (b - a) as f32;
                    let (p, q) = (keypoints[a][k], keypoints[b][k]);
                    [p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])]
                }
                (Some(a), None) => keypoints[a][k],
                (None, Some(&b)) => keypoints[b][k],
                // A used keypoint is found in at least half the frames.
                (None, None) => keypoints[t][k],
            };
        }
    }
    (keypoints, lost)
}

/// `lost[t][k]`: whether keypoint `k` lost its object in frame `t` (its heatmap spread above
/// [`LOST_KEYPOINT_SPREAD`]) and was not found again by its colour (`recovered[t][k]`); an
/// unused keypoint ([`used_keypoints`]) is never lost.
pub fn lost_keypoints(spread: &[Vec<f32>], recovered: &[Vec<bool>]) -> Vec<Vec<bool>> {
    let mut lost: Vec<Vec<bool>> = spread.iter().map(|f| vec![false; f.len()]).collect();
    for k in used_keypoints(spread) {
        for ((frame, s), r) in lost.iter_mut().zip(spread).zip(recovered) {
            frame[k] = s[k] > LOST_KEYPOINT_SPREAD && !r[k];
        }
    }
    lost
}

/// The used keypoints ([`used_keypoints`]) less duplicates: of keypoints that follow the same
/// object (mean distance below [`spares::DUPLICATE_KEYPOINT_DISTANCE`]) the one with the
/// sharpest heatmap (least median spread) is kept. In order.
pub fn distinct_keypoints(keypoints: &[Vec<[f32; 2]>], spread: &[Vec<f32>]) -> Vec<usize> {
    spares::distinct(keypoints, spread, UNUSED_KEYPOINT_SPREAD)
}

/// The detections `keypoints[t][k]` and `spread[t][k]` of the keypoints that find an object
/// of their own ([`distinct_keypoints`]), and which keypoints those are: a perception with
/// more keypoints than the video has balls gives a graph of the balls, not of keypoints
/// floating over the background or doubling up on one ball.
pub fn keep_used(keypoints: &[Vec<[f32; 2]>], spread: &[Vec<f32>]) -> KeptKeypoints {
    let ids = distinct_keypoints(keypoints, spread);
    KeptKeypoints {
        keypoints: pick(keypoints, &ids),
        spread: pick(spread, &ids),
        ids,
    }
}

/// What [`keep_used`] keeps of a detection.
#[derive(Debug, Clone, PartialEq)]
pub struct KeptKeypoints {
    /// `[T][N]` positions of the kept keypoints.
    pub keypoints: Vec<Vec<[f32; 2]>>,
    /// `[T][N]` their heatmap spreads.
    pub spread: Vec<Vec<f32>>,
    /// Which of the detection's keypoints they are, in order.
    pub ids: Vec<usize>,
}

/// A detection's keypoints, heatmap spreads and recovered flags, `[T][K]` each.
type Detected = (Vec<Vec<[f32; 2]>>, Vec<Vec<f32>>, Vec<Vec<bool>>);

/// Each frame's entries at `keep`, in order.
pub fn pick<T: Copy>(frames: &[Vec<T>], keep: &[usize]) -> Vec<Vec<T>> {
    frames
        .iter()
        .map(|f| keep.iter().map(|&k| f[k]).collect())
        .collect()
}

/// [`load_tracks`]; with `drop_unused`, detected keypoints that found no object
/// ([`used_keypoints`]) are dropped before they are matched to the balls, so that a video
/// with fewer balls than the perception has keypoints gives a graph of its balls.
pub fn load_tracks_selecting(
    entries: &[EpisodeEntry],
    perception: Option<&LoadedPerception>,
    drop_unused: bool,
    cache_dir: &Path,
    device: &Device,
    on_episode: &mut dyn FnMut(),
) -> Result<Vec<Track>> {
    let episodes: Vec<EpisodeTruth> = entries
        .iter()
        .map(|e| {
            if is_cloth_episode(&e.path) {
                ClothEpisode::read(&e.path).map(EpisodeTruth::Cloth)
            } else {
                Episode::read(&e.path).map(EpisodeTruth::Ball)
            }
        })
        .collect::<Result<_>>()?;
    let names: Vec<String> = entries.iter().map(|e| e.index.to_string()).collect();
    let Some(perception) = perception else {
        on_episode();
        return Ok(names
            .into_iter()
            .zip(&episodes)
            .map(|(n, e)| match e {
                EpisodeTruth::Ball(e) => Track::ground_truth(n, e),
                EpisodeTruth::Cloth(e) => Track::cloth_ground_truth(n, e, CLOTH_KEYPOINTS),
            })
            .collect());
    };
    let mut key = fnv1a(CACHE_FORMAT.as_bytes(), perception.fingerprint);
    for e in entries {
        key = fnv1a(e.path.to_string_lossy().as_bytes(), key);
    }
    let cache = cache_dir.join(format!("keypoints-{key:016x}.safetensors"));
    // Cached detections are found by episode and by the episode's contents, so that an episode
    // rewritten in place (e.g. `vcdn simulate --overwrite`) is detected again.
    let names: Vec<String> = entries
        .iter()
        .zip(names)
        .map(|(e, n)| Ok(format!("{n}-{:016x}", content_fingerprint(e)?)))
        .collect::<Result<_>>()?;
    let mut cached: HashMap<String, Tensor> = if cache.exists() {
        read_safetensors(&cache).map(|(t, _)| t).unwrap_or_default()
    } else {
        HashMap::new()
    };
    let mut fresh = false;
    let mut off_count = 0;
    let mut tracks = Vec::with_capacity(entries.len());
    for ((entry, episode), key) in entries.iter().zip(&episodes).zip(&names) {
        let spread_key = format!("{key}/spread");
        let recovered_key = format!("{key}/recovered");
        let cached_entry = (
            cached.get(key),
            cached.get(&spread_key),
            cached.get(&recovered_key),
        );
        let (kp, spread, recovered): Detected = match cached_entry {
            (Some(t), Some(s), Some(r)) => {
                let bad =
                    |e: candle_core::Error| Error::format(&cache, crate::error::candle_message(&e));
                (
                    t.to_vec3::<f32>()
                        .map_err(bad)?
                        .into_iter()
                        .map(|f| f.into_iter().map(|p| [p[0], p[1]]).collect())
                        .collect(),
                    s.to_vec2::<f32>().map_err(bad)?,
                    r.to_vec2::<u8>()
                        .map_err(bad)?
                        .into_iter()
                        .map(|f| f.into_iter().map(|v| v != 0).collect())
                        .collect(),
                )
            }
            _ => {
                let video = Video::open(&entry.frames)?;
                let d = perception
                    .model
                    .detect(&video.frames, false, device, &mut |_| ())?;
                let t = frames_tensor(&d.keypoints, device)?.squeeze(0)?;
                let s = Tensor::new(d.spread.clone(), device)?;
                let flags: Vec<Vec<u8>> = d
                    .recovered
                    .iter()
                    .map(|f| f.iter().map(|&r| r as u8).collect())
                    .collect();
                let r = Tensor::new(flags, device)?;
                cached.insert(key.clone(), t);
                cached.insert(spread_key.clone(), s);
                cached.insert(recovered_key.clone(), r);
                fresh = true;
                (d.keypoints, d.spread, d.recovered)
            }
        };
        let (kp, spread, recovered) = if drop_unused {
            let mut ids = distinct_keypoints(&kp, &spread);
            // Scored against the truth, a graph has a node per ball. A ball the perception
            // misses leaves fewer keypoints with an object of their own than balls: the
            // sharpest of the others stand in (mostly a second keypoint on another ball), so
            // that the missed ball's pairs count, as errors where the model gets them wrong,
            // instead of the episode dropping out. A keypoint on something that is no ball
            // leaves more: the sharpest as many as there are balls are kept.
            if let EpisodeTruth::Ball(e) = episode {
                let sharpness = |a: &usize, b: &usize| {
                    median_spread(&spread, *a).total_cmp(&median_spread(&spread, *b))
                };
                let balls = e.num_balls();
                if ids.len() != balls {
                    off_count += 1;
                }
                if ids.len() < balls {
                    let mut rest: Vec<usize> = (0..kp.first().map_or(0, Vec::len))
                        .filter(|k| !ids.contains(k))
                        .collect();
                    rest.sort_by(sharpness);
                    ids.extend(rest.into_iter().take(balls - ids.len()));
                } else if ids.len() > balls {
                    ids.sort_by(sharpness);
                    ids.truncate(balls);
                }
                ids.sort_unstable();
            }
            (pick(&kp, &ids), pick(&spread, &ids), pick(&recovered, &ids))
        } else {
            (kp, spread, recovered)
        };
        let (kp, lost) = found_keypoints(kp, &spread, &recovered);
        let name = entry.index.to_string();
        tracks.push(
            match episode {
                EpisodeTruth::Ball(e) => Track::detected(name, kp, e)?,
                EpisodeTruth::Cloth(e) => Track::cloth_detected(name, kp, e),
            }
            .marking_lost(lost),
        );
        on_episode();
    }
    if off_count > 0 {
        eprintln!(
            "{off_count} of {} episodes: the keypoints with an object of their own are not one per ball; the graph takes the sharpest as many as there are balls",
            entries.len()
        );
    }
    if fresh && writable(cache_dir) {
        // Entries of episodes that changed since are dropped with the rewrite.
        let current: std::collections::HashSet<String> = names
            .iter()
            .flat_map(|n| [n.clone(), format!("{n}/spread")])
            .collect();
        cached.retain(|k, _| current.contains(k));
        let meta = HashMap::from([("perception".to_string(), perception.checkpoint.label())]);
        // The cache only saves time: a dataset folder that cannot take it is used without one.
        let _ = std::fs::create_dir_all(cache_dir)
            .map_err(|e| Error::io(cache_dir, e))
            .and_then(|_| write_atomic(&cache, &safetensors_bytes(&cached, meta)?));
    }
    Ok(tracks)
}

/// Bumped when what the cache holds changes meaning.
const CACHE_FORMAT: &str = "keypoints v5";

/// A fingerprint of what detection reads of an episode: its ground-truth file's bytes and its
/// frames (names, sizes and modification times of the frame files or of the video file).
fn content_fingerprint(entry: &EpisodeEntry) -> Result<u64> {
    let bytes = std::fs::read(&entry.path).map_err(|e| Error::io(&entry.path, e))?;
    let mut h = fnv1a(&bytes, crate::model::checkpoint::FNV_OFFSET);
    let files = if entry.frames.is_file() {
        vec![entry.frames.clone()]
    } else {
        crate::data::video::frame_files(&entry.frames)?
    };
    for f in files {
        let meta = std::fs::metadata(&f).map_err(|e| Error::io(&f, e))?;
        let modified = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        h = fnv1a(f.file_name().unwrap_or_default().as_encoded_bytes(), h);
        h = fnv1a(&meta.len().to_le_bytes(), h);
        h = fnv1a(&modified.to_le_bytes(), h);
    }
    Ok(h)
}

/// Whether `dir` (or, when it does not exist yet, the folder it would be made in) may be
/// written: read-only data (the reference's) gets no cache.
fn writable(dir: &Path) -> bool {
    let probe = if dir.exists() {
        dir
    } else {
        dir.parent().unwrap_or(dir)
    };
    std::fs::metadata(probe).is_ok_and(|m| !m.permissions().readonly())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::relation::Relation;

    #[test]
    fn keypoints_whose_heatmaps_spread_wide_most_of_the_time_are_unused() {
        // Keypoint 1 is wide in most frames, keypoint 2 only in a few (a ball passing behind
        // another); 0 and 2 stay.
        let spread: Vec<Vec<f32>> = (0..9)
            .map(|t| {
                vec![
                    0.25,
                    if t < 2 { 0.3 } else { 0.7 },
                    if t < 3 { 0.8 } else { 0.2 },
                ]
            })
            .collect();
        assert_eq!(used_keypoints(&spread), vec![0, 2]);
        assert!(used_keypoints(&[]).is_empty());
    }

    #[test]
    fn of_keypoints_that_double_up_on_one_ball_the_sharpest_is_kept() {
        // Keypoints 1 and 3 follow the same moving ball 0.05 apart, 3 the sharper; 0 and 2
        // follow other balls (2 at 0.15 from keypoint 0: close, but its own); 4 is unused.
        let keypoints: Vec<Vec<[f32; 2]>> = (0..10)
            .map(|t| {
                let x = 0.05 * t as f32;
                vec![
                    [-0.5, 0.0],
                    [x, 0.3],
                    [-0.35, 0.0],
                    [x + 0.05, 0.3],
                    [0.0, 0.0],
                ]
            })
            .collect();
        let spread: Vec<Vec<f32>> = (0..10).map(|_| vec![0.2, 0.3, 0.25, 0.22, 0.8]).collect();
        assert_eq!(distinct_keypoints(&keypoints, &spread), vec![0, 2, 3]);
        let kept = keep_used(&keypoints, &spread);
        assert_eq!(kept.ids, vec![0, 2, 3]);
        assert_eq!(
            kept.keypoints[4],
            vec![[-0.5, 0.0], [-0.35, 0.0], [0.25, 0.3]]
        );
        assert_eq!(kept.spread[0], vec![0.2, 0.25, 0.22]);
    }

    #[test]
    fn lost_keypoints_are_filled_in_between_the_frames_where_they_were_found() {
        // Keypoint 0 found throughout; keypoint 1 lost in frames 2-3 (interior) and 7 (the
        // end); keypoint 2 wide in most frames (unused: never marked, kept as detected).
        let frames = 8;
        let keypoints: Vec<Vec<[f32; 2]>> = (0..frames)
            .map(|t| {
                let t = t as f32;
                vec![[0.1 * t, 0.0], [0.9, 0.9], [-0.2 * t, 0.3]]
            })
            .collect();
        let mut keypoints = keypoints;
        keypoints[1][1] = [0.0, -0.4];
        keypoints[4][1] = [0.6, -0.1];
        keypoints[5][1] = [0.7, 0.0];
        keypoints[0][1] = [-0.3, -0.7];
        let spread: Vec<Vec<f32>> = (0..frames)
            .map(|t| {
                let lost1 = matches!(t, 2 | 3 | 7);
                vec![
                    0.25,
                    if lost1 { 0.9 } else { 0.3 },
                    if t == 0 { 0.3 } else { 0.8 },
                ]
            })
            .collect();
        let none = vec![vec![false; 3]; frames];
        let (filled, lost) = found_keypoints(keypoints.clone(), &spread, &none);
        let marked: Vec<usize> = (0..frames).filter(|&t| lost[t][1]).collect();
        assert_eq!(marked, vec![2, 3, 7]);
        assert!(lost.iter().all(|f| !f[0] && !f[2]));
        // Frames 2 and 3 lie a third and two thirds of the way from frame 1 to frame 4.
        let close =
            |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6;
        assert!(close(filled[2][1], [0.2, -0.3]), "{:?}", filled[2][1]);
        assert!(close(filled[3][1], [0.4, -0.2]), "{:?}", filled[3][1]);
        // Past the last frame found: held there.
        assert_eq!(filled[7][1], keypoints[6][1]);
        for t in 0..frames {
            assert_eq!(filled[t][0], keypoints[t][0]);
            assert_eq!(filled[t][2], keypoints[t][2]);
        }
        // Found at the start only after a lost stretch: held at the first frame found.
        let spread_start: Vec<Vec<f32>> = (0..frames)
            .map(|t| vec![if t < 2 { 0.9 } else { 0.3 }; 3])
            .collect();
        let (filled, lost) = found_keypoints(keypoints.clone(), &spread_start, &none);
        assert!(lost[0][0] && lost[1][0] && !lost[2][0]);
        assert_eq!(filled[0][0], keypoints[2][0]);
        // Found again by its colour (recovered): seen, not lost, kept where it was found.
        let mut recovered = none.clone();
        recovered[2][1] = true;
        let (filled, lost) = found_keypoints(keypoints.clone(), &spread, &recovered);
        assert!(!lost[2][1] && lost[3][1]);
        assert_eq!(filled[2][1], keypoints[2][1]);
        assert!(close(filled[3][1], [0.75, 0.4]), "{:?}", filled[3][1]);
        // Nothing lost: the detections as they are.
        let steady = vec![vec![0.25f32; 3]; frames];
        assert_eq!(
            found_keypoints(keypoints.clone(), &steady, &none).0,
            keypoints
        );
    }

    /// Three balls drifting apart, 12 frames, no relations (built by hand: the model layer
    /// never imports the simulator).
    fn drifting_episode() -> Episode {
        let states = (0..12)
            .map(|t| {
                (0..3)
                    .map(|b| {
                        let (x, y) = (-40.0 + 30.0 * b as f64, 10.0 * b as f64 - 0.5 * t as f64);
                        [x + t as f64, y, 50.0, -25.0]
                    })
                    .collect()
            })
            .collect();
        Episode {
            source: "test".into(),
            dt_secs: 0.02,
            radius: 6.0,
            states,
            actions: vec![vec![[0.0; 2]; 3]; 12],
            relations: relation::pairs(3)
                .map(|(i, j)| Relation {
                    i,
                    j,
                    kind: RelationKind::None,
                    param: 0.0,
                })
                .collect(),
        }
    }

    /// Detected keypoints in another order than the balls, and off by a few hundredths: the
    /// truth at each node is the position of the ball that node follows.
    #[test]
    fn truth_at_nodes_follows_the_matching() {
        let episode = drifting_episode();
        let truth = Track::ground_truth("t".into(), &episode);
        let order = [2usize, 0, 1];
        let detected: Vec<Vec<[f32; 2]>> = truth
            .keypoints
            .iter()
            .map(|f| {
                order
                    .iter()
                    .map(|&b| [f[b][0] + 0.02, f[b][1] - 0.01])
                    .collect()
            })
            .collect();
        let track = Track::detected("d".into(), detected, &episode).unwrap();
        let at_nodes = track.truth_at_nodes(3..7).unwrap();
        assert_eq!(at_nodes.len(), 4);
        for (k, frame) in at_nodes.iter().enumerate() {
            for (node, &ball) in order.iter().enumerate() {
                assert_eq!(frame[node], truth.keypoints[3 + k][ball]);
            }
        }
        assert!(Track::from_keypoints("v".into(), track.keypoints.clone())
            .truth_at_nodes(0..2)
            .is_none());
    }
}
