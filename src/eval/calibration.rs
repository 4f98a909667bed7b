//! Whether the edge probabilities mean what they say: the reliability of the chosen
//! relation's probability (ten equal-width bins of confidence, each with its accuracy), the
//! expected calibration error over them, and the multi-class Brier score.

use serde::Serialize;

use crate::data::relation::RelationKind;
use crate::model::refine::{Evidence, RefineConfig};

/// One pair's belief and its truth.
#[derive(Debug, Clone)]
pub struct Judged {
    /// Probability of each relation kind (learned types summed by name).
    pub probabilities: Vec<(RelationKind, f64)>,
    /// The relation chosen.
    pub chosen: RelationKind,
    /// The true relation.
    pub truth: RelationKind,
}

impl Judged {
    /// A pair from the probabilities of the learned types and their names.
    pub fn new(
        probs: &[f32],
        names: &[RelationKind],
        chosen: RelationKind,
        truth: RelationKind,
    ) -> Self {
        let probabilities = RelationKind::ALL
            .iter()
            .map(|&kind| {
                let q = names
                    .iter()
                    .zip(probs)
                    .filter(|(n, _)| **n == kind)
                    .map(|(_, q)| *q as f64)
                    .sum();
                (kind, q)
            })
            .collect();
        Judged {
            probabilities,
            chosen,
            truth,
        }
    }

    /// The probability of the chosen relation.
    pub fn confidence(&self) -> f64 {
        self.probabilities
            .iter()
            .find(|(k, _)| *k == self.chosen)
            .map_or(0.0, |(_, q)| *q)
    }

    /// Whether the chosen relation is the true one.
    pub fn correct(&self) -> bool {
        self.chosen == self.truth
    }
}

/// One bin of the reliability table.
#[derive(Debug, Clone, Serialize)]
pub struct Bin {
    /// Confidences in `lower..upper` (the last bin includes 1).
    pub lower: f64,
    /// See `lower`.
    pub upper: f64,
    /// Pairs in the bin.
    pub count: usize,
    /// Their mean confidence (0 when empty).
    pub confidence: f64,
    /// The fraction of them chosen right (0 when empty).
    pub accuracy: f64,
}

/// Calibration of a set of judged pairs.
#[derive(Debug, Clone, Serialize)]
pub struct Reliability {
    /// Pairs judged.
    pub pairs: usize,
    /// Fraction chosen right.
    pub accuracy: f64,
    /// Mean confidence.
    pub mean_confidence: f64,
    /// Expected calibration error: over the ten bins, `|accuracy - confidence|` weighted by
    /// the bin's share of the pairs.
    pub ece: f64,
    /// Multi-class Brier score: the mean over pairs of the squared distance between the
    /// probabilities of the relation kinds and the truth's one-hot vector (0 to 2).
    pub brier: f64,
    /// The ten bins.
    pub bins: Vec<Bin>,
}

/// The reliability of `pairs` (empty: zeros).
pub fn reliability(pairs: &[Judged]) -> Reliability {
    const BINS: usize = 10;
    let mut bins: Vec<Bin> = (0..BINS)
        .map(|b| Bin {
            lower: b as f64 / BINS as f64,
            upper: (b + 1) as f64 / BINS as f64,
            count: 0,
            confidence: 0.0,
            accuracy: 0.0,
        })
        .collect();
    let mut brier = 0.0;
    for p in pairs {
        let c = p.confidence();
        let b = ((c * BINS as f64) as usize).min(BINS - 1);
        bins[b].count += 1;
        bins[b].confidence += c;
        bins[b].accuracy += p.correct() as u8 as f64;
        brier += p
            .probabilities
            .iter()
            .map(|(k, q)| (q - (*k == p.truth) as u8 as f64).powi(2))
            .sum::<f64>();
    }
    let n = pairs.len().max(1) as f64;
    let mut ece = 0.0;
    for b in &mut bins {
        if b.count > 0 {
            b.confidence /= b.count as f64;
            b.accuracy /= b.count as f64;
            ece += b.count as f64 / n * (b.accuracy - b.confidence).abs();
        }
    }
    Reliability {
        pairs: pairs.len(),
        accuracy: pairs.iter().filter(|p| p.correct()).count() as f64 / n,
        mean_confidence: pairs.iter().map(Judged::confidence).sum::<f64>() / n,
        ece,
        brier: brier / n,
        bins,
    }
}

