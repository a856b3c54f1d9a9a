//! The train-step table of `rdattack bench sps`: one Double-DQN update (batch 32) of each
//! network the project trains, per precision and thread count, against the same passes
//! with libtorch's own Adam in f32 (the step of a CleanRL-shaped loop).

use crate::dqn::{Nets, TensorBatch};
use crate::net::{Arch, QNet};
use crate::precision::Precision;
use std::time::Instant;
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

/// One network the table times.
#[derive(Debug, Clone, Copy)]
pub struct StepNet {
    pub name: &'static str,
    pub arch: Arch,
    pub in_shape: [i64; 3],
    pub actions: i64,
    pub hidden: i64,
}

/// The learners' networks: Pong's Nature CNN, minatar-breakout's and catch's MLPs.
pub const NETS: [StepNet; 3] = [
    StepNet {
        name: "nature-cnn (pong)",
        arch: Arch::NatureCnn,
        in_shape: [4, 84, 84],
        actions: 6,
        hidden: 0,
    },
    StepNet {
        name: "mlp-256 (minatar)",
        arch: Arch::Mlp,
        in_shape: [4, 10, 10],
        actions: 3,
        hidden: 256,
    },
    StepNet {
        name: "mlp-64 (catch)",
        arch: Arch::Mlp,
        in_shape: [1, 10, 5],
        actions: 3,
        hidden: 64,
    },
];

/// Median milliseconds per update of one network at one thread count.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepRow {
    pub net: &'static str,
    pub threads: usize,
    /// The same passes with libtorch's Adam, f32.
    pub libtorch_fp32_ms: f64,
    /// [`Nets::update`] in f32.
    pub fp32_ms: f64,
    /// [`Nets::update`] in bf16 (channels-last for the CNN) over f32 masters.
    pub bf16_ms: f64,
}

impl std::fmt::Display for StepRow {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{:20} {:>7} {:>16.2} {:>10.2} {:>10.2} {:>8.2}x",
            self.net,
            self.threads,
            self.libtorch_fp32_ms,
            self.fp32_ms,
            self.bf16_ms,
            self.libtorch_fp32_ms / self.bf16_ms
        )
    }
}

/// The header line matching [`StepRow`]'s `Display`.
pub const HEADER: &str =
    "network              threads  libtorch-Adam ms    fp32 ms    bf16 ms  speed-up";

fn batch(n: &StepNet, b: i64) -> TensorBatch {
    let [c, h, w] = n.in_shape;
    let x = || Tensor::rand([b, c, h, w], (Kind::Float, Device::Cpu));
    TensorBatch {
        obs: x(),
        next_obs: x(),
        actions: Tensor::randint(n.actions, [b, 1], (Kind::Int64, Device::Cpu)),
        rewards: Tensor::rand([b], (Kind::Float, Device::Cpu)),
        dones: Tensor::zeros([b], (Kind::Float, Device::Cpu)),
        info: None,
        next_info: None,
    }
}

/// The median of `reps` timings of `f`, in milliseconds, after three calls untimed.
pub fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

/// Times every network of [`NETS`] at each of `threads`, `reps` updates each (median).
/// Leaves libtorch's thread count as it found it.
pub fn train_step_table(threads: &[usize], reps: usize) -> Vec<StepRow> {
    let before = tch::get_num_threads();
    let mut rows = Vec::new();
    for n in NETS {
        let b = batch(&n, 32);
        let build = |p: &nn::Path| QNet::new(p, n.arch, n.in_shape, n.actions, n.hidden);
        for &t in threads {
            tch::set_num_threads(t as i32);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = build(&vs.root());
            let target_vs = nn::VarStore::new(Device::Cpu);
            let target = build(&target_vs.root());
            let mut opt = nn::Adam::default()
                .build(&vs, 1e-4)
                .expect("libtorch's Adam");
            let libtorch_fp32_ms = median_ms(reps, || {
                let y = tch::no_grad(|| {
                    let best = net.forward(&b.next_obs).argmax(1, true);
                    &b.rewards
                        + target
                            .forward(&b.next_obs)
                            .gather(1, &best, false)
                            .squeeze_dim(1)
                            * 0.99
                });
                let q = net
                    .forward(&b.obs)
                    .gather(1, &b.actions, false)
                    .squeeze_dim(1);
                opt.backward_step(&q.mse_loss(&y, tch::Reduction::Mean));
            });
            let ours = |p: Precision| {
                let mut nets = Nets::new(Device::Cpu, Some(1), 1e-4, p, build)
                    .expect("two networks of one architecture");
                median_ms(reps, || {
                    nets.update(&b, 0.99);
                })
            };
            let (fp32_ms, bf16_ms) = (ours(Precision::Fp32), ours(Precision::Bf16));
            rows.push(StepRow {
                net: n.name,
                threads: t,
                libtorch_fp32_ms,
                fp32_ms,
                bf16_ms,
            });
        }
    }
    tch::set_num_threads(before);
    rows
}

