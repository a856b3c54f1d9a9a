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
use crate::net::{with_torch_generator, QNet};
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
}

impl Nets {
    /// Online and target networks made by `build` on `device` (the target a copy of the
    /// online one), drawn with libtorch's generator seeded by `seed`, and an Adam of
    /// learning rate `lr`.
    pub fn new(device: Device, seed: Option<i64>, lr: f64, build: impl Fn(&nn::Path) -> QNet) -> Result<Nets, tch::TchError> {
        let (online_vs, online, target_vs, target) = with_torch_generator(seed, || {
            let online_vs = nn::VarStore::new(device);
            let online = build(&online_vs.root());
            let mut target_vs = nn::VarStore::new(device);
            let target = build(&target_vs.root());
            target_vs.copy(&online_vs).map(|_| (online_vs, online, target_vs, target))
        })?;
        let (names, params) = sorted_vars(&online_vs);
        let adam = Adam::new(&params, lr);
        Ok(Nets { online_vs, online, target_vs, target, names, params, adam })
    }

    /// One Double-DQN update on `b` ([`td_update`]): (TD loss, mean `Q(s, a)`).
    pub fn update(&mut self, b: &TensorBatch, gamma: f64) -> (f64, f64) {
        td_update(&self.online, &self.target, &mut self.params, &mut self.adam, b, gamma)
    }

    /// Moves the target network towards the online one by `tau` (1: a copy).
    pub fn sync_target(&mut self, tau: f64) {
        if tau >= 1.0 {
            // Both were built by one `build`, so their variables match.
            let _ = self.target_vs.copy(&self.online_vs);
        } else {
            let (_, mut target) = sorted_vars(&self.target_vs);
            tch::no_grad(|| {
                for (t, o) in target.iter_mut().zip(&self.params) {
                    let mixed = o * tau + &*t * (1.0 - tau);
                    t.copy_(&mixed);
                }
            });
        }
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

/// One Double-DQN update of `online` (whose variables are `params`, in Adam's order)
/// against `target`: MSE between `Q(s, a)` and the Double-DQN target, one Adam step.
/// Returns (TD loss, mean `Q(s, a)`). The learner trains with it, and the attacker's
/// `Q~_{t+1}` (SPEC section 6) is this same update applied to a copy of the learner.
pub fn td_update(online: &QNet, target: &QNet, params: &mut [Tensor], adam: &mut Adam, b: &TensorBatch, gamma: f64) -> (f64, f64) {
    let y = tch::no_grad(|| {
        let next_online = q_values(online, &b.next_obs, &b.next_info);
        let next_target = q_values(target, &b.next_obs, &b.next_info);
        double_dqn_target(&next_online, &next_target, &b.rewards, &b.dones, gamma)
    });
    let q = q_values(online, &b.obs, &b.info).gather(1, &b.actions, false).squeeze_dim(1);
    let loss = q.mse_loss(&y, tch::Reduction::Mean);
    loss.backward();
    adam.step(params);
    (loss.double_value(&[]), q.mean(Kind::Float).double_value(&[]))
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
