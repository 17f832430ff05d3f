//! Adam (Kingma & Ba), the same update as `torch.optim.Adam` (no weight decay, no amsgrad, no
//! maximize), written with tensor operations so that its state (the step count and both moment
//! estimates) can be saved in a checkpoint and restored exactly. tch's own optimiser wraps
//! libtorch's C++ optimiser, whose state cannot be read out.
//!
//! [`Adam::step`] issues the float32 operations of torch's per-tensor implementation
//! (`_single_tensor_adam`) in the same order; `tests/adam_matches_torch.rs` runs both on the
//! same gradients and finds every parameter and moment equal after every step. One difference
//! remains, which training never meets: the step count is one for the whole optimiser (and one
//! number in a checkpoint), where torch keeps one per parameter and advances it only when that
//! parameter has a gradient (see [`Adam::step`]).

use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the first moment estimate.
    pub beta1: f64,
    /// Decay of the second moment estimate.
    pub beta2: f64,
    /// Added to the denominator.
    pub eps: f64,
}

impl Default for AdamConfig {
    /// PyTorch's defaults: lr 1e-3, betas (0.9, 0.999), eps 1e-8.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam's state for a list of parameters.
#[derive(Debug)]
pub struct Adam {
    config: AdamConfig,
    step: u64,
    /// (exp_avg, exp_avg_sq) per parameter, in parameter order.
    moments: Vec<(Tensor, Tensor)>,
}

/// Prefix of the first-moment tensors in a checkpoint (`adam.exp_avg.<parameter name>`).
pub const EXP_AVG_PREFIX: &str = "adam.exp_avg.";
/// Prefix of the second-moment tensors in a checkpoint (`adam.exp_avg_sq.<parameter name>`).
pub const EXP_AVG_SQ_PREFIX: &str = "adam.exp_avg_sq.";

impl Adam {
    /// Fresh state (zero moments, step 0) for `params`.
    pub fn new(config: AdamConfig, params: &[(String, Tensor)]) -> Self {
        let moments = params
            .iter()
            .map(|(_, p)| (p.detach().zeros_like(), p.detach().zeros_like()))
            .collect();
        Self {
            config,
            step: 0,
            moments,
        }
    }

    /// Restores state saved by [`Adam::state_tensors`]: `tensors` must hold both moments of
    /// every parameter, with the parameter's shape.
    pub fn restore(
        config: AdamConfig,
        params: &[(String, Tensor)],
        step: u64,
        tensors: &mut std::collections::HashMap<String, Tensor>,
    ) -> Result<Self, String> {
        let mut moments = Vec::new();
        for (name, p) in params {
            let mut take = |prefix: &str| {
                let key = format!("{prefix}{name}");
                let t = tensors
                    .remove(&key)
                    .ok_or_else(|| format!("optimiser tensor {key} is missing"))?;
                if t.size() != p.size() {
                    return Err(format!(
                        "optimiser tensor {key} has shape {:?}, not {:?}",
                        t.size(),
                        p.size()
                    ));
                }
                Ok(t.to_device(p.device()).detach())
            };
            moments.push((take(EXP_AVG_PREFIX)?, take(EXP_AVG_SQ_PREFIX)?));
        }
        Ok(Self {
            config,
            step,
            moments,
        })
    }

    /// Steps taken.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Sets the learning rate of the next steps (a schedule's rate for the coming step).
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// The moment tensors named for a checkpoint (see the prefixes above).
    pub fn state_tensors(&self, params: &[(String, Tensor)]) -> Vec<(String, Tensor)> {
        params
            .iter()
            .zip(&self.moments)
            .flat_map(|((name, _), (m, v))| {
                [
                    (format!("{EXP_AVG_PREFIX}{name}"), m.shallow_clone()),
                    (format!("{EXP_AVG_SQ_PREFIX}{name}"), v.shallow_clone()),
                ]
            })
            .collect()
    }

