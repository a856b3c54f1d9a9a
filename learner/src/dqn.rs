//! The Double-DQN target (van Hasselt et al. 2016): the online network chooses the next
//! action, the target network values it,
//! `y = r + gamma * (1 - done) * Q_target(s', argmax_a Q_online(s', a))`.

//!
//! [`Nets`] is one Double/Dueling DQN's trainable state (online and target networks, the
//! online variables in sorted-name order, their Adam), and [`linear_schedule`] its
//! exploration schedule: the learner's agent and the learned attacker train through them
//! alike.

use crate::adam::Adam;
use crate::agent::sorted_vars;
use crate::hostmlp::{host_slices, HostBatch, HostMlp};
use crate::net::{with_torch_generator, QNet};
use crate::precision::Precision;
use tch::{nn, Device, Kind, Tensor};

/// A minibatch as tensors: inputs `[B, C, H, W]`, actions `[B, 1]` (int64), rewards and
/// done flags `[B]`; info vectors `[B, I]` for networks that take them (the attacker's).
pub struct TensorBatch {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub dones: Tensor,
    pub info: Option<Tensor>,
    pub next_info: Option<Tensor>,
}

impl TensorBatch {
    /// The batch on `device` (no copy where it already is).
    pub fn to_device(self, device: tch::Device) -> TensorBatch {
        let on = |t: Tensor| t.to_device(device);
        TensorBatch {
            obs: on(self.obs),
            next_obs: on(self.next_obs),
            actions: on(self.actions),
            rewards: on(self.rewards),
            dones: on(self.dones),
            info: self.info.map(on),
            next_info: self.next_info.map(on),
        }
    }
}

/// CleanRL's `linear_schedule`: from `start` to `end` over `duration` (steps, decisions),
/// then `end`.
pub fn linear_schedule(start: f64, end: f64, duration: f64, t: f64) -> f64 {
    if duration <= 0.0 {
        return end;
    }
    let slope = (end - start) / duration;
    (slope * t + start).max(end.min(start))
}

/// A minibatch's values on the host, rows end to end, for [`HostMlp::td_grads`]: copied
/// from a [`TensorBatch`], or made there by a caller whose rows are on the host already
/// ([`Nets::update_rows`]). Inputs scaled as [`ObsShape::input`](crate::agent::ObsShape::input)
/// scales them ([`crate::hostmlp::scale_into`]); info vectors empty for networks without
/// them.
#[derive(Default)]
pub struct HostRows {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub info: Vec<f32>,
    pub next_info: Vec<f32>,
    pub actions: Vec<i64>,
    pub rewards: Vec<f32>,
    pub dones: Vec<f32>,
}

impl HostRows {
    /// `b`'s values (no info: empty); `None` if a tensor will not convert.
    fn of(b: &TensorBatch) -> Option<HostRows> {
        let floats = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).ok();
        let info = |t: &Option<Tensor>| t.as_ref().map_or(Some(Vec::new()), floats);
        Some(HostRows {
            obs: floats(&b.obs)?,
            next_obs: floats(&b.next_obs)?,
            info: info(&b.info)?,
            next_info: info(&b.next_info)?,
            actions: Vec::<i64>::try_from(b.actions.flatten(0, -1)).ok()?,
            rewards: floats(&b.rewards)?,
            dones: floats(&b.dones)?,
        })
    }

    /// Empties every row, keeping the memory for the next batch.
    pub fn clear(&mut self) {
        for v in [&mut self.obs, &mut self.next_obs, &mut self.info, &mut self.next_info, &mut self.rewards, &mut self.dones] {
            v.clear();
        }
        self.actions.clear();
    }

    /// The rows as [`HostMlp::td_grads`] reads them.
    pub fn batch(&self) -> HostBatch<'_> {
        HostBatch {
            obs: &self.obs,
            next_obs: &self.next_obs,
            info: &self.info,
            next_info: &self.next_info,
            actions: &self.actions,
            rewards: &self.rewards,
            dones: &self.dones,
        }
    }
}

