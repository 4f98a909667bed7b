//! Statistics shared by training and evaluation: naming learned edge types by the best label
//! permutation, |Pearson correlation|, quartiles, and the linear calibration of the learned
//! edge parameter to world units. Imports only `data`, so every layer may use it.

use crate::data::relation::RelationKind;

/// All permutations of `0..k`.
pub fn permutations(k: usize) -> Vec<Vec<usize>> {
    if k == 0 {
        return vec![Vec::new()];
    }
    let mut out = Vec::new();
    for p in permutations(k - 1) {
        for pos in 0..=p.len() {
            let mut q = p.clone();
            q.insert(pos, k - 1);
            out.push(q);
        }
    }
    out
}

/// The naming of learned types (`names[k]` for learned type `k`) that agrees most often with
/// the truth over `(learned type, true kind)` pairs, and that agreement (fraction).
/// With more learned types than kinds, the extra types take no name that matches.
pub fn best_names(samples: &[(usize, RelationKind)], k: usize) -> (Vec<RelationKind>, f64) {
    let kinds = RelationKind::ALL;
    let mut best = (Vec::new(), -1.0);
    for perm in permutations(k) {
        // Learned type `t` gets kind `perm[t]` (types beyond the three kinds repeat "none").
        let names: Vec<RelationKind> = perm
            .iter()
            .map(|&p| kinds[p.min(kinds.len() - 1)])
            .collect();
        let hits = samples
            .iter()
            .filter(|(t, kind)| names[*t] == *kind)
            .count();
        let acc = hits as f64 / samples.len().max(1) as f64;
        if acc > best.1 {
            best = (names, acc);
        }
    }
    best
}

/// |Pearson correlation| of two series (NaN with fewer than 3 points or no variance).
pub fn abs_pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    if n < 3 {
        return f64::NAN;
    }
    let mx = x[..n].iter().sum::<f64>() / n as f64;
    let my = y[..n].iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (dx, dy) = (x[i] - mx, y[i] - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    if sxx <= 0.0 || syy <= 0.0 {
        return f64::NAN;
    }
    (sxy / (sxx * syy).sqrt()).abs()
}

/// A linear map from the model's edge parameter to the true one (world units) for one
/// relation kind, fitted by least squares on training pairs of that kind.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ParamCalibration {
    /// The relation kind the map is for.
    pub kind: RelationKind,
    /// World units per unit of the model's parameter.
    pub slope: f64,
    /// The world-unit value of a model parameter of 0.
    pub intercept: f64,
    /// Training pairs of that kind the fit used.
    pub pairs: usize,
    /// |Pearson correlation| of the model's parameter and the true one over those pairs.
    pub abs_pearson: f64,
}

impl ParamCalibration {
    /// Least-squares fit of `truth = slope * param + intercept` (None with fewer than 3
    /// points or a constant parameter).
    pub fn fit(kind: RelationKind, param: &[f64], truth: &[f64]) -> Option<Self> {
        let n = param.len().min(truth.len());
        if n < 3 {
            return None;
        }
        let mx = param[..n].iter().sum::<f64>() / n as f64;
        let my = truth[..n].iter().sum::<f64>() / n as f64;
        let sxx: f64 = param[..n].iter().map(|x| (x - mx).powi(2)).sum();
        let sxy: f64 = (0..n).map(|i| (param[i] - mx) * (truth[i] - my)).sum();
        if sxx <= 1e-12 {
            return None;
        }
        let slope = sxy / sxx;
        Some(ParamCalibration {
            kind,
            slope,
            intercept: my - slope * mx,
            pairs: n,
            abs_pearson: abs_pearson(&param[..n], &truth[..n]),
        })
    }

    /// The world-unit value of a model parameter.
    pub fn to_world(&self, param: f64) -> f64 {
        self.slope * param + self.intercept
    }

    /// The model parameter of a world-unit value (e.g. a rest length to set in an edit).
    pub fn to_model(&self, world: f64) -> f64 {
        (world - self.intercept) / self.slope
    }
}

/// Median and quartiles (linear interpolation) of `v`.
pub fn quartiles(v: &[f64]) -> [f64; 3] {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return [f64::NAN; 3];
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| {
        let pos = f * (s.len() - 1) as f64;
        let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
        s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
    };
    [q(0.25), q(0.5), q(0.75)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_truth() {
        use RelationKind::*;
        let samples = vec![
            (2, None),
            (2, None),
            (0, Rod),
            (1, Spring),
            (0, Rod),
            (1, None),
        ];
        let (names, acc) = best_names(&samples, 3);
        assert_eq!(names, vec![Rod, Spring, None]);
        assert!((acc - 5.0 / 6.0).abs() < 1e-12);
        assert_eq!(permutations(3).len(), 6);
    }

    #[test]
    fn pearson_and_quartiles() {
        let x = [1.0, 2.0, 3.0, 4.0];
        assert!((abs_pearson(&x, &[8.0, 6.0, 4.0, 2.0]) - 1.0).abs() < 1e-12);
        assert!(abs_pearson(&x[..2], &x[..2]).is_nan());
        assert_eq!(quartiles(&[1.0, 2.0, 3.0, 4.0, 5.0]), [2.0, 3.0, 4.0]);
        let c = ParamCalibration::fit(RelationKind::Spring, &x, &[3.0, 5.0, 7.0, 9.0]).unwrap();
        assert!((c.slope - 2.0).abs() < 1e-12 && (c.intercept - 1.0).abs() < 1e-12);
        assert!((c.to_model(c.to_world(0.3)) - 0.3).abs() < 1e-12);
        assert!(ParamCalibration::fit(RelationKind::Rod, &[1.0; 4], &x).is_none());
    }
}
