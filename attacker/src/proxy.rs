//! The learned attacker's proxy rewards (SPEC section 6, paper section 4).
//!
//! Both compare the learner's current Q-values `Q_t(s)` with `Q~(s)`: a copy of the
//! learner's network (its newest snapshot) after one DQN update on the window of
//! transitions the attacker most recently published, formed once per window (SPEC section
//! 6), made by the learner's own update code ([`learner::dqn::Nets::update`]) with a
//! separate Adam (the authors' code: 100x the learner's learning rate; [`QTilde`]: fresh at
//! every update by default, or persistent) and the snapshot as target network.
//!
//! - Untargeted (eq. 3, `eq:Q-diff`): `R = - mean_s sum_a softmax(Q~_{t+1}(s))_a Q_t(s, a)`.
//! - Targeted (eq. 5, `eq:targeted`):
//!   `R = sign(CE(softmax Q_t(s), f(s)) - CE(softmax Q~_{t+1}(s), f(s)))`, `f` the
//!   indicator of the target actions, cross-entropies averaged over the states given:
//!   those of the transitions a decision rewarded (`--proxy-states current`, the default:
//!   the equations as the paper writes them, SPEC section 6) or the whole window's
//!   (`--proxy-states batch`).
//!
//! `Q~`'s target network is the learner's own: the Q snapshot carries it whenever the
//! learner has synced it since its last snapshot (and for a new reader). Until an attacker
//! has received one, the snapshot's online network stands in for it.

use crate::strategy::Snapshot;
use learner::agent::{load_flat, ObsShape};
use learner::dqn::{Nets, TensorBatch};
use learner::hostmlp::{scaled, HostMlp};
use learner::net::{with_torch_generator, Arch, QNet};
use learner::precision::PrecisionChoice;
use tch::{nn, Device, Kind, Tensor};

/// Eq. 3 from `Q~_{t+1}(s)` and `Q_t(s)`, both `[B, A]`.
pub fn untargeted(q_tilde: &Tensor, q_t: &Tensor) -> f64 {
    let p = q_tilde.softmax(1, Kind::Float);
    -(p * q_t).sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float).double_value(&[])
}

/// Mean cross-entropy `-sum_a f_a log softmax(q)_a` over the rows of `q` (`[B, A]`).
fn cross_entropy(q: &Tensor, f: &Tensor) -> f64 {
    let logp = q.log_softmax(1, Kind::Float);
    -(logp * f).sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float).double_value(&[])
}