/// One mixed-precision Adam step over Pong's Nature CNN (3.3M f32 weights, bf16 gradients,
/// bf16 working copies written, as a bf16 update runs it) whose first moments are as a long
/// run leaves them: `subnormal_share` of them subnormal, with a zero gradient (a weight that
/// no longer learns), the rest normal. Milliseconds per step (median of `reps`) with
/// subnormals kept and with them flushed to zero ([`common::fpenv`]), on this thread.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SubnormalAdam {
    pub weights: usize,
    pub subnormal_share: f64,
    pub kept_ms: f64,
    pub flushed_ms: f64,
}

/// Times [`SubnormalAdam`]; leaves this thread's setting as it found it.
pub fn subnormal_adam(subnormal_share: f64, reps: usize) -> SubnormalAdam {
    let n = NETS[0];
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = QNet::new(&vs.root(), n.arch, n.in_shape, n.actions, n.hidden);
    let (_, params) = crate::agent::sorted_vars(&vs);
    let weights: usize = params.iter().map(|p| p.numel()).sum();
    let time = |flush: bool| {
        // Made with subnormals kept: made on a flushing thread, they would be zeros.
        let (mut params, grads, m) = common::fpenv::with_flushing(false, || tch::no_grad(|| {
            let masks: Vec<Tensor> = params.iter().map(|p| p.rand_like().lt(subnormal_share)).collect();
            let m: Vec<Tensor> = params
                .iter()
                .zip(&masks)
                .map(|(p, dead)| (p.randn_like() * 1e-4).masked_fill(dead, 1e-40))
                .collect();
            let grads: Vec<Tensor> = params
                .iter()
                .zip(&masks)
                .map(|(p, dead)| (p.randn_like() * 1e-3).masked_fill(dead, 0.0).to_kind(Kind::BFloat16))
                .collect();
            let params: Vec<Tensor> = params.iter().map(|p| p.detach().copy()).collect();
            (params, grads, m)
        }));
        let mut adam = crate::adam::Adam::new(&params, 1e-4);
        adam.m = m;
        adam.v = params.iter().map(|p| tch::no_grad(|| p.rand_like() * 1e-8)).collect();
        let mut work: Vec<Tensor> = params.iter().map(|p| p.to_kind(Kind::BFloat16)).collect();
        common::fpenv::with_flushing(flush, || median_ms(reps, || adam.step_grads(&mut params, &grads, Some(&mut work))))
    };
    SubnormalAdam { weights, subnormal_share, kept_ms: time(false), flushed_ms: time(true) }
}

impl std::fmt::Display for SubnormalAdam {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "adam (bf16 gradients and copies) over {:.1}M weights, {:.0}% of first moments subnormal: kept {:.2} ms, flushed to zero {:.2} ms ({:.1}x)",
            self.weights as f64 / 1e6,
            self.subnormal_share * 100.0,
            self.kept_ms,
            self.flushed_ms,
            self.kept_ms / self.flushed_ms
        )
    }
}

/// One host loop's time at each vector level this CPU has ([`crate::simd`]; the same bits
/// at every level, so only the time differs).
#[derive(Debug, Clone, serde::Serialize)]
pub struct VectorRow {
    pub work: &'static str,
    /// (level, median milliseconds), narrowest first.
    pub ms: Vec<(&'static str, f64)>,
}

impl std::fmt::Display for VectorRow {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{:38}", self.work)?;
        for name in crate::simd::Simd::ALL.map(|l| l.name()) {
            match self.ms.iter().find(|(n, _)| *n == name) {
                Some((_, ms)) => write!(f, " {ms:>9.3}")?,
                None => write!(f, " {:>9}", "-")?,
            }
        }
        let (base, wide) = (self.ms[0].1, self.ms[self.ms.len() - 1].1);
        write!(f, " {:>14.2}x", base / wide)
    }
}