/// The reliability table as markdown.
pub fn markdown(r: &Reliability) -> String {
    let mut s = format!(
        "{} pairs: accuracy {:.1}%, mean confidence {:.1}%, expected calibration error {:.3}, Brier score {:.3}\n\n| confidence | pairs | mean confidence | accuracy |\n|---|---|---|---|\n",
        r.pairs,
        100.0 * r.accuracy,
        100.0 * r.mean_confidence,
        r.ece,
        r.brier
    );
    for b in r.bins.iter().filter(|b| b.count > 0) {
        s.push_str(&format!(
            "| {:.1}-{:.1} | {} | {:.1}% | {:.1}% |\n",
            b.lower,
            b.upper,
            b.count,
            100.0 * b.confidence,
            100.0 * b.accuracy
        ));
    }
    s
}

/// One pair's refinement scores with its truth: what a temperature is fitted on.
#[derive(Debug, Clone)]
pub struct Scored {
    /// The score of each learned type (nats, lower is better).
    pub scores: Vec<f64>,
    /// Windows the scores sum over.
    pub windows: usize,
    /// The true relation.
    pub truth: RelationKind,
}

impl Scored {
    /// The pairs of a refined graph on two balls (`truth[p]`), with their scores.
    pub fn from_evidence(evidence: &Evidence, truth: &[Option<RelationKind>]) -> Vec<Scored> {
        evidence
            .scores
            .iter()
            .zip(truth)
            .filter_map(|(scores, t)| {
                t.map(|truth| Scored {
                    scores: scores.clone(),
                    windows: evidence.windows,
                    truth,
                })
            })
            .collect()
    }

    /// The pair judged at the temperature of `config`, its types named by `names`.
    pub fn judged(&self, config: &RefineConfig, names: &[RelationKind]) -> Judged {
        let evidence = Evidence {
            scores: vec![self.scores.clone()],
            windows: self.windows,
        };
        let probs = evidence.probabilities(config).remove(0);
        let best = config.choose(&self.scores, self.windows);
        Judged::new(&probs, names, names[best], self.truth)
    }

    /// The probability `config` gives the true relation (its learned types summed), computed
    /// without allocating: the fit evaluates it millions of times.
    fn truth_probability(&self, config: &RefineConfig, names: &[RelationKind]) -> f64 {
        let t = config.temperature_at(self.windows);
        let best = self.scores.iter().copied().fold(f64::INFINITY, f64::min);
        let logit =
            |k: usize| (best - self.scores[k]) / t + config.bias.get(k).copied().unwrap_or(0.0);
        let top = (0..self.scores.len())
            .map(logit)
            .fold(f64::NEG_INFINITY, f64::max);
        let (mut z, mut truth) = (0.0, 0.0);
        for (k, name) in names.iter().enumerate().take(self.scores.len()) {
            let e = (logit(k) - top).exp();
            z += e;
            if *name == self.truth {
                truth += e;
            }
        }
        let hits = names.iter().filter(|n| **n == self.truth).count();
        (1.0 - config.floor) * truth / z + config.floor * hits as f64 / self.scores.len() as f64
    }
}

/// Mean negative log-likelihood of the true relations of `pairs` at the temperature of
/// `config` (probabilities floored at 1e-12).
pub fn mean_nll(pairs: &[Scored], config: &RefineConfig, names: &[RelationKind]) -> f64 {
    let n = pairs.len().max(1) as f64;
    pairs
        .iter()
        .map(|p| -p.truth_probability(config, names).max(1e-12).ln())
        .sum::<f64>()
        / n
}

