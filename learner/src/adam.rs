//! Adam (Kingma & Ba 2015) with PyTorch's update rule, written out so that its moments
//! are plain tensors a checkpoint can save and restore exactly.
//!
//! `m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2;
//!  p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.

use tch::Tensor;

/// Adam's state for a fixed, ordered list of parameters.
#[derive(Debug)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Steps taken.
    pub t: u64,
    /// First moments, one per parameter.
    pub m: Vec<Tensor>,
    /// Second moments, one per parameter.
    pub v: Vec<Tensor>,
}

impl Adam {
    /// Zero moments for `params`.
    pub fn new(params: &[Tensor], lr: f64) -> Self {
        let zeros = |p: &Tensor| p.zeros_like();
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, t: 0, m: params.iter().map(zeros).collect(), v: params.iter().map(zeros).collect() }
    }

    /// One update from the gradients held by `params`; clears them afterwards.
    pub fn step(&mut self, params: &mut [Tensor]) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = (1.0 - self.beta2.powi(self.t as i32)).sqrt();
        tch::no_grad(|| {
            for ((p, m), v) in params.iter_mut().zip(self.m.iter_mut()).zip(self.v.iter_mut()) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2).g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = v.sqrt() / bc2 + self.eps;
                let _ = p.g_sub_(&(&*m / denom * (self.lr / bc1)));
                p.zero_grad();
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_adam_step_moves_each_weight_by_the_learning_rate_against_its_gradient() {
        // With bias correction, step one is -lr * g / (|g| + eps) = -lr * sign(g).
        let mut p = Tensor::from_slice(&[1.0f32, -1.0]).set_requires_grad(true);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(tch::Kind::Float);
        loss.backward();
        let mut params = vec![p.shallow_clone()];
        let mut opt = Adam::new(&params, 0.1);
        opt.step(&mut params);
        let got: Vec<f32> = p.detach().try_into().unwrap();
        assert!((got[0] - 0.9).abs() < 1e-6 && (got[1] - -0.9).abs() < 1e-6, "{got:?}");
        p.zero_grad();
    }
}