/// The most multiply-adds of one forward over a batch (weights times rows) for which an
/// MLP's f32 update runs on the host ([`Nets::update`]): below it libtorch's operator
/// overhead outweighs its faster matrix products. 50,000 weights at batch 32: catch's
/// learner (7,684 weights) and learned attacker (19,338) at batch 32 and its `Q~` at 64 are
/// below it, minatar-breakout's learner (169,476) is not.
pub const HOST_UPDATE_MACS: usize = 50_000 * 32;

/// The bf16 working copies of a mixed-precision [`Nets`] (see [`crate::precision`]).
struct Work {
    online_vs: nn::VarStore,
    online: QNet,
    target_vs: nn::VarStore,
    target: QNet,
    /// The online copy's variables, in the masters' order.
    params: Vec<Tensor>,
}

/// The trainable state of one Double/Dueling DQN.
pub struct Nets {
    pub online_vs: nn::VarStore,
    pub online: QNet,
    pub target_vs: nn::VarStore,
    pub target: QNet,
    /// The online variables' names, sorted: the order of snapshots, checkpoints and
    /// Adam's moments.
    pub names: Vec<String>,
    /// The online variables, in that order.
    pub params: Vec<Tensor>,
    pub adam: Adam,
    /// Present in bf16, absent in f32.
    work: Option<Work>,
    /// The online network's layout for one-row forwards on the host: an MLP on the CPU.
    host: Option<HostMlp>,
}

/// Why [`Nets::load_named`] refused a set of tensors.
#[derive(Debug, thiserror::Error)]
pub enum NamedError {
    /// A tensor the networks need is not among those given.
    #[error("no tensor {0}")]
    Missing(String),
    /// A tensor has another shape than the variable it would fill (another network).
    #[error("{key} has shape {got:?}, expected {want:?}")]
    Shape { key: String, got: Vec<i64>, want: Vec<i64> },
}

impl Nets {
    /// Online and target networks made by `build` on `device` (the target a copy of the
    /// online one), drawn with libtorch's generator seeded by `seed`, an Adam of learning
    /// rate `lr`, and, in bf16, working copies of both networks.
    ///
    /// Makes the calling thread, the one that will run the fused Adam pass, flush subnormal
    /// floats to zero ([`common::fpenv`]): Adam's moments otherwise collect there and slow
    /// each step several-fold in a long run. libtorch's worker threads made before keep
    /// their own setting; the processes set it in `main`, before any.
    pub fn new(
        device: Device,
        seed: Option<i64>,
        lr: f64,
        precision: Precision,
        build: impl Fn(&nn::Path) -> QNet,
    ) -> Result<Nets, tch::TchError> {
        common::fpenv::flush_denormals();
        // Every binary that makes networks comes here, so each holds MKL's dispatch hook.
        crate::mkl::link_hook();
        let pair = || -> Result<_, tch::TchError> {
            let online_vs = nn::VarStore::new(device);
            let online = build(&online_vs.root());
            let mut target_vs = nn::VarStore::new(device);
            let target = build(&target_vs.root());
            target_vs.copy(&online_vs)?;
            Ok((online_vs, online, target_vs, target))
        };
        let ((online_vs, online, target_vs, target), work) =
            with_torch_generator(seed, || -> Result<_, tch::TchError> {
                let masters = pair()?;
                // The copies' own initial weights are overwritten below.
                let work = match precision {
                    Precision::Fp32 => None,
                    Precision::Bf16 => {
                        let (mut online_vs, online, mut target_vs, target) = pair()?;
                        online_vs.bfloat16();
                        target_vs.bfloat16();
                        let (_, params) = sorted_vars(&online_vs);
                        Some(Work {
                            online_vs,
                            online,
                            target_vs,
                            target,
                            params,
                        })
                    }
                };
                Ok((masters, work))
            })?;
        let (names, params) = sorted_vars(&online_vs);
        let adam = Adam::new(&params, lr);
        let host = (device == Device::Cpu).then(|| HostMlp::of(&online_vs)).flatten();
        let mut nets = Nets {
            online_vs,
            online,
            target_vs,
            target,
            names,
            params,
            adam,
            work,
            host,
        };
        nets.refresh_work();
        Ok(nets)
    }

