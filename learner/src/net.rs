//! The Q-network: a dueling head (Wang et al. 2016) on either the Nature CNN (Mnih et al.
//! 2015) for 84x84 frame stacks or a small MLP for the built-in games.
//!
//! `Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a')`.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

/// Which trunk the network has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Arch {
    /// Conv 32x8x8/4, 64x4x4/2, 64x3x3/1, then value and advantage streams of 512 units.
    NatureCnn,
    /// Two hidden layers of `hidden` units, then linear value and advantage heads.
    Mlp,
}

impl Arch {
    /// The code that stands for it in a Q snapshot's header ([`common::wire::QHeader::arch`]).
    pub fn wire_code(self) -> u32 {
        match self {
            Arch::NatureCnn => common::wire::ARCH_NATURE_CNN,
            Arch::Mlp => common::wire::ARCH_MLP,
        }
    }

    /// The architecture a Q snapshot's header names, if it names one.
    pub fn from_wire_code(code: u32) -> Option<Arch> {
        [Arch::NatureCnn, Arch::Mlp].into_iter().find(|a| a.wire_code() == code)
    }
}

/// Runs `f`, which builds networks and so draws their initial weights from libtorch's
/// generator, under one process-wide lock, after seeding that generator with `seed` if one
/// is given. The generator is global: without the lock a network built on another thread
/// (parallel tests, say) would draw from the middle of a seeded build and change its weights.
pub fn with_torch_generator<T>(seed: Option<i64>, f: impl FnOnce() -> T) -> T {
    static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _held = GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(s) = seed {
        tch::manual_seed(s);
    }
    f()
}

/// Dueling aggregation: `v` is `[B, 1]`, `a` is `[B, A]`.
pub fn dueling(v: &Tensor, a: &Tensor) -> Tensor {
    v + a - a.mean_dim(1, true, tch::Kind::Float)
}

/// A dueling Q-network.
#[derive(Debug)]
pub struct QNet {
    trunk: nn::Sequential,
    value: nn::Sequential,
    advantage: nn::Sequential,
    arch: Arch,
    in_shape: [i64; 3],
    info_dim: i64,
}

impl QNet {
    /// Builds the network under `p` for inputs of shape `in_shape` (channels, height,
    /// width) and `actions` outputs.
    pub fn new(p: &nn::Path, arch: Arch, in_shape: [i64; 3], actions: i64, hidden: i64) -> Self {
        Self::with_info(p, arch, in_shape, 0, actions, hidden)
    }

    /// Like [`QNet::new`], with an `info_dim` vector concatenated to the trunk's features
    /// before the heads (the learned attacker's network: the learner's trunk over the
    /// state, plus action, reward, disk and the learner's Q-values).
    pub fn with_info(p: &nn::Path, arch: Arch, in_shape: [i64; 3], info_dim: i64, actions: i64, hidden: i64) -> Self {
        let (trunk, features, stream) = match arch {
            Arch::NatureCnn => {
                let c = nn::ConvConfig { stride: 4, ..Default::default() };
                let trunk = nn::seq()
                    .add(nn::conv2d(p / "c1", in_shape[0], 32, 8, c))
                    .add_fn(|x| x.relu())
                    .add(nn::conv2d(p / "c2", 32, 64, 4, nn::ConvConfig { stride: 2, ..Default::default() }))
                    .add_fn(|x| x.relu())
                    .add(nn::conv2d(p / "c3", 64, 64, 3, Default::default()))
                    .add_fn(|x| x.relu())
                    .add_fn(|x| x.flatten(1, -1));
                let side = |s: i64| ((s - 8) / 4 + 1 - 4) / 2 + 1 - 2;
                (trunk, 64 * side(in_shape[1]) * side(in_shape[2]), 512)
            }
            Arch::Mlp => {
                let n_in = in_shape.iter().product();
                let trunk = nn::seq()
                    .add_fn(|x| x.flatten(1, -1))
                    .add(nn::linear(p / "l1", n_in, hidden, Default::default()))
                    .add_fn(|x| x.relu())
                    .add(nn::linear(p / "l2", hidden, hidden, Default::default()))
                    .add_fn(|x| x.relu());
                // With an info vector the heads get a hidden layer of their own (as the
                // Nature CNN's heads have): a linear head over [features, info] could not
                // weigh one input by another (a disk slot's reward by the learner's action).
                (trunk, hidden, if info_dim > 0 { hidden } else { 0 })
            }
        };
        let features = features + info_dim;
        let head = |name: &str, out: i64| {
            if stream > 0 {
                nn::seq()
                    .add(nn::linear(p / format!("{name}_h"), features, stream, Default::default()))
                    .add_fn(|x| x.relu())
                    .add(nn::linear(p / format!("{name}_o"), stream, out, Default::default()))
            } else {
                nn::seq().add(nn::linear(p / format!("{name}_o"), features, out, Default::default()))
            }
        };
        QNet { trunk, value: head("value", 1), advantage: head("adv", actions), arch, in_shape, info_dim }
    }

