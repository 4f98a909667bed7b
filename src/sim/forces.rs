//! The external forces of the Multi-Body environment, as the reference applies them.
//!
//! - Random force process ("action"), per actuated ball and step:
//!   `a <- clip(a + U(-step, step) - decay * a - drag * v, +-limit)`
//!   with `step = 300`, `decay = drag = 0.1`, `limit = 1000`.
//! - Soft boundary, per axis and step, an impulse
//!   `scale / clamp(p - lo, eps, far) + scale / clamp(p - hi, -far, -eps)`
//!   with `scale = 200`, `lo, hi = -70, 70`, `eps = 2`, `far = 20`: the two terms cancel
//!   (`+10 - 10`) within +-50 and push back hard near the walls (at most 90 per step).
//!   These are the values the reference's released episodes obey (fitted to their one-step
//!   motion, which they then reproduce to 1e-6); the reference's facts sheet says 500 and
//!   +-75, which those episodes contradict.

use glam::DVec2;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Which balls receive the random force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Actuated {
    /// Only ball 0, as in the reference's released data (its other balls carry zero actions).
    First,
    /// Every ball.
    All,
    /// No ball (free motion after the initial impulse).
    None,
}

impl Actuated {
    /// Whether ball `b` is actuated.
    pub fn includes(self, b: usize) -> bool {
        match self {
            Actuated::First => b == 0,
            Actuated::All => true,
            Actuated::None => false,
        }
    }
}

/// Parameters of the random force process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForceProcess {
    /// Which balls the force acts on (the others carry zero actions).
    pub actuated: Actuated,
    /// Half-width of the uniform increment.
    pub step: f64,
    /// Relaxation of the force toward zero per step.
    pub decay: f64,
    /// Opposition to the ball's velocity per step.
    pub drag: f64,
    /// Bound on each force component.
    pub limit: f64,
}

impl Default for ForceProcess {
    fn default() -> Self {
        ForceProcess {
            actuated: Actuated::First,
            step: 300.0,
            decay: 0.1,
            drag: 0.1,
            limit: 1000.0,
        }
    }
}

impl ForceProcess {
    /// Advances `force` (one ball) given the ball's velocity; draws two uniforms for every
    /// ball, actuated or not, so that changing `actuated` leaves the other random draws alone.
    pub fn advance(&self, ball: usize, force: &mut DVec2, velocity: DVec2, rng: &mut impl Rng) {
        let noise = DVec2::new(
            rng.random_range(-self.step..self.step),
            rng.random_range(-self.step..self.step),
        );
        if !self.actuated.includes(ball) {
            *force = DVec2::ZERO;
            return;
        }
        let a = *force + noise - self.decay * *force - self.drag * velocity;
        // Per component with f64::clamp (glam's clamp is max-then-min, which treats NaN
        // differently).
        *force = a.map(|v| v.clamp(-self.limit, self.limit));
    }
}

/// The soft boundary that keeps balls inside about `[lo, hi]^2`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoftBoundary {
    /// Whether the boundary acts at all (false: balls may leave the view).
    pub enabled: bool,
    /// Lower wall of each axis (world units).
    pub lo: f64,
    /// Upper wall of each axis (world units).
    pub hi: f64,
    /// Strength of the push: each wall's term is `scale / distance to the wall`.
    pub scale: f64,
    /// Distance from a wall below which its push stops growing, which bounds it at `scale / eps`
    /// (world units).
    pub eps: f64,
    /// Distance from a wall beyond which its push stops falling off, so that the two walls' terms
    /// cancel inside `[lo + far, hi - far]` (world units).
    pub far: f64,
}

impl Default for SoftBoundary {
    fn default() -> Self {
        SoftBoundary {
            enabled: true,
            lo: -70.0,
            hi: 70.0,
            scale: 200.0,
            eps: 2.0,
            far: 20.0,
        }
    }
}

impl SoftBoundary {
    /// The impulse on a ball at `position` for one step.
    pub fn impulse(&self, position: DVec2) -> DVec2 {
        if !self.enabled {
            return DVec2::ZERO;
        }
        position.map(|p| {
            self.scale / (p - self.lo).clamp(self.eps, self.far)
                + self.scale / (p - self.hi).clamp(-self.far, -self.eps)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn boundary_cancels_inside_and_pushes_back_near_walls() {
        let b = SoftBoundary::default();
        assert_eq!(b.impulse(DVec2::new(0.0, 49.0)), DVec2::ZERO);
        let DVec2 { x, y } = b.impulse(DVec2::new(65.0, -69.0));
        assert!((x - (10.0 - 40.0)).abs() < 1e-9, "{x}");
        assert!((y - (100.0 - 10.0)).abs() < 1e-9, "{y}");
    }

    #[test]
    fn force_stays_bounded_and_unactuated_balls_get_none() {
        let p = ForceProcess {
            actuated: Actuated::First,
            ..Default::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut f0, mut f1) = (DVec2::ZERO, DVec2::ZERO);
        for _ in 0..10_000 {
            p.advance(0, &mut f0, DVec2::ZERO, &mut rng);
            p.advance(1, &mut f1, DVec2::ZERO, &mut rng);
            assert!(f0.abs().max_element() <= 1000.0);
        }
        assert_eq!(f1, DVec2::ZERO);
        assert_ne!(f0, DVec2::ZERO);
    }
}