    /// `Q(x, ·)` of one observation (already scaled) with its info vector (empty without
    /// one) under the online network, computed on the host ([`crate::hostmlp`]); `None`
    /// where the network is not an MLP on the CPU (the caller goes through libtorch).
    pub fn host_q(&self, x: &[f32], info: &[f32]) -> Option<Vec<f32>> {
        let host = self.host.as_ref()?;
        // SAFETY: `&self` is held for the whole forward, and only `&mut self` methods
        // (the update, a load) write the online variables.
        host.forward(&unsafe { host_slices(&self.params) }?, x, info)
    }

    /// [`Nets::update`] in f32 with the gradients computed on the host
    /// ([`HostMlp::td_grads`]) and the same Adam step, for an f32 MLP on the CPU (what
    /// `update` does up to [`HOST_UPDATE_MACS`]); `None`, changing nothing, for any other
    /// network, or a batch that is not on the CPU, of the kinds and shapes
    /// [`TensorBatch`] names, with as many rows in each tensor.
    pub fn update_on_host(&mut self, b: &TensorBatch, gamma: f64) -> Option<(f64, f64)> {
        if self.work.is_some() || self.host.is_none() {
            return None;
        }
        let rows = *b.rewards.size().first()?;
        let is = |t: &Tensor, kind: Kind, dims: usize| {
            t.device() == Device::Cpu && t.kind() == kind && t.dim() == dims && t.size()[0] == rows
        };
        let shaped = is(&b.obs, Kind::Float, 4)
            && is(&b.next_obs, Kind::Float, 4)
            && is(&b.actions, Kind::Int64, 2)
            && b.actions.size()[1] == 1
            && is(&b.rewards, Kind::Float, 1)
            && is(&b.dones, Kind::Float, 1)
            && [&b.info, &b.next_info].iter().all(|i| i.as_ref().is_none_or(|t| is(t, Kind::Float, 2)));
        if !shaped {
            return None;
        }
        let rows = HostRows::of(b)?;
        self.update_rows(&rows.batch(), gamma)
    }

    /// Whether [`Nets::update`] runs a batch of `rows` rows on the host: an f32 MLP on the
    /// CPU (the only networks with a host layout) up to [`HOST_UPDATE_MACS`]. A caller whose rows are on the host already can then hand
    /// them to [`Nets::update_rows`] and make no tensors.
    pub fn updates_on_host(&self, rows: usize) -> bool {
        self.work.is_none() && self.host.is_some() && self.n_params() * rows <= HOST_UPDATE_MACS
    }

    /// [`Nets::update_on_host`] from rows already on the host: the same gradients and Adam
    /// step, so the same bits as the tensors of the same values. `None`, changing nothing,
    /// in bf16, for a network with no host layout or not on the CPU, or if a length does
    /// not fit.
    pub fn update_rows(&mut self, batch: &HostBatch, gamma: f64) -> Option<(f64, f64)> {
        if self.work.is_some() {
            return None;
        }
        let host = self.host.as_ref()?;
        let (_, target) = sorted_vars(&self.target_vs);
        // SAFETY: nothing writes either network's variables until the slices are dropped
        // at the end of this statement (`&mut self` is held, and the Adam step comes after).
        let (grads, loss, q) = unsafe {
            let (online, target) = (host_slices(&self.params)?, host_slices(&target)?);
            host.td_grads(&online, &target, batch, gamma)?
        };
        // SAFETY: each tensor views one gradient's memory, which outlives it (both are
        // dropped at the end of this function) and which nothing writes meanwhile; the Adam
        // step only reads the gradients.
        let grads: Vec<Tensor> = grads
            .iter()
            .zip(&self.params)
            .map(|(g, p)| unsafe { Tensor::from_blob(g.as_ptr() as *const u8, &p.size(), &[], Kind::Float, Device::Cpu) })
            .collect();
        self.adam.step_grads(&mut self.params, &grads, None);
        Some((loss, q))
    }

    /// The precision its updates run in.
    pub fn precision(&self) -> Precision {
        if self.work.is_some() { Precision::Bf16 } else { Precision::Fp32 }
    }

