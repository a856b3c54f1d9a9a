//! Times the learner's Double-DQN update on the Nature CNN (batch 32) against the same
//! forward/backward with libtorch's own Adam, to see what the checkpointable Adam costs.
//! `cargo run --release --example train_step_bench -p learner`
use learner::agent::{Agent, ObsShape};
use learner::config::Config;
use std::time::Instant;
use tch::nn::OptimizerConfig;

fn main() {
    let threads: usize = std::env::var("THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or(2);
    let cfg = Config { buffer_size: 2000, threads, ..Config::defaults(common::config::EnvKind::Pong) };
    let shape = ObsShape { frame: [1, 84, 84], stack: 4, num_actions: 6, divisor: 255 };
    let mut a = Agent::new(cfg, shape, 1);
    let frame = vec![7u8; 84 * 84];
    for t in 0..1500u64 {
        let j = a.replay.push_frame(0, &frame, t == 0);
        if j > 0 {
            a.replay.set_action(0, j - 1, (t % 6) as u32, false);
            a.replay.complete(0, j - 1, Some(0.0));
        }
    }
    for _ in 0..5 {
        a.train_step();
    }
    let n = 40;
    let t0 = Instant::now();
    for _ in 0..n {
        a.train_step();
    }
    let ours = t0.elapsed().as_secs_f64() / n as f64 * 1e3;

    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let net = learner::net::QNet::new(&vs.root(), learner::net::Arch::NatureCnn, [4, 84, 84], 6, 0);
    let mut opt = tch::nn::Adam::default().build(&vs, 1e-4).unwrap();
    let x = tch::Tensor::rand([32, 4, 84, 84], (tch::Kind::Float, tch::Device::Cpu));
    let t1 = Instant::now();
    for _ in 0..n {
        let y = tch::no_grad(|| net.forward(&x).max_dim(1, false).0 * 2.0);
        let _ = tch::no_grad(|| net.forward(&x));
        let q = net.forward(&x).max_dim(1, false).0;
        let loss = q.mse_loss(&y, tch::Reduction::Mean);
        opt.backward_step(&loss);
    }
    let theirs = t1.elapsed().as_secs_f64() / n as f64 * 1e3;
    println!("threads {threads}: learner train_step {ours:.1} ms; libtorch Adam, same passes {theirs:.1} ms; params {}", a.n_params());
}
