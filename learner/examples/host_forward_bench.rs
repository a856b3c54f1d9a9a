//! Times the built-in games' MLPs on one thread, median of many: the forward of a few rows
//! in libtorch (one forward of all rows) against [`learner::hostmlp`] (row by row), and one
//! f32 Double-DQN update of batch 32 through libtorch ([`learner::dqn::td_update`]) against
//! the host's gradients with the same Adam step ([`learner::dqn::Nets::update_on_host`]).
//! `cargo run --release --example host_forward_bench -p learner`
use learner::dqn::{td_update, Nets, TensorBatch};
use learner::hostmlp::{host_slices, HostMlp};
use learner::precision::Precision;
use learner::net::{with_torch_generator, Arch, QNet};
use tch::{nn, Device, Tensor};

fn median_us(reps: usize, f: impl FnMut()) -> f64 {
    learner::stepbench::median_ms(reps, f) * 1e3
}

fn main() {
    common::fpenv::flush_denormals();
    tch::set_num_threads(1);
    // (network, input shape, info length, actions, width): the learners' and the learned
    // attackers' (disk 8: 2 x 3 actions + 1 + 2 x 8 info, 9 actions) of catch and minatar-breakout.
    let nets = [
        ("catch learner", [1, 10, 5], 0, 3, 64),
        ("catch attacker", [1, 10, 5], 23, 9, 64),
        ("minatar-breakout learner", [4, 10, 10], 0, 3, 256),
        ("minatar-breakout attacker", [4, 10, 10], 23, 9, 256),
    ];
    println!("{:<28} {:>4} {:>14} {:>10} {:>8}", "network", "rows", "libtorch (us)", "host (us)", "ratio");
    for (name, shape, info_dim, actions, hidden) in nets {
        let vs = nn::VarStore::new(Device::Cpu);
        let q = with_torch_generator(Some(1), || QNet::with_info(&vs.root(), Arch::Mlp, shape, info_dim, actions, hidden));
        let host = HostMlp::of(&vs).expect("an MLP");
        let (_, params) = learner::agent::sorted_vars(&vs);
        let n_in: i64 = shape.iter().product();
        for rows in [1, 2, 4, 8] {
            let x: Vec<f32> = (0..rows * n_in).map(|i| (i % 7) as f32 / 7.0).collect();
            let info: Vec<f32> = (0..rows * info_dim).map(|i| (i % 5) as f32 / 5.0).collect();
            let xt = Tensor::from_slice(&x).view([rows, shape[0], shape[1], shape[2]]);
            let it = Tensor::from_slice(&info).view([rows, info_dim]);
            let torch = median_us(3000, || {
                let out = tch::no_grad(|| if info_dim > 0 { q.forward_info(&xt, &it) } else { q.forward(&xt) });
                std::hint::black_box(out.argmax(1, false).int64_value(&[0]));
            });
            let on_host = median_us(3000, || {
                // SAFETY: nothing writes the variables while the bench runs.
                let vars = unsafe { host_slices(&params) }.expect("CPU f32");
                for r in 0..rows as usize {
                    let xr = &x[r * n_in as usize..(r + 1) * n_in as usize];
                    let ir = &info[r * info_dim as usize..(r + 1) * info_dim as usize];
                    std::hint::black_box(learner::hostmlp::argmax(&host.forward(&vars, xr, ir).expect("lengths")));
                }
            });
            println!("{name:<28} {rows:>4} {torch:>14.1} {on_host:>10.1} {:>7.1}x", torch / on_host);
        }
    }
    println!();
    println!("{:<28} {:>8} {:>14} {:>10} {:>8}", "network (update, batch 32)", "weights", "libtorch (us)", "host (us)", "ratio");
    for (name, shape, info_dim, actions, hidden) in nets {
        let build = |p: &nn::Path| QNet::with_info(p, Arch::Mlp, shape, info_dim, actions, hidden);
        let mut a = Nets::new(Device::Cpu, Some(1), 1e-4, Precision::Fp32, build).expect("networks");
        let mut b = Nets::new(Device::Cpu, Some(1), 1e-4, Precision::Fp32, build).expect("networks");
        let n = 32i64;
        let n_in: i64 = shape.iter().product();
        let x = |k: i64| Tensor::from_slice(&(0..n * n_in).map(|i| ((i * 13 + k) % 7) as f32 / 7.0).collect::<Vec<_>>()).view([n, shape[0], shape[1], shape[2]]);
        let info = |k: i64| (info_dim > 0).then(|| Tensor::from_slice(&(0..n * info_dim).map(|i| ((i + k) % 5) as f32 / 5.0).collect::<Vec<_>>()).view([n, info_dim]));
        let batch = TensorBatch {
            obs: x(0),
            next_obs: x(3),
            actions: Tensor::from_slice(&(0..n).map(|r| r % actions).collect::<Vec<i64>>()).view([n, 1]),
            rewards: Tensor::from_slice(&(0..n).map(|r| (r % 3) as f32 - 1.0).collect::<Vec<_>>()),
            dones: Tensor::from_slice(&(0..n).map(|r| (r % 8 == 0) as u8 as f32).collect::<Vec<_>>()),
            info: info(1),
            next_info: info(2),
        };
        let torch = median_us(1000, || {
            std::hint::black_box(td_update(&a.online, &a.target, &mut a.params, &mut a.adam, &batch, 0.99));
        });
        let on_host = median_us(1000, || {
            std::hint::black_box(b.update_on_host(&batch, 0.99).expect("an MLP"));
        });
        println!("{name:<28} {:>8} {torch:>14.1} {on_host:>10.1} {:>7.1}x", a.n_params(), torch / on_host);
    }
}
