//! Adam (Kingma & Ba) with its state kept in named tensors, so that a run can be saved and
//! resumed exactly (candle-nn's optimisers keep their moments private).
//!
//! `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `w <- w - lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Result, Tensor, Var};

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the first-moment (gradient mean) estimate.
    pub beta1: f64,
    /// Decay of the second-moment (squared gradient) estimate.
    pub beta2: f64,
    /// Added to the second moment's square root, so that the step stays finite.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over a set of named variables.
pub struct Adam {
    /// The hyper-parameters.
    pub config: AdamConfig,
    /// Steps taken so far.
    pub step: usize,
    params: Vec<(String, Var, Var, Var)>,
}

impl Adam {
    /// Optimises `vars` (name, variable), moments starting at zero.
    pub fn new(vars: Vec<(String, Var)>, config: AdamConfig) -> Result<Self> {
        let params = vars
            .into_iter()
            .map(|(name, var)| {
                let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
                let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
                Ok((name, var, m, v))
            })
            .collect::<Result<_>>()?;
        Ok(Adam {
            config,
            step: 0,
            params,
        })
    }

    /// One update from `grads`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (_, var, m, v) in &self.params {
            let Some(g) = grads.get(var) else { continue };
            let m_new = ((m.as_tensor() * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v_new = ((v.as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let denom = ((&v_new / bc2)?.sqrt()? + c.eps)?;
            let update = ((&m_new / bc1)? / denom)?;
            var.set(&(var.as_tensor() - (update * c.lr)?)?)?;
            m.set(&m_new)?;
            v.set(&v_new)?;
        }
        Ok(())
    }

    /// The moments as named tensors (`adam.m.NAME`, `adam.v.NAME`).
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (name, _, m, v) in &self.params {
            out.insert(format!("adam.m.{name}"), m.as_tensor().clone());
            out.insert(format!("adam.v.{name}"), v.as_tensor().clone());
        }
        out
    }

    /// Restores moments saved by [`Adam::state`] and the step count; every variable's
    /// moments must be present with the right shape, except those of the variables for which
    /// `added` is true (new ones: their moments are set to zero).
    pub fn load_state(
        &mut self,
        state: &HashMap<String, Tensor>,
        step: usize,
        added: &dyn Fn(&str) -> bool,
    ) -> std::result::Result<(), String> {
        for (name, var, m, v) in &self.params {
            for (kind, slot) in [("m", m), ("v", v)] {
                let key = format!("adam.{kind}.{name}");
                if added(name) && !state.contains_key(&key) {
                    // A variable the model gained on resume: its moments start at zero.
                    slot.zero_set()
                        .map_err(|e| format!("optimizer state {key}: {e}"))?;
                    continue;
                }
                let t = state
                    .get(&key)
                    .ok_or_else(|| format!("optimizer state lacks {key}"))?;
                if t.dims() != var.dims() {
                    return Err(format!(
                        "optimizer state {key} has shape {:?}, the weight has {:?}",
                        t.dims(),
                        var.dims()
                    ));
                }
                slot.set(t)
                    .map_err(|e| format!("optimizer state {key}: {e}"))?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_minimises_a_quadratic_and_its_state_round_trips() {
        let w = Var::new(&[3.0f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = Adam::new(
            vec![("w".into(), w.clone())],
            AdamConfig {
                lr: 0.1,
                ..Default::default()
            },
        )
        .unwrap();
        for _ in 0..300 {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
        }
        let v: Vec<f32> = w.as_tensor().to_vec1().unwrap();
        assert!(v.iter().all(|x| x.abs() < 0.05), "{v:?}");
        let w2 = Var::new(&[0.0f32, 0.0], &Device::Cpu).unwrap();
        let mut opt2 = Adam::new(vec![("w".into(), w2)], AdamConfig::default()).unwrap();
        opt2.load_state(&opt.state(), opt.step, &|_| false).unwrap();
        assert_eq!(opt2.step, 300);
        let m1: Vec<f32> = opt.state()["adam.m.w"].to_vec1().unwrap();
        let m2: Vec<f32> = opt2.state()["adam.m.w"].to_vec1().unwrap();
        assert_eq!(m1, m2);
    }
}