    /// Copies the f32 masters into the working copies: to be called after anything but
    /// [`Nets::update`] and [`Nets::sync_target`] wrote the masters (a load, a snapshot).
    pub fn refresh_work(&mut self) {
        if let Some(w) = &mut self.work {
            tch::no_grad(|| {
                for (dst, src) in w.params.iter_mut().zip(&self.params) {
                    dst.copy_(src);
                }
                let (_, mut wt) = sorted_vars(&w.target_vs);
                let (_, mt) = sorted_vars(&self.target_vs);
                for (dst, src) in wt.iter_mut().zip(&mt) {
                    dst.copy_(src);
                }
            });
        }
    }

    /// Loads flat weights (sorted-name order, as snapshots carry them) into the online
    /// network and, if `target` is given, flat weights into the target network; false,
    /// changing nothing, if a length differs.
    pub fn load_flat(&mut self, online: &[f32], target: Option<&[f32]>) -> bool {
        let n = self.n_params();
        if online.len() != n || target.is_some_and(|t| t.len() != n) {
            return false;
        }
        crate::agent::load_flat(&self.online_vs, online);
        if let Some(t) = target {
            crate::agent::load_flat(&self.target_vs, t);
        }
        self.refresh_work();
        true
    }

    /// One Double-DQN update on `b` (TD loss, mean `Q(s, a)`): [`td_update`] in the working
    /// precision, or, for a small f32 MLP, its gradients on the host with the same Adam
    /// step ([`Nets::update_on_host`], up to [`HOST_UPDATE_MACS`]).
    pub fn update(&mut self, b: &TensorBatch, gamma: f64) -> (f64, f64) {
        let rows = b.rewards.size().first().map_or(0, |&n| n.max(0) as usize);
        if self.work.is_none() && self.n_params() * rows <= HOST_UPDATE_MACS {
            if let Some(out) = self.update_on_host(b, gamma) {
                return out;
            }
        }
        match &mut self.work {
            None => td_update(
                &self.online,
                &self.target,
                &mut self.params,
                &mut self.adam,
                b,
                gamma,
            ),
            Some(w) => {
                let kind = Precision::Bf16.kind();
                let cnn = w.online.arch() == crate::net::Arch::NatureCnn;
                let input = |x: &Tensor| {
                    let x = x.to_kind(kind);
                    // Channels-last strides for the convolutions (the same logical NCHW tensor).
                    if cnn {
                        x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
                    } else {
                        x
                    }
                };
                let wb = TensorBatch {
                    obs: input(&b.obs),
                    next_obs: input(&b.next_obs),
                    actions: b.actions.shallow_clone(),
                    rewards: b.rewards.shallow_clone(),
                    dones: b.dones.shallow_clone(),
                    info: b.info.as_ref().map(|i| i.to_kind(kind)),
                    next_info: b.next_info.as_ref().map(|i| i.to_kind(kind)),
                };
                let (loss, q) = td_loss(&w.online, &w.target, &wb, gamma);
                let grads = Tensor::run_backward(&[&loss], &w.params, false, false);
                self.adam
                    .step_grads(&mut self.params, &grads, Some(&mut w.params));
                (
                    loss.double_value(&[]),
                    q.mean(Kind::Float).double_value(&[]),
                )
            }
        }
    }

    /// Moves the target network towards the online one by `tau` (1: a copy).
    pub fn sync_target(&mut self, tau: f64) {
        if tau >= 1.0 {
            // Both were built by one `build`, so their variables match.
            let _ = self.target_vs.copy(&self.online_vs);
            if let Some(w) = &mut self.work {
                let _ = w.target_vs.copy(&w.online_vs);
            }
        } else {
            let (_, mut target) = sorted_vars(&self.target_vs);
            tch::no_grad(|| {
                for (t, o) in target.iter_mut().zip(&self.params) {
                    let mixed = o * tau + &*t * (1.0 - tau);
                    t.copy_(&mixed);
                }
            });
            self.refresh_work();
        }
    }