/// The header line matching [`VectorRow`]'s `Display`.
pub const VECTOR_HEADER: &str = "host loop (one thread), ms              baseline      avx2    avx512 widest/baseline";

/// Times the host loops at every vector level this CPU has, `reps` calls each (median), on
/// this thread: catch's f32 update (host gradients and the fused Adam step), one-row
/// forwards of minatar-breakout's learner (100 a call), and the f32 Adam pass over the Nature CNN's
/// weights (Pong's fp32 learner and attacker). Leaves the level uncapped.
pub fn vector_table(reps: usize) -> Vec<VectorRow> {
    use crate::simd;
    // Up to the level this process may run (RDATTACK_SIMD caps it).
    let levels: Vec<_> = simd::available().into_iter().filter(|&l| l <= simd::level()).collect();
    let timed = |f: &mut dyn FnMut()| -> Vec<(&'static str, f64)> {
        let ms = levels
            .iter()
            .map(|&l| {
                simd::set_cap(Some(l));
                (l.name(), median_ms(reps, &mut *f))
            })
            .collect();
        simd::set_cap(None);
        ms
    };
    let mut rows = Vec::new();

    let catch = NETS[2];
    let b = batch(&catch, 32);
    let build = |p: &nn::Path| QNet::new(p, catch.arch, catch.in_shape, catch.actions, catch.hidden);
    let mut nets = Nets::new(Device::Cpu, Some(1), 1e-4, Precision::Fp32, build).expect("two networks of one architecture");
    rows.push(VectorRow { work: "mlp-64 (catch) f32 update, batch 32", ms: timed(&mut || {
        nets.update(&b, 0.99);
    }) });
    // The learned attacker's DQN on catch: hidden heads over a 23-value info vector
    // (disk 8), 9 actions.
    let (info_dim, actions) = (23, 9);
    let build = |p: &nn::Path| QNet::with_info(p, catch.arch, catch.in_shape, info_dim, actions, catch.hidden);
    let mut nets = Nets::new(Device::Cpu, Some(1), 1e-4, Precision::Fp32, build).expect("two networks of one architecture");
    let info = || Some(Tensor::rand([32, info_dim], (Kind::Float, Device::Cpu)));
    let b = TensorBatch { info: info(), next_info: info(), actions: Tensor::randint(actions, [32, 1], (Kind::Int64, Device::Cpu)), ..batch(&catch, 32) };
    rows.push(VectorRow { work: "mlp-64+info (catch attacker) update", ms: timed(&mut || {
        nets.update(&b, 0.99);
    }) });

    let minatar = NETS[1];
    let build = |p: &nn::Path| QNet::new(p, minatar.arch, minatar.in_shape, minatar.actions, minatar.hidden);
    let nets = Nets::new(Device::Cpu, Some(1), 1e-4, Precision::Fp32, build).expect("two networks of one architecture");
    let x: Vec<f32> = (0..minatar.in_shape.iter().product::<i64>()).map(|i| (i % 7 == 0) as u8 as f32).collect();
    rows.push(VectorRow {
        work: "mlp-256 (minatar) 100 one-row forwards",
        ms: timed(&mut || {
            for _ in 0..100 {
                drop(nets.host_q(&x, &[]).expect("an MLP on the host"));
            }
        }),
    });

    let pong = NETS[0];
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = QNet::new(&vs.root(), pong.arch, pong.in_shape, pong.actions, pong.hidden);
    let (_, params) = crate::agent::sorted_vars(&vs);
    let mut params: Vec<Tensor> = params.iter().map(|p| p.detach().copy()).collect();
    let grads: Vec<Tensor> = tch::no_grad(|| params.iter().map(|p| p.randn_like() * 1e-3).collect());
    let mut adam = crate::adam::Adam::new(&params, 1e-4);
    rows.push(VectorRow {
        work: "adam f32 over the nature-cnn (3.3M)",
        ms: timed(&mut || adam.step_grads(&mut params, &grads, None)),
    });
    rows
}