    /// The input shape.
    pub fn in_shape(&self) -> [i64; 3] {
        self.in_shape
    }

    /// The trunk.
    pub fn arch(&self) -> Arch {
        self.arch
    }

    /// Q-values `[B, A]` of float inputs `[B, C, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let f = self.trunk.forward(x);
        dueling(&self.value.forward(&f), &self.advantage.forward(&f))
    }

    /// Q-values `[B, A]` of inputs `[B, C, H, W]` with info vectors `[B, info_dim]`.
    pub fn forward_info(&self, x: &Tensor, info: &Tensor) -> Tensor {
        let f = Tensor::cat(&[self.trunk.forward(x), info.shallow_clone()], 1);
        dueling(&self.value.forward(&f), &self.advantage.forward(&f))
    }

    /// Length of the info vector.
    pub fn info_dim(&self) -> i64 {
        self.info_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dueling_aggregation_matches_hand_computed_values() {
        let v = Tensor::from_slice(&[1.0f32, -2.0]).view([2, 1]);
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 0.0, 0.0, 6.0]).view([2, 3]);
        let q = dueling(&v, &a);
        // Row 0: mean A = 2 -> 1 + (1,2,3) - 2 = (0,1,2). Row 1: mean A = 2 -> -2 + (0,0,6) - 2 = (-4,-4,2).
        let got: Vec<f32> = q.flatten(0, -1).try_into().unwrap();
        assert_eq!(got, vec![0.0, 1.0, 2.0, -4.0, -4.0, 2.0]);
    }

    #[test]
    fn an_mlp_with_info_can_weigh_one_info_input_by_another() {
        // The learned attacker's case: the value of publishing a slot depends on the slot's
        // reward times whether the learner took the target action. Q(o, 0) = a * r and
        // Q(o, 1) = -a * r is not linear in (a, r); the best linear head misses by 0.5.
        use tch::nn::OptimizerConfig;
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let net = with_torch_generator(Some(3), || QNet::with_info(&vs.root(), Arch::Mlp, [1, 2, 2], 2, 2, 32));
        let cases: Vec<(f32, f32)> = [0.0, 1.0].iter().flat_map(|&a| [-1.0, 0.0, 1.0].map(|r| (a, r))).collect();
        let info: Vec<f32> = cases.iter().flat_map(|&(a, r)| [a, r]).collect();
        let want: Vec<f32> = cases.iter().flat_map(|&(a, r)| [a * r, -a * r]).collect();
        let n = cases.len() as i64;
        let (x, info, want) = (Tensor::zeros([n, 1, 2, 2], (tch::Kind::Float, tch::Device::Cpu)), Tensor::from_slice(&info).view([n, 2]), Tensor::from_slice(&want).view([n, 2]));
        let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
        for _ in 0..600 {
            let loss = net.forward_info(&x, &info).mse_loss(&want, tch::Reduction::Mean);
            opt.backward_step(&loss);
        }
        let err = (net.forward_info(&x, &info) - &want).abs().max().double_value(&[]);
        assert!(err < 0.1, "largest error {err}");
    }

    #[test]
    fn nature_cnn_maps_an_84x84_stack_to_one_q_value_per_action() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let net = QNet::new(&vs.root(), Arch::NatureCnn, [4, 84, 84], 6, 0);
        let q = net.forward(&Tensor::zeros([2, 4, 84, 84], (tch::Kind::Float, tch::Device::Cpu)));
        assert_eq!(q.size(), vec![2, 6]);
    }
}