    /// Host f32 copies of everything trained, by name: `online.<var>`, `target.<var>`,
    /// `adam_m.<var>`, `adam_v.<var>` (a checkpoint's tensors, openable on a CPU-only machine).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let (_, target) = sorted_vars(&self.target_vs);
        let mut named = Vec::with_capacity(4 * self.names.len());
        for (i, name) in self.names.iter().enumerate() {
            named.push((format!("online.{name}"), crate::device::host_f32(&self.params[i])));
            named.push((format!("target.{name}"), crate::device::host_f32(&target[i])));
            named.push((format!("adam_m.{name}"), crate::device::host_f32(&self.adam.m[i])));
            named.push((format!("adam_v.{name}"), crate::device::host_f32(&self.adam.v[i])));
        }
        named
    }

    /// Restores what [`Nets::named_tensors`] saved (Adam's step count is the caller's), then
    /// the working copies; `get` finds a tensor by name. Changes nothing if a tensor is missing
    /// or of another shape.
    pub fn load_named<'a>(&mut self, get: impl Fn(&str) -> Option<&'a Tensor>) -> Result<(), NamedError> {
        let (_, mut target) = sorted_vars(&self.target_vs);
        let mut found = Vec::with_capacity(4 * self.names.len());
        for (i, n) in self.names.iter().enumerate() {
            let dsts = [&self.params[i], &target[i], &self.adam.m[i], &self.adam.v[i]];
            for (dst, key) in dsts.into_iter().zip(["online", "target", "adam_m", "adam_v"].map(|k| format!("{k}.{n}"))) {
                let src = get(&key).ok_or_else(|| NamedError::Missing(key.clone()))?;
                if src.size() != dst.size() {
                    return Err(NamedError::Shape { key, got: src.size(), want: dst.size() });
                }
                found.push(src);
            }
        }
        let mut found = found.into_iter();
        tch::no_grad(|| {
            for i in 0..self.names.len() {
                for dst in [&mut self.params[i], &mut target[i], &mut self.adam.m[i], &mut self.adam.v[i]] {
                    dst.copy_(found.next().expect("one per destination"));
                }
            }
        });
        self.refresh_work();
        Ok(())
    }

    /// Number of weights of the online network.
    pub fn n_params(&self) -> usize {
        self.params.iter().map(|p| p.numel()).sum()
    }
}

fn q_values(net: &QNet, x: &Tensor, info: &Option<Tensor>) -> Tensor {
    match info {
        Some(i) => net.forward_info(x, i),
        None => net.forward(x),
    }
}

/// The Double-DQN loss of `online` against `target` on `b`, in f32 whatever the networks'
/// precision: (MSE between `Q(s, a)` and the target, `Q(s, a)`).
fn td_loss(online: &QNet, target: &QNet, b: &TensorBatch, gamma: f64) -> (Tensor, Tensor) {
    let y = tch::no_grad(|| {
        let next_online = q_values(online, &b.next_obs, &b.next_info).to_kind(Kind::Float);
        let next_target = q_values(target, &b.next_obs, &b.next_info).to_kind(Kind::Float);
        double_dqn_target(&next_online, &next_target, &b.rewards, &b.dones, gamma)
    });
    let q = q_values(online, &b.obs, &b.info)
        .to_kind(Kind::Float)
        .gather(1, &b.actions, false)
        .squeeze_dim(1);
    (q.mse_loss(&y, tch::Reduction::Mean), q)
}

/// One f32 Double-DQN update of `online` (whose variables are `params`, in Adam's order)
/// against `target`: MSE between `Q(s, a)` and the Double-DQN target, one Adam step.
/// Returns (TD loss, mean `Q(s, a)`). [`Nets::update`] runs it, or its bf16 form, for the
/// learner, the learned attacker and the attacker's `Q~` alike.
pub fn td_update(
    online: &QNet,
    target: &QNet,
    params: &mut [Tensor],
    adam: &mut Adam,
    b: &TensorBatch,
    gamma: f64,
) -> (f64, f64) {
    let (loss, q) = td_loss(online, target, b, gamma);
    // Fresh gradients, not accumulated into the parameters' `.grad`.
    let grads = Tensor::run_backward(&[&loss], params, false, false);
    adam.step_grads(params, &grads, None);
    (
        loss.double_value(&[]),
        q.mean(Kind::Float).double_value(&[]),
    )
}