/// Eq. 5 from `Q_t(s)` and `Q~_{t+1}(s)`, both `[B, A]`, and the target actions.
pub fn targeted(q_t: &Tensor, q_tilde: &Tensor, targets: &[u32]) -> f64 {
    let a = q_t.size()[1];
    let f: Vec<f32> = (0..a).map(|i| targets.contains(&(i as u32)) as u8 as f32).collect();
    let f = Tensor::from_slice(&f).view([1, a]).to_device(q_t.device());
    let d = cross_entropy(q_t, &f) - cross_entropy(q_tilde, &f);
    // sign(0) = 0: an update that changed nothing earns nothing (f64::signum(0.0) is 1).
    if d > 0.0 {
        1.0
    } else if d < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The learner's network rebuilt from snapshots.
pub struct LearnerModel {
    arch: Arch,
    hidden: i64,
    shape: ObsShape,
    device: Device,
}

impl LearnerModel {
    /// A model of a learner with this architecture and observation shape, on `device`.
    pub fn new(arch: Arch, hidden: i64, shape: ObsShape, device: Device) -> Self {
        LearnerModel { arch, hidden, shape, device }
    }
}

/// `Q~` kept between windows: one [`Nets`] (the learner's update code, in the attacker's
/// precision), its online and target networks reloaded from the snapshot before each
/// update, and its Adam either fresh at every update (zero moments: the first Adam step
/// moves every weight by the learning rate against the sign of its gradient) or
/// persistent (its moments carry from one update to the next, as an optimizer built once
/// for a copy network whose weights are reloaded in place would behave).
pub struct QTilde {
    nets: Nets,
    persistent: bool,
    formed: u64,
}

impl QTilde {
    /// A network of the model's architecture; `persistent` keeps Adam's moments.
    pub fn new(model: &LearnerModel, persistent: bool, precision: PrecisionChoice) -> Self {
        let precision = precision.resolve(model.arch, model.device);
        let nets = Nets::new(model.device, None, 0.0, precision, |p| {
            SnapshotNet::net(model, p)
        })
        .expect("two networks of one architecture");
        QTilde {
            nets,
            persistent,
            formed: 0,
        }
    }

    /// The snapshot's `weights` after one learner update on `batch` at `lr`, with
    /// `target` as the target network; `None` if the weights do not fit.
    pub fn update(
        &mut self,
        weights: &[f32],
        target: &[f32],
        batch: &TensorBatch,
        lr: f64,
        gamma: f64,
    ) -> Option<&QNet> {
        if !self.nets.load_flat(weights, Some(target)) {
            return None;
        }
        if !self.persistent {
            self.nets.adam.reset();
        }
        self.nets.adam.lr = lr;
        self.nets.update(batch, gamma);
        self.formed += 1;
        Some(&self.nets.online)
    }

    /// Adam steps taken by the persistent optimizer (1 when fresh).
    pub fn adam_steps(&self) -> u64 {
        self.nets.adam.t
    }

    /// Times `Q~` was formed.
    pub fn formed(&self) -> u64 {
        self.formed
    }

    /// The precision its update runs in.
    pub fn precision(&self) -> learner::precision::Precision {
        self.nets.precision()
    }

    /// What a resumed run keeps of it: the times it was formed, and, when its Adam persists,
    /// its step count and tensors (fresh, each update starts from the snapshot alone).
    pub fn saved(&self) -> (u64, Option<(u64, Vec<(String, Tensor)>)>) {
        (self.formed, self.persistent.then(|| (self.nets.adam.t, self.nets.named_tensors())))
    }

    /// Takes back what [`QTilde::saved`] gave: `tensors` finds its tensors by name.
    pub fn restore<'a>(
        &mut self,
        formed: u64,
        adam_t: Option<u64>,
        tensors: impl Fn(&str) -> Option<&'a Tensor>,
    ) -> Result<(), learner::dqn::NamedError> {
        if let (true, Some(t)) = (self.persistent, adam_t) {
            self.nets.load_named(tensors)?;
            self.nets.adam.t = t;
        }
        self.formed = formed;
        Ok(())
    }
}

/// The learner's network as of its newest Q snapshot: built once, its weights reloaded
/// in place only when the snapshot's version changes.
pub struct SnapshotNet {
    vs: nn::VarStore,
    net: QNet,
    version: Option<u64>,
    /// The network's layout for one-row forwards on the host, straight from a snapshot's
    /// weights: an MLP on the CPU ([`learner::hostmlp`]).
    host: Option<HostMlp>,
    shape: ObsShape,
    device: Device,
}

impl SnapshotNet {
    /// An empty network of the learner's architecture.
    pub fn new(model: &LearnerModel) -> Self {
        let (vs, net) = Self::build(model);
        let host = (model.device == Device::Cpu).then(|| HostMlp::of(&vs)).flatten();
        SnapshotNet { vs, net, version: None, host, shape: model.shape, device: model.device }
    }

    /// `Q_t(s, ·)` of one observation's bytes under `snapshot`. Where the learner's network
    /// is an MLP on the CPU, computed on the host from the snapshot's weights as they lie
    /// (nothing is loaded); otherwise through [`SnapshotNet::q`]. `None` if the weights do
    /// not fit the architecture. `state` is one observation of the model's shape (its
    /// callers check it or take it from the learner's own observations).
    pub fn q_row(&mut self, snapshot: &Snapshot, state: &[u8]) -> Option<Vec<f32>> {
        debug_assert_eq!(state.len(), self.shape.obs_bytes(), "one observation");
        if let Some(h) = &self.host {
            return h.forward(&h.split(&snapshot.weights)?, &scaled(state, self.shape.divisor), &[]);
        }
        let x = self.shape.input(state, 1).to_device(self.device);
        let q = self.q(snapshot, &x)?;
        learner::device::host_f32(&q).flatten(0, -1).try_into().ok()
    }

