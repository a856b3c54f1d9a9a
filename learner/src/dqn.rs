//! The Double-DQN target (van Hasselt et al. 2016): the online network chooses the next
//! action, the target network values it,
//! `y = r + gamma * (1 - done) * Q_target(s', argmax_a Q_online(s', a))`.

use crate::adam::Adam;
use crate::net::QNet;
use tch::{Kind, Tensor};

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
