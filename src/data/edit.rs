//! Edits of a relation graph, for counterfactuals: `I-J=RELATION[:KEY=VALUE]`.
//!
//! - `1-3=spring:rest=60`: keypoints 1 and 3 joined by a spring of rest length 60 (world
//!   units); without `rest`, the inferred parameter is kept (or, on a pair inferred as
//!   something else, the current distance is used).
//! - `0-1=rod:length=40`: a rod of length 40; without `length`, as above.
//! - `0-2=none`: the pair is disconnected.
//!
//! Pairs are unordered (`3-1` is `1-3`); a self-pair, a pair beyond the graph, an unknown
//! relation, a parameter a relation does not take, or a malformed number is an error naming
//! the problem.

use crate::data::relation::{RelationKind, MAX_LENGTH};
use crate::error::{Error, Result};

/// One edit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edit {
    /// The pair, `i > j`.
    pub i: usize,
    /// The pair's smaller keypoint index.
    pub j: usize,
    /// The relation the pair gets.
    pub kind: RelationKind,
    /// Rest length (spring) or length (rod) in world units, when given.
    pub param: Option<f64>,
}

impl Edit {
    /// Parses `I-J=RELATION[:KEY=VALUE]` for a graph of `nodes` keypoints.
    pub fn parse(spec: &str, nodes: usize) -> Result<Self> {
        let bad = |why: String| Error::invalid(format!("malformed edit '{spec}': {why}"));
        let (pair, rest) = spec
            .split_once('=')
            .ok_or_else(|| bad("expected I-J=RELATION, e.g. 1-3=spring:rest=60".into()))?;
        let (a, b) = pair
            .split_once('-')
            .ok_or_else(|| bad(format!("'{pair}' is not a pair I-J")))?;
        let index = |s: &str| -> Result<usize> {
            s.trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("'{s}' is not a keypoint number")))
        };
        let (a, b) = (index(a)?, index(b)?);
        if a == b {
            return Err(bad(format!(
                "{a}-{b} is a self-pair; a relation joins two keypoints"
            )));
        }
        if a >= nodes || b >= nodes {
            return Err(bad(format!(
                "pair {a}-{b} is out of range: the graph has keypoints 0..{}",
                nodes.saturating_sub(1)
            )));
        }
        let (kind, param) = match rest.split_once(':') {
            Some((k, p)) => (k, Some(p)),
            None => (rest, None),
        };
        let kind = RelationKind::from_name(kind.trim()).map_err(|_| {
            bad(format!(
                "unknown relation '{kind}' (expected none, spring or rod)"
            ))
        })?;
        let param = match param {
            None => None,
            Some(p) => {
                let (key, value) = p
                    .split_once('=')
                    .ok_or_else(|| bad(format!("'{p}' is not KEY=VALUE")))?;
                let expected = match kind {
                    RelationKind::Spring => "rest",
                    RelationKind::Rod => "length",
                    RelationKind::None => {
                        return Err(bad("'none' takes no parameter".into()));
                    }
                };
                if key.trim() != expected {
                    return Err(bad(format!(
                        "a {kind} takes '{expected}=VALUE', not '{key}'"
                    )));
                }
                let v: f64 = value
                    .trim()
                    .parse()
                    .map_err(|_| bad(format!("'{value}' is not a number")))?;
                if !(v.is_finite() && v > 0.0 && v <= MAX_LENGTH) {
                    return Err(bad(format!(
                        "{expected} must be a length in (0, {MAX_LENGTH}] world units (the frame spans 160), got {v}"
                    )));
                }
                Some(v)
            }
        };
        Ok(Edit {
            i: a.max(b),
            j: a.min(b),
            kind,
            param,
        })
    }
}

impl std::fmt::Display for Edit {
    /// The edit in the grammar [`Edit::parse`] reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}-{}={}", self.i, self.j, self.kind)?;
        match (self.kind, self.param) {
            (RelationKind::Spring, Some(v)) => write!(f, ":rest={v}"),
            (RelationKind::Rod, Some(v)) => write!(f, ":length={v}"),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_forms() {
        let e = Edit::parse("1-3=spring:rest=60", 5).unwrap();
        assert_eq!(
            (e.i, e.j, e.kind, e.param),
            (3, 1, RelationKind::Spring, Some(60.0))
        );
        let e = Edit::parse("0-2=none", 5).unwrap();
        assert_eq!(
            (e.i, e.j, e.kind, e.param),
            (2, 0, RelationKind::None, None)
        );
        let e = Edit::parse("4-0=rod:length=42.5", 5).unwrap();
        assert_eq!(
            (e.i, e.j, e.kind, e.param),
            (4, 0, RelationKind::Rod, Some(42.5))
        );
        assert_eq!(Edit::parse("2-1=rod", 3).unwrap().param, None);
    }

    #[test]
    fn prints_what_it_parses() {
        for spec in [
            "3-1=spring:rest=60",
            "1-0=rod:length=40.5",
            "2-0=none",
            "2-1=rod",
        ] {
            assert_eq!(Edit::parse(spec, 4).unwrap().to_string(), spec);
        }
    }

    #[test]
    fn names_each_problem() {
        for (spec, needle) in [
            ("1-3=glue", "unknown relation"),
            ("1-7=spring", "out of range"),
            ("2-2=rod", "self-pair"),
            ("1-3=spring:rest=abc", "not a number"),
            ("1-3=spring:length=4", "takes 'rest=VALUE'"),
            ("1-3=none:rest=4", "takes no parameter"),
            ("13=spring", "not a pair"),
            ("1-3", "expected I-J=RELATION"),
            ("x-3=rod", "not a keypoint number"),
            ("1-3=rod:length=-2", "a length in (0, 320]"),
            ("1-3=rod:length=1000", "a length in (0, 320]"),
        ] {
            let e = Edit::parse(spec, 5).unwrap_err().to_string();
            assert!(e.contains(needle), "{spec}: {e}");
            assert!(e.contains(spec), "{spec}: {e}");
        }
    }
}