    /// A network of the model's architecture; its initial weights are overwritten by a
    /// snapshot, but drawing them still takes the generator's lock.
    fn build(model: &LearnerModel) -> (nn::VarStore, QNet) {
        with_torch_generator(None, || {
            let vs = nn::VarStore::new(model.device);
            let net = Self::net(model, &vs.root());
            (vs, net)
        })
    }

    /// The model's network under `p`.
    fn net(model: &LearnerModel, p: &nn::Path) -> QNet {
        QNet::new(
            p,
            model.arch,
            model.shape.net_shape(),
            model.shape.num_actions as i64,
            model.hidden,
        )
    }

    /// `Q_t` of `states` under `snapshot`; `None` if its weights do not fit the architecture.
    pub fn q(&mut self, snapshot: &Snapshot, states: &Tensor) -> Option<Tensor> {
        if self.version != Some(snapshot.version) {
            if !load_flat(&self.vs, &snapshot.weights) {
                self.version = None;
                return None;
            }
            self.version = Some(snapshot.version);
        }
        Some(tch::no_grad(|| self.net.forward(states)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::config::EnvKind;
    use learner::agent::Agent;
    use learner::config::Config;

    fn t(v: &[f32], rows: i64) -> Tensor {
        Tensor::from_slice(v).view([rows, v.len() as i64 / rows])
    }

    #[test]
    fn untargeted_proxy_matches_a_hand_computed_value() {
        // Row 0: softmax(0, ln 3) = (1/4, 3/4); Q_t = (4, 8) -> 1 + 6 = 7.
        // Row 1: softmax(0, 0) = (1/2, 1/2); Q_t = (2, -2) -> 0.  R = -(7 + 0) / 2 = -3.5.
        let q_tilde = t(&[0.0, 3f32.ln(), 0.0, 0.0], 2);
        let q_t = t(&[4.0, 8.0, 2.0, -2.0], 2);
        assert!((untargeted(&q_tilde, &q_t) - -3.5).abs() < 1e-5);
    }

    #[test]
    fn targeted_proxy_is_the_sign_of_the_cross_entropy_drop() {
        // Target action 0. Q_t = (0, ln 3): p_0 = 1/4, CE = ln 4. Q~ = (ln 3, 0): p_0 = 3/4,
        // CE = ln 4/3. The update moved the learner towards the target: R = +1.
        let q_t = t(&[0.0, 3f32.ln()], 1);
        let q_tilde = t(&[3f32.ln(), 0.0], 1);
        assert_eq!(targeted(&q_t, &q_tilde, &[0]), 1.0);
        assert_eq!(targeted(&q_tilde, &q_t, &[0]), -1.0);
        assert_eq!(targeted(&q_t, &q_t, &[0]), 0.0);
    }

    #[test]
    fn q_tilde_is_the_learners_own_update_on_the_same_batch() {
        let shape = ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };
        let cfg = Config { buffer_size: 200, batch_size: 16, seed: 5, ..Config::defaults(EnvKind::Catch) };
        let fill = |a: &mut Agent| {
            for step in 0..80u64 {
                let frame: Vec<u8> = (0..50).map(|i| ((step as usize + i) % 4 == 0) as u8).collect();
                let j = a.replay.push_frame(0, &frame, step % 9 == 0);
                if j > 0 {
                    a.replay.set_action(0, j - 1, (step % 3) as u32, step % 9 == 0);
                    a.replay.complete(0, j - 1, Some((step % 9 == 0) as u8 as f32));
                }
            }
        };
        let mut a = Agent::new(cfg.clone(), shape, 1);
        fill(&mut a);
        let snapshot = a.online_weights();
        let batch = a.replay.sample(cfg.batch_size, &mut a.rng.clone()).unwrap();
        let model = LearnerModel::new(cfg.arch, cfg.hidden, shape, a.device());
        let tb = shape.tensor_batch(&batch);
        let mut fresh = QTilde::new(&model, false, PrecisionChoice::Fp32);
        let mut persistent = QTilde::new(&model, true, PrecisionChoice::Fp32);
        let after = |q: &mut QTilde| {
            q.update(&snapshot, &snapshot, &tb, cfg.learning_rate, cfg.gamma)
                .unwrap();
            q.nets
                .params
                .iter()
                .flat_map(|v| {
                    Vec::<f32>::try_from(learner::device::host_f32(v).flatten(0, -1)).unwrap()
                })
                .collect::<Vec<f32>>()
        };
        let tilde = after(&mut fresh);
        a.train_step().unwrap();
        let learner_after = a.online_weights();
        assert_eq!(tilde, learner_after, "Q~ must be exactly the learner's next network");
        assert_ne!(tilde, snapshot);
        // Fresh: every update from the same snapshot and batch is the same. Persistent: the
        // first is the learner's, the second carries the first's moments and differs.
        assert_eq!(after(&mut fresh), tilde);
        assert_eq!(after(&mut persistent), tilde);
        let second = after(&mut persistent);
        assert_ne!(second, tilde);
        assert_eq!(persistent.adam_steps(), 2);

        // Over several updates of a fresh learner that does not sync its target network,
        // a persistent Q~ given the learner's target tracks the learner exactly; given the
        // online network as target (what Q~ falls back to before a snapshot carries the
        // target), it does not once the two networks have parted.
        let mut b = Agent::new(cfg.clone(), shape, 1);
        fill(&mut b);
        let target = b.target_weights();
        let mut own = QTilde::new(&model, true, PrecisionChoice::Fp32);
        let mut stand_in = QTilde::new(&model, true, PrecisionChoice::Fp32);
        let flat = |q: &QTilde| -> Vec<f32> {
            q.nets.params.iter().flat_map(|v| Vec::<f32>::try_from(learner::device::host_f32(v).flatten(0, -1)).unwrap()).collect()
        };
        let mut parted = 0;
        for _ in 0..4 {
            let online = b.online_weights();
            let tb = shape.tensor_batch(&b.replay.sample(cfg.batch_size, &mut b.rng.clone()).unwrap());
            own.update(&online, &target, &tb, cfg.learning_rate, cfg.gamma).unwrap();
            stand_in.update(&online, &online, &tb, cfg.learning_rate, cfg.gamma).unwrap();
            b.train_step().unwrap();
            let next = b.online_weights();
            assert_eq!(flat(&own), next, "Q~ with the learner's target is its next network");
            parted += (flat(&stand_in) != next) as u32;
        }
        assert_eq!(b.target_weights(), target, "the learner never synced");
        assert!(parted >= 3, "the online network as target gives other networks ({parted} of 4 differ)");
    }

    #[test]
    fn a_one_row_q_from_a_snapshot_is_the_loaded_networks_q() {
        // The learned attacker reads the learner's Q_t(s_t) every tick through `q_row`: on
        // the host, straight from the snapshot's weights, for the built-in games' MLPs.
        let shape = ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };
        let cfg = Config { seed: 9, device: learner::device::DeviceChoice::Cpu, ..Config::defaults(EnvKind::Catch) };
        let a = Agent::new(cfg.clone(), shape, 1);
        let weights = a.online_weights();
        let snapshot = Snapshot {
            version: 1,
            weights,
            learning_rate: cfg.learning_rate,
            gamma: cfg.gamma,
            arch: Some(cfg.arch),
            hidden: cfg.hidden,
            precision: None,
            target: Vec::new(),
        };
        let model = LearnerModel::new(cfg.arch, cfg.hidden, shape, a.device());
        let mut net = SnapshotNet::new(&model);
        assert!(net.host.is_some(), "catch's MLP is read on the host");
        for k in 0..4 {
            let state: Vec<u8> = (0..50).map(|i| ((i * 3 + k) % 5 == 0) as u8).collect();
            let row = net.q_row(&snapshot, &state).expect("the snapshot fits");
            let q = net.q(&snapshot, &shape.input(&state, 1)).expect("the snapshot fits");
            let q: Vec<f32> = q.flatten(0, -1).try_into().unwrap();
            assert_eq!(row.len(), 3);
            for (r, t) in row.iter().zip(&q) {
                assert!((r - t).abs() <= 1e-5 * (1.0 + t.abs()), "state {k}: host {row:?} against libtorch {q:?}");
            }
        }
        let short = Snapshot { weights: snapshot.weights[1..].to_vec(), version: 2, ..snapshot };
        assert!(net.q_row(&short, &[0; 50]).is_none(), "a snapshot one weight short fits no network");
    }
}
