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
                // In place, few passes: m <- lerp(m, g, 1-b1); v <- lerp(v, g^2, 1-b2);
                // the step size is folded into the denominator so one addcdiv applies it.
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.lerp_(&g.square(), 1.0 - self.beta2);
                let mut denom = v.sqrt();
                let _ = denom.g_div_scalar_(bc2).g_add_scalar_(self.eps).g_mul_scalar_(-bc1 / self.lr);
                let _ = p.addcdiv_(m, &denom);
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

    #[test]
    fn matches_libtorch_adam_over_several_steps() {
        use tch::nn::{Module, OptimizerConfig};
        tch::manual_seed(0);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let lin = tch::nn::linear(vs.root() / "l", 5, 3, Default::default());
        let mut theirs = tch::nn::Adam::default().build(&vs, 0.01).unwrap();
        let mut mine_vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let mine_lin = tch::nn::linear(mine_vs.root() / "l", 5, 3, Default::default());
        mine_vs.copy(&vs).unwrap();
        let mut params: Vec<Tensor> = {
            let mut v: Vec<_> = mine_vs.variables().into_iter().collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v.into_iter().map(|x| x.1).collect()
        };
        let mut mine = Adam::new(&params, 0.01);
        for i in 0..6 {
            let x = Tensor::rand([4, 5], (tch::Kind::Float, tch::Device::Cpu)) + i as f64;
            theirs.backward_step(&lin.forward(&x).square().sum(tch::Kind::Float));
            mine_lin.forward(&x).square().sum(tch::Kind::Float).backward();
            mine.step(&mut params);
        }
        for (name, t) in vs.variables() {
            let m = &mine_vs.variables()[&name];
            let diff = (&t - m).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name} differs by {diff}");
        }
    }
}