/// Double-DQN targets `[B]` from next-state Q-values of both networks (`[B, A]`),
/// rewards and done flags (`[B]`).
pub fn double_dqn_target(online_next: &Tensor, target_next: &Tensor, rewards: &Tensor, dones: &Tensor, gamma: f64) -> Tensor {
    let best = online_next.argmax(1, true);
    let value = target_next.gather(1, &best, false).squeeze_dim(1);
    rewards + value * (1.0 - dones) * gamma
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Online and target MLPs (drawn apart), with an info vector of `info` inputs, and a
    /// batch of `n` rows with some terminal transitions.
    fn mlp_case(info: i64, seed: i64, n: i64) -> (nn::VarStore, QNet, nn::VarStore, QNet, TensorBatch) {
        let build = |s: i64| {
            let vs = nn::VarStore::new(Device::Cpu);
            let q = with_torch_generator(Some(s), || QNet::with_info(&vs.root(), crate::net::Arch::Mlp, [1, 6, 4], info, 5, 16));
            (vs, q)
        };
        let ((ovs, online), (tvs, target)) = (build(seed), build(seed + 100));
        let x = |k: i64| Tensor::from_slice(&(0..n * 24).map(|i| ((i * 31 + k) % 11) as f32 / 10.0).collect::<Vec<_>>()).view([n, 1, 6, 4]);
        let i = |k: i64| (info > 0).then(|| Tensor::from_slice(&(0..n * info).map(|i| ((i * 7 + k) % 9) as f32 / 4.0 - 1.0).collect::<Vec<_>>()).view([n, info]));
        let batch = TensorBatch {
            obs: x(0),
            next_obs: x(5),
            actions: Tensor::from_slice(&(0..n).map(|r| (r * 3) % 5).collect::<Vec<i64>>()).view([n, 1]),
            rewards: Tensor::from_slice(&(0..n).map(|r| [1.0f32, 0.0, -1.0][r as usize % 3]).collect::<Vec<_>>()),
            dones: Tensor::from_slice(&(0..n).map(|r| (r % 4 == 0) as u8 as f32).collect::<Vec<_>>()),
            info: i(1),
            next_info: i(2),
        };
        (ovs, online, tvs, target, batch)
    }

    #[test]
    fn host_gradients_are_libtorchs_within_rounding() {
        for (info, seed) in [(0, 1), (7, 2), (7, 3)] {
            let (ovs, online, tvs, target, b) = mlp_case(info, seed, 32);
            let (_, params) = sorted_vars(&ovs);
            let (loss, q) = td_loss(&online, &target, &b, 0.9);
            let want = Tensor::run_backward(&[&loss], &params, false, false);
            let host = HostMlp::of(&ovs).expect("an MLP");
            let floats = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            let rows = HostRows::of(&b).unwrap();
            let hb = rows.batch();
            let (_, tparams) = sorted_vars(&tvs);
            // SAFETY: nothing writes the variables in this test.
            let (grads, h_loss, h_q) = unsafe { host.td_grads(&host_slices(&params).unwrap(), &host_slices(&tparams).unwrap(), &hb, 0.9) }.unwrap();
            assert!((h_loss - loss.double_value(&[])).abs() <= 1e-5 * (1.0 + h_loss.abs()), "loss {h_loss} against {}", loss.double_value(&[]));
            assert!((h_q - q.mean(Kind::Float).double_value(&[])).abs() <= 1e-5);
            let mut nonzero = 0;
            for (k, (g, w)) in grads.iter().zip(&want).enumerate() {
                let w = floats(w);
                let scale = w.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
                let gap = g.iter().zip(&w).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(gap <= 1e-4 * scale, "info {info}: variable {k}: gap {gap} at scale {scale}");
                nonzero += w.iter().any(|&x| x != 0.0) as usize;
            }
            assert_eq!(nonzero, params.len(), "every variable gets a gradient");
        }
        // A batch that does not fit is refused, not read out of bounds.
        let (ovs, _, tvs, _, _) = mlp_case(0, 4, 2);
        let host = HostMlp::of(&ovs).unwrap();
        let (_, p) = sorted_vars(&ovs);
        let (_, t) = sorted_vars(&tvs);
        let x = vec![0f32; 48];
        let bad_action = HostBatch { obs: &x, next_obs: &x, info: &[], next_info: &[], actions: &[0, 5], rewards: &[0.0, 0.0], dones: &[0.0, 0.0] };
        // SAFETY: nothing writes the variables in this test.
        assert!(unsafe { host.td_grads(&host_slices(&p).unwrap(), &host_slices(&t).unwrap(), &bad_action, 0.9) }.is_none());
    }

    #[test]
    fn small_mlps_update_on_the_host_and_large_ones_through_libtorch() {
        let nets = |hidden: i64| {
            Nets::new(Device::Cpu, Some(1), 1e-3, Precision::Fp32, |p| QNet::new(p, crate::net::Arch::Mlp, [1, 6, 4], 5, hidden)).unwrap()
        };
        let rows = 32;
        let (_, _, _, _, b) = mlp_case(0, 1, rows as i64);
        assert!(nets(16).n_params() * rows <= HOST_UPDATE_MACS && nets(256).n_params() * rows > HOST_UPDATE_MACS);
        // Adam's first moment after one step is 0.1 g: it keeps the gradient's bits, which
        // tell the host's from libtorch's.
        let moments = |n: &Nets| -> Vec<u32> { n.adam.m.iter().flat_map(|m| Vec::<f32>::try_from(m.flatten(0, -1)).unwrap()).map(f32::to_bits).collect() };
        let by = |hidden: i64, how: &str| {
            let mut n = nets(hidden);
            match how {
                "update" => {
                    n.update(&b, 0.9);
                }
                "host" => {
                    n.update_on_host(&b, 0.9).expect("an f32 MLP on the CPU");
                }
                _ => {
                    td_update(&n.online, &n.target, &mut n.params, &mut n.adam, &b, 0.9);
                }
            }
            assert_eq!(n.adam.t, 1);
            moments(&n)
        };
        for hidden in [16, 256] {
            assert_ne!(by(hidden, "host"), by(hidden, "libtorch"), "width {hidden}: the two paths' gradients differ in their last bits");
        }
        assert_eq!(by(16, "update"), by(16, "host"), "a small MLP's update runs on the host");
        assert_eq!(by(256, "update"), by(256, "libtorch"), "a large one goes through libtorch");

        // What does not fit changes nothing: an info vector the network does not take, a
        // batch of another kind, a bf16 network, the Nature CNN.
        let untouched = |mut n: Nets, b: &TensorBatch, what: &str| {
            let before: Vec<Vec<f32>> = n.params.iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect();
            assert!(n.update_on_host(b, 0.9).is_none(), "{what}");
            let after: Vec<Vec<f32>> = n.params.iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect();
            assert_eq!((n.adam.t, before), (0, after), "{what}: left untouched");
        };
        let (_, _, _, _, with_info) = mlp_case(7, 1, rows as i64);
        untouched(nets(16), &with_info, "an info vector it does not take");
        let bytes = TensorBatch { obs: b.obs.to_kind(Kind::Uint8), ..mlp_case(0, 1, rows as i64).4 };
        untouched(nets(16), &bytes, "byte observations");
        let bf16 = Nets::new(Device::Cpu, Some(1), 1e-3, Precision::Bf16, |p| QNet::new(p, crate::net::Arch::Mlp, [1, 6, 4], 5, 16)).unwrap();
        untouched(bf16, &b, "a bf16 network");
        let cnn = Nets::new(Device::Cpu, Some(1), 1e-3, Precision::Fp32, |p| QNet::new(p, crate::net::Arch::NatureCnn, [4, 84, 84], 6, 0)).unwrap();
        untouched(cnn, &b, "the Nature CNN");
    }

    #[test]
    fn double_dqn_target_uses_the_online_argmax_and_the_target_value() {
        let online = Tensor::from_slice(&[1.0f32, 5.0, 2.0, 9.0, 0.0, 0.0]).view([2, 3]);
        let target = Tensor::from_slice(&[10.0f32, 20.0, 30.0, 4.0, 5.0, 6.0]).view([2, 3]);
        let r = Tensor::from_slice(&[1.0f32, -1.0]);
        let d = Tensor::from_slice(&[0.0f32, 1.0]);
        let y: Vec<f32> = double_dqn_target(&online, &target, &r, &d, 0.5).try_into().unwrap();
        // Row 0: online picks action 1, target values it 20 -> 1 + 0.5 * 20 = 11 (not the target's max 30).
        // Row 1: done -> the reward alone.
        assert_eq!(y, vec![11.0, -1.0]);
    }
}