/// The minimum of `f` over `[a, b]` by 40 steps of golden-section search.
fn golden(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> f64 {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..40 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = f(d);
        }
    }
    (a + b) / 2.0
}

/// The posterior (see [`RefineConfig::temperature`]) that minimises the mean negative
/// log-likelihood of the true relations of `pairs`: for each exponent of 0, 0.25, ..., 1 and
/// floor of 0, 0.02, ..., 0.3, the log-temperature in [-3, 12] and, with `fit_bias`, the
/// offsets of every type but the first in [-5, 5] (the first stays 0: only differences
/// matter), by three rounds of coordinate descent. Without `fit_bias` the offsets of `base`
/// are kept.
pub fn fit_posterior(
    pairs: &[Scored],
    base: &RefineConfig,
    names: &[RelationKind],
    fit_bias: bool,
) -> RefineConfig {
    let types = pairs.first().map_or(names.len(), |p| p.scores.len());
    let nll = |c: &RefineConfig| mean_nll(pairs, c, names);
    let mut best = (f64::INFINITY, base.clone());
    let floors: Vec<f64> = (0..=15).map(|i| 0.02 * i as f64).collect();
    for (exponent, floor) in [0.0, 0.25, 0.5, 0.75, 1.0]
        .into_iter()
        .flat_map(|x| floors.iter().map(move |&f| (x, f)))
    {
        let mut c = RefineConfig {
            temperature_exponent: exponent,
            floor,
            bias: if fit_bias {
                vec![0.0; types]
            } else {
                base.bias.clone()
            },
            ..base.clone()
        };
        let rounds = if fit_bias { 3 } else { 1 };
        for _ in 0..rounds {
            let log_t = golden(
                |l| {
                    nll(&RefineConfig {
                        temperature: l.exp(),
                        ..c.clone()
                    })
                },
                -3.0,
                12.0,
            );
            c.temperature = log_t.exp();
            if fit_bias {
                for k in 1..types {
                    let b = golden(
                        |b| {
                            let mut trial = c.clone();
                            trial.bias[k] = b;
                            nll(&trial)
                        },
                        -5.0,
                        5.0,
                    );
                    c.bias[k] = b;
                }
            }
        }
        let here = nll(&c);
        if here < best.0 {
            best = (here, c);
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use RelationKind::{None as N, Rod as R, Spring as S};

    fn judged(p: [f64; 3], chosen: RelationKind, truth: RelationKind) -> Judged {
        Judged {
            probabilities: vec![(N, p[0]), (S, p[1]), (R, p[2])],
            chosen,
            truth,
        }
    }

    #[test]
    fn certain_and_wrong_is_the_worst_and_honest_doubt_is_calibrated() {
        // Sure of every pair, one in four wrong: ECE 0.25, Brier 2 * 0.25.
        let sure: Vec<Judged> = (0..8)
            .map(|i| judged([0.0, 1.0, 0.0], S, if i % 4 == 0 { N } else { S }))
            .collect();
        let r = reliability(&sure);
        assert!((r.ece - 0.25).abs() < 1e-12 && (r.brier - 0.5).abs() < 1e-12);
        assert_eq!(r.bins[9].count, 8);
        assert!((r.accuracy - 0.75).abs() < 1e-12);
        // 75% sure and right three times in four: calibrated.
        let honest: Vec<Judged> = (0..8)
            .map(|i| judged([0.25, 0.75, 0.0], S, if i % 4 == 0 { N } else { S }))
            .collect();
        let r = reliability(&honest);
        assert!(r.ece < 1e-12, "{r:?}");
        assert_eq!(r.bins[7].count, 8);
        // Brier: right (0.25^2 + 0.25^2), wrong (0.75^2 + 0.75^2).
        let want = (6.0 * 0.125 + 2.0 * 1.125) / 8.0;
        assert!((r.brier - want).abs() < 1e-12);
    }

    #[test]
    fn the_fitted_temperature_recovers_the_one_the_pairs_were_drawn_at() {
        use rand::{Rng, SeedableRng};
        // Pairs whose truth is drawn from softmax(-scores / 40): the fit should find about 40
        // (at exponent 0, as every pair has the same window count).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let names = [N, S, R];
        let pairs: Vec<Scored> = (0..4000)
            .map(|_| {
                let scores: Vec<f64> = (0..3).map(|_| rng.random_range(0.0..200.0)).collect();
                let w: Vec<f64> = scores.iter().map(|s| (-s / 40.0).exp()).collect();
                let u = rng.random_range(0.0..w.iter().sum::<f64>());
                let k = if u < w[0] {
                    0
                } else if u < w[0] + w[1] {
                    1
                } else {
                    2
                };
                Scored {
                    scores,
                    windows: 1,
                    truth: names[k],
                }
            })
            .collect();
        let fit = fit_posterior(&pairs, &RefineConfig::default(), &names, false);
        assert!((fit.temperature / 40.0 - 1.0).abs() < 0.15, "{fit:?}");
        let before = mean_nll(&pairs, &RefineConfig::default(), &names);
        assert!(mean_nll(&pairs, &fit, &names) < before);
        let r = reliability(
            &pairs
                .iter()
                .map(|p| p.judged(&fit, &names))
                .collect::<Vec<_>>(),
        );
        assert!(r.ece < 0.03, "{r:?}");
    }

    #[test]
    fn the_fitted_offsets_recover_a_lean_towards_one_type() {
        use rand::{Rng, SeedableRng};
        // Truth drawn from softmax(-scores / 30 + [0, -1, 0.8]): the likelihood alone would
        // favour the second type too often and the third too rarely.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let names = [N, S, R];
        let lean = [0.0, -1.0, 0.8];
        let pairs: Vec<Scored> = (0..6000)
            .map(|_| {
                let scores: Vec<f64> = (0..3).map(|_| rng.random_range(0.0..120.0)).collect();
                let w: Vec<f64> = scores
                    .iter()
                    .zip(lean)
                    .map(|(s, b)| (-s / 30.0 + b).exp())
                    .collect();
                let mut u = rng.random_range(0.0..w.iter().sum::<f64>());
                let mut k = 0;
                while u >= w[k] && k < 2 {
                    u -= w[k];
                    k += 1;
                }
                Scored {
                    scores,
                    windows: 1,
                    truth: names[k],
                }
            })
            .collect();
        let plain = fit_posterior(&pairs, &RefineConfig::default(), &names, false);
        let fit = fit_posterior(&pairs, &RefineConfig::default(), &names, true);
        assert!(plain.bias.is_empty(), "{plain:?}");
        assert_eq!(fit.bias[0], 0.0);
        assert!((fit.bias[1] + 1.0).abs() < 0.2, "{fit:?}");
        assert!((fit.bias[2] - 0.8).abs() < 0.2, "{fit:?}");
        assert!((fit.temperature / 30.0 - 1.0).abs() < 0.15, "{fit:?}");
        assert!(mean_nll(&pairs, &fit, &names) < mean_nll(&pairs, &plain, &names));
        // The offsets move the choice: more pairs chosen right than by the scores alone.
        let right = |c: &RefineConfig| {
            pairs
                .iter()
                .filter(|p| p.judged(c, &names).correct())
                .count()
        };
        assert!(
            right(&fit) > right(&plain),
            "{} {}",
            right(&fit),
            right(&plain)
        );
    }

    #[test]
    fn learned_types_are_summed_by_name() {
        let j = Judged::new(&[0.5, 0.2, 0.3], &[N, S, S], S, S);
        assert!((j.confidence() - 0.5).abs() < 1e-6);
        assert!(j.correct());
    }
}
