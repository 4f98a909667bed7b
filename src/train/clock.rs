//! Training time that counts work, not pauses: a process stopped (SIGSTOP, a suspended
//! laptop) or starved for a while would otherwise credit the whole gap to one step.

use std::time::Instant;

/// Credits each step with its wall-clock time, capped at `CAP` times the running mean of
/// the steps before it (once a few have been seen).
#[derive(Debug)]
pub struct StepClock {
    last: Instant,
    mean: f64,
    steps: usize,
}

/// A step may count for at most this many mean steps.
const CAP: f64 = 5.0;
/// Steps before the cap applies.
const WARMUP: usize = 5;

impl Default for StepClock {
    fn default() -> Self {
        StepClock {
            last: Instant::now(),
            mean: 0.0,
            steps: 0,
        }
    }
}

impl StepClock {
    /// Seconds to credit to the step that just ended.
    pub fn tick(&mut self) -> f64 {
        let now = Instant::now();
        let secs = self.credit((now - self.last).as_secs_f64());
        self.last = now;
        secs
    }

    /// Restarts the clock without crediting (after validation or a checkpoint).
    pub fn restart(&mut self) {
        self.last = Instant::now();
    }

    fn credit(&mut self, raw: f64) -> f64 {
        let secs = if self.steps >= WARMUP {
            raw.min(CAP * self.mean)
        } else {
            raw
        };
        self.steps += 1;
        // Running mean of credited times, slow to move so a pause cannot drag it up.
        let w = (1.0 / self.steps as f64).max(0.02);
        self.mean += w * (secs - self.mean);
        secs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pause_counts_as_a_few_steps_at_most() {
        let mut c = StepClock::default();
        let mut total = 0.0;
        for _ in 0..50 {
            total += c.credit(1.0);
        }
        assert!((total - 50.0).abs() < 1e-9);
        // A 3,000 s pause inside one step counts as at most 5 steps.
        let paused = c.credit(3001.0);
        assert!(paused <= 5.0 + 1e-9, "{paused}");
        // Steps that are honestly slower still count in full once the mean follows.
        let mut slower = 0.0;
        for _ in 0..200 {
            slower += c.credit(2.0);
        }
        assert!((slower - 400.0).abs() < 1e-6, "{slower}");
    }
}
