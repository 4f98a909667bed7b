//! Relations between pairs of balls: the causal graph that V-CDN discovers.
//!
//! Pairs are unordered and listed in the reference's order: `(1,0), (2,0), (2,1), (3,0), ...`,
//! i.e. for `i` in `1..n`, for `j` in `0..i`. Index `k` of a pair `(i, j)` with `i > j` is
//! `i (i - 1) / 2 + j`.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// What connects two balls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RelationKind {
    /// No relation: the balls move independently of each other.
    None,
    /// A spring of stiffness `k` with a rest length (the parameter).
    Spring,
    /// A rod that keeps the distance within `param +- slack` (the parameter is its length).
    Rod,
}

impl RelationKind {
    /// All kinds, in the reference's numbering (0 none, 1 spring, 2 rod).
    pub const ALL: [RelationKind; 3] =
        [RelationKind::None, RelationKind::Spring, RelationKind::Rod];

    /// The reference's integer code.
    pub fn code(self) -> u8 {
        match self {
            RelationKind::None => 0,
            RelationKind::Spring => 1,
            RelationKind::Rod => 2,
        }
    }

    /// The kind for a reference integer code.
    pub fn from_code(code: i64) -> Option<Self> {
        match code {
            0 => Some(RelationKind::None),
            1 => Some(RelationKind::Spring),
            2 => Some(RelationKind::Rod),
            _ => None,
        }
    }

    /// Lower-case name, as used on the command line and in labels.
    pub fn name(self) -> &'static str {
        match self {
            RelationKind::None => "none",
            RelationKind::Spring => "spring",
            RelationKind::Rod => "rod",
        }
    }

    /// Parses a lower-case name.
    pub fn from_name(name: &str) -> Result<Self> {
        RelationKind::ALL
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown relation '{name}' (expected one of: none, spring, rod)"
                ))
            })
    }
}

impl std::fmt::Display for RelationKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The longest length (world units) a spring's rest length, a rod or an edit may have: twice
/// the span of the frame (160).
pub const MAX_LENGTH: f64 = 320.0;

/// One unordered pair `(i, j)`, `i > j`, and what connects it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Relation {
    /// The larger ball index of the pair.
    pub i: usize,
    /// The smaller ball index of the pair (`j < i`).
    pub j: usize,
    /// Serialised as the reference's integer code under the key `type`.
    #[serde(rename = "type", with = "kind_code")]
    pub kind: RelationKind,
    /// Rest length for springs, length for rods, 0 for none (world units).
    pub param: f64,
}

mod kind_code {
    use super::RelationKind;
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes a kind as the reference's integer code (0 none, 1 spring, 2 rod).
    pub fn serialize<S: Serializer>(kind: &RelationKind, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u8(kind.code())
    }

    /// Reads the integer code, which the reference writes as a float in HDF5 and as an integer in
    /// JSON; a fraction or an unknown code is an error.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<RelationKind, D::Error> {
        // The reference writes the code as a float in HDF5 and as an integer in JSON.
        let value = f64::deserialize(d)?;
        if value.fract() != 0.0 {
            return Err(serde::de::Error::custom(format!(
                "relation type {value} is not an integer"
            )));
        }
        RelationKind::from_code(value as i64).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "unknown relation type {value} (expected 0, 1 or 2)"
            ))
        })
    }
}

/// Number of unordered pairs among `num_balls` balls.
pub fn num_pairs(num_balls: usize) -> usize {
    num_balls * num_balls.saturating_sub(1) / 2
}

/// The unordered pairs `(i, j)`, `i > j`, in the reference's order.
pub fn pairs(num_balls: usize) -> impl Iterator<Item = (usize, usize)> {
    (1..num_balls).flat_map(|i| (0..i).map(move |j| (i, j)))
}

/// Index of the unordered pair `{a, b}` in [`pairs`] order; `a != b`.
pub fn pair_index(a: usize, b: usize) -> usize {
    let (i, j) = if a > b { (a, b) } else { (b, a) };
    i * (i - 1) / 2 + j
}

/// Checks that `relations` lists every pair of `num_balls` balls exactly once, in order.
pub fn validate(relations: &[Relation], num_balls: usize) -> Result<()> {
    if relations.len() != num_pairs(num_balls) {
        return Err(Error::invalid(format!(
            "{} relations given, {num_balls} balls need {}",
            relations.len(),
            num_pairs(num_balls)
        )));
    }
    for (rel, (i, j)) in relations.iter().zip(pairs(num_balls)) {
        if (rel.i, rel.j) != (i, j) {
            return Err(Error::invalid(format!(
                "relation ({}, {}) found where pair ({i}, {j}) was expected",
                rel.i, rel.j
            )));
        }
        if !(rel.param.is_finite() && (0.0..=1e4).contains(&rel.param)) {
            return Err(Error::invalid(format!(
                "relation ({i}, {j}) has a parameter of {} (a length in [0, 10000] is expected)",
                rel.param
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_order_matches_the_reference() {
        let p: Vec<_> = pairs(4).collect();
        assert_eq!(p, vec![(1, 0), (2, 0), (2, 1), (3, 0), (3, 1), (3, 2)]);
        for (k, (i, j)) in pairs(7).enumerate() {
            assert_eq!(pair_index(i, j), k);
            assert_eq!(pair_index(j, i), k);
        }
        assert_eq!(num_pairs(5), 10);
    }

    #[test]
    fn kinds_round_trip_through_names_and_codes() {
        for kind in RelationKind::ALL {
            assert_eq!(RelationKind::from_name(kind.name()).unwrap(), kind);
            assert_eq!(RelationKind::from_code(kind.code() as i64), Some(kind));
        }
        assert!(RelationKind::from_name("hinge").is_err());
        assert_eq!(RelationKind::from_code(3), None);
    }
}