    /// Zeroes the gradients of `params` (PyTorch's `zero_grad(set_to_none=False)`);
    /// libtorch accumulates gradients across backward passes.
    pub fn zero_grad(params: &[(String, Tensor)]) {
        for (_, p) in params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// One update of every parameter from its gradient.
    ///
    /// A parameter without a gradient (only possible before the first backward pass reaches
    /// it: [`Adam::zero_grad`] zeroes gradients rather than dropping them) is skipped, but the
    /// shared step count still advances, so its later bias corrections use more steps than
    /// torch, which counts steps per parameter, would. Training never meets this: every
    /// parameter of the network gets a gradient from every batch.
    pub fn step(&mut self, params: &[(String, Tensor)]) {
        let _guard = tch::no_grad_guard();
        self.step += 1;
        let c = self.config;
        let t = self.step as f64;
        let bias1 = 1.0 - c.beta1.powf(t);
        let bias2_sqrt = (1.0 - c.beta2.powf(t)).sqrt();
        let step_size = c.lr / bias1;
        for ((_, p), (m, v)) in params.iter().zip(self.moments.iter_mut()) {
            let g = p.grad();
            if !g.defined() {
                continue;
            }
            // exp_avg.lerp_(grad, 1 - beta1)
            let _ = m.lerp_(&g, 1.0 - c.beta1);
            // exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            let _ = v.g_mul_scalar_(c.beta2);
            let _ = v.addcmul_(&(&g * (1.0 - c.beta2)), &g);
            flush_subnormals_to_zero(m);
            flush_subnormals_to_zero(v);
            // param.addcdiv_(exp_avg, exp_avg_sq.sqrt() / bias2_sqrt + eps, value=-step_size)
            let mut denom = v.sqrt();
            let _ = denom.g_div_scalar_(bias2_sqrt);
            let _ = denom.g_add_scalar_(c.eps);
            let mut p = p.shallow_clone();
            let _ = p.addcdiv_(&(&*m * (-step_size)), &denom);
        }
    }
}

/// Sets the subnormal floats of `t` (magnitude below `f32::MIN_POSITIVE`) to zero.
///
/// The moments of a parameter whose gradient stays zero (a ReLU unit that no batch turns on)
/// decay by beta1 a step through the subnormal range, and CPU arithmetic on subnormals is
/// many times slower than on normal floats: by step 4,000 of the paper preset, 141,517 of the
/// network's 328,498 first moments were subnormal and a step took 1.6x as long as at its
/// start (BENCHMARKS.md, "Subnormal moments"). torch's flush-to-zero mode would avoid them
/// but tch does not expose it, and the workspace forbids `unsafe`. A subnormal moment moves
/// its parameter by less than 1e-30, so zero changes nothing torch would notice
/// (`tests/adam_matches_torch.rs`).
fn flush_subnormals_to_zero(t: &mut Tensor) {
    let subnormal = t.abs().lt(f64::from(f32::MIN_POSITIVE));
    let _ = t.masked_fill_(&subnormal, 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One coordinate gets a gradient once, then never again (a dead unit): its first moment
    /// decays by beta1 a step and would pass about 150 steps among the subnormal floats from
    /// step 820 on.
    #[test]
    fn the_moments_of_a_parameter_that_stops_learning_never_go_subnormal() {
        let x = Tensor::from_slice(&[1f32]).set_requires_grad(true);
        let params = vec![("x".to_string(), x)];
        let mut adam = Adam::new(AdamConfig::default(), &params);
        for step in 0..1000 {
            Adam::zero_grad(&params);
            let slope = if step == 0 { 1.0 } else { 0.0 };
            (&params[0].1 * slope).sum(tch::Kind::Float).backward();
            adam.step(&params);
            for (m, v) in &adam.moments {
                for moment in [m, v] {
                    let values: Vec<f32> = Vec::try_from(moment.detach()).unwrap();
                    assert!(
                        values.iter().all(|x| *x == 0.0 || x.is_normal()),
                        "step {step}: {values:?}"
                    );
                }
            }
        }
        let m: Vec<f32> = Vec::try_from(adam.moments[0].0.detach()).unwrap();
        assert_eq!(m, [0.0], "the first moment decayed to zero");
    }

    #[test]
    fn first_step_moves_by_lr_and_a_quadratic_is_minimised() {
        // f(x) = sum((x - 3)^2), x0 = 0: Adam with lr 0.1 moves each coordinate by about lr
        // per step at first (|update| ~ lr when the gradient's sign is stable). Needs no
        // Python; the step-by-step comparison with torch is tests/adam_matches_torch.rs.
        let x = Tensor::from_slice(&[0f32, 0.0]).set_requires_grad(true);
        let params = vec![("x".to_string(), x)];
        let mut adam = Adam::new(
            AdamConfig {
                lr: 0.1,
                ..AdamConfig::default()
            },
            &params,
        );
        Adam::zero_grad(&params);
        let loss = (&params[0].1 - 3.0).square().sum(tch::Kind::Float);
        loss.backward();
        adam.step(&params);
        let after_one: Vec<f32> = Vec::try_from(params[0].1.detach()).unwrap();
        assert!((after_one[0] - 0.1).abs() < 1e-5, "{after_one:?}");
        for _ in 0..300 {
            Adam::zero_grad(&params);
            let loss = (&params[0].1 - 3.0).square().sum(tch::Kind::Float);
            loss.backward();
            adam.step(&params);
        }
        let x: Vec<f32> = Vec::try_from(params[0].1.detach()).unwrap();
        assert!((x[0] - 3.0).abs() < 0.05, "{x:?}");
        assert_eq!(adam.step_count(), 301);
    }
}
