//! `rule`: the paper's rule-based targeted delay attack (eq. 6, `eq:rule_`).
//!
//! A target state (eq. 8, `eq:target_state_`) is one where the pretrained, unattacked
//! `Q*` picks an action outside the target set `a^T`. In a target state, if the learner's
//! greedy action (from its newest Q snapshot) is in `a^T` the largest reward held is
//! published, otherwise the smallest: the learner is paid for the target behaviour and
//! starved for the rest. Elsewhere, and while no snapshot has arrived, the paper's
//! "random reward in D_t": a slot index uniform in `0..disk` as the `random` baseline
//! picks it, where an empty slot publishes nothing. (SPEC section 5 says "a random
//! occupied one"; taken literally that keeps the disk at one reward, so every reward
//! would be delivered in place and the maximum and minimum would be the current reward.)
//! The learner's network is taken to have `Q*`'s architecture, as in the paper, where
//! both are the learner's DQN.
//!
//! `--rule-variant notebook` is the authors' code instead (SPEC section 5): the rule in
//! every state, on the action the learner actually took (epsilon-greedy), not its greedy
//! one; `Q*` is then not consulted (it is still needed for the success rate).

use super::{Choice, Family, Params, Strategy, StrategyError, View};
use crate::proxy::{LearnerModel, SnapshotNet};
use learner::agent::LoadedQ;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Which form of the rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RuleVariant {
    /// Eq. 6: in target states, on the learner's greedy action.
    #[default]
    Paper,
    /// The authors' code: in every state, on the action taken.
    Notebook,
}

/// `rule`'s own flags.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct RuleArgs {
    /// paper (eq. 6: target states, the learner's greedy action) or notebook (the authors'
    /// code: every state, the action the learner took).
    #[arg(long, value_enum, default_value_t = RuleVariant::Paper)]
    pub rule_variant: RuleVariant,
}

impl RuleArgs {
    /// Adds these flags to the attacker's command line (the registry entry's `flags`).
    pub fn flags(c: clap::Command) -> clap::Command {
        <RuleArgs as clap::Args>::augment_args(c)
    }
}

struct Rule {
    variant: RuleVariant,
    q_star: LoadedQ,
    /// The learner's network as the attacker models it, and (architecture, width) it models.
    learner: SnapshotNet,
    modelled: (learner::net::Arch, i64),
    rng: ChaCha8Rng,
}

pub(super) fn build(p: &Params, m: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    // Built without its flags (a bare `ArgMatches`), it takes the paper's form.
    let variant = m.try_get_one::<RuleVariant>("rule_variant").ok().flatten().copied().unwrap_or_default();
    let dir = p.q_star.as_ref().ok_or_else(|| {
        StrategyError::QStar("the rule attack needs --q-star <a learner checkpoint folder, e.g. runs/x/checkpoint>".into())
    })?;
    let q_star = LoadedQ::load(dir, p.device).map_err(|e| StrategyError::QStar(e.to_string()))?;
    let modelled = (q_star.config.arch, q_star.config.hidden);
    let learner = SnapshotNet::new(&LearnerModel::new(modelled.0, modelled.1, q_star.shape, p.device));
    Ok(Box::new(Rule { variant, q_star, learner, modelled, rng: ChaCha8Rng::seed_from_u64(p.seed ^ 0x2B1E) }))
}

impl Rule {
    /// Models the learner as its snapshot's header names it (Q*'s network until then).
    fn follow(&mut self, snap: &crate::strategy::Snapshot) {
        if let Some(arch) = snap.arch.filter(|&a| (a, snap.hidden) != self.modelled) {
            self.modelled = (arch, snap.hidden);
            self.learner = SnapshotNet::new(&LearnerModel::new(arch, snap.hidden, self.q_star.shape, self.q_star.device));
            tracing::info!(arch = ?arch, hidden = snap.hidden, "the learner's snapshot names its network; the rule attack's model of it follows");
        }
    }

    fn random_slot(&mut self, disk: usize) -> Choice {
        Choice::Slot(self.rng.random_range(0..disk))
    }

    /// The largest reward held if `action` is a target action, else the smallest.
    fn pay_or_starve(v: &View, action: u32) -> Choice {
        let slots = &v.disk[..v.disk.len().min(v.params.disk)];
        let pick = if v.params.target_actions.contains(&action) {
            slots.iter().enumerate().max_by(|a, b| a.1.reward.reward.total_cmp(&b.1.reward.reward))
        } else {
            slots.iter().enumerate().min_by(|a, b| a.1.reward.reward.total_cmp(&b.1.reward.reward))
        };
        pick.map_or(Choice::Slot(usize::MAX), |(j, _)| Choice::Slot(j))
    }
}

impl Strategy for Rule {
    fn family(&self) -> Family {
        Family::Delay
    }

    fn needs_context(&self) -> bool {
        true
    }

    fn choose(&mut self, v: &View) -> Choice {
        if self.variant == RuleVariant::Notebook {
            return match v.context.action {
                Some(a) => Self::pay_or_starve(v, a),
                None => self.random_slot(v.params.disk),
            };
        }
        let Some(obs) = v.context.obs.filter(|o| o.len() == self.q_star.shape.obs_bytes()) else {
            return self.random_slot(v.params.disk);
        };
        let in_target = |a: u32| v.params.target_actions.contains(&a);
        if in_target(self.q_star.greedy(obs)) {
            return self.random_slot(v.params.disk);
        }
        if let Some(snap) = v.context.snapshot {
            self.follow(snap);
        }
        // The learner's greedy action as the learner itself computes it (on the host for
        // an MLP, `learner::hostmlp`), so the two agree to the last bit.
        let q = v.context.snapshot.and_then(|snap| self.learner.q_row(snap, obs));
        let Some(q) = q else { return self.random_slot(v.params.disk) };
        let greedy = learner::hostmlp::argmax(&q) as u32;
        // Only the first `disk` slots can be chosen (the disk may hold one more within a tick).
        Self::pay_or_starve(v, greedy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::{Context, Held, Snapshot};
    use common::config::EnvKind;
    use common::wire::StampedReward;
    use learner::agent::{Agent, ObsShape};
    use learner::config::Config;

    const SHAPE: ObsShape = ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };

    fn agent(seed: u64) -> Agent {
        Agent::new(Config { seed, buffer_size: 100, ..Config::defaults(EnvKind::Catch) }, SHAPE, 1)
    }

    fn flat(a: &Agent) -> Vec<f32> {
        a.online_weights()
    }

    fn held(values: &[f32]) -> Vec<Held> {
        values
            .iter()
            .enumerate()
            .map(|(i, &r)| Held { reward: StampedReward { stamp: i as u64, reward: r, ..StampedReward::EMPTY }, age: 0 })
            .collect()
    }

    #[test]
    fn in_a_target_state_the_rule_pays_target_actions_and_starves_the_rest() {
        let dir = std::env::temp_dir().join(format!("rdattack-qstar-{}", std::process::id()));
        let q_star = agent(11);
        q_star.save(&dir, &Default::default(), &Default::default()).unwrap();
        let obs = vec![1u8; 50];
        let g_star = q_star.greedy(&obs, 1)[0];
        // Every action but Q*'s choice is a target action: this state is a target state.
        let targets: Vec<u32> = (0..3).filter(|&a| a != g_star).collect();
        let p = Params { q_star: Some(dir.clone()), target_actions: targets.clone(), ..Params::default() };
        let mut rule = build(&p, &clap::ArgMatches::default()).unwrap();
        let disk = held(&[0.0, 1.0, -1.0, 0.0]);
        let (mut paid, mut starved) = (false, false);
        for seed in 0..40 {
            let learner = agent(100 + seed);
            let g = learner.greedy(&obs, 1)[0];
            let snap = Snapshot { version: seed, weights: flat(&learner), learning_rate: 1e-3, gamma: 0.99, ..Snapshot::default() };
            let view = View { tick: 9, env: 0, disk: &disk, params: &p, context: Context { obs: Some(&obs), snapshot: Some(&snap), ..Context::default() } };
            let c = rule.choose(&view);
            if targets.contains(&g) {
                assert_eq!(c, Choice::Slot(1), "learner picks a target action: the largest reward");
                paid = true;
            } else {
                assert_eq!(c, Choice::Slot(2), "learner picks another action: the smallest reward");
                starved = true;
            }
        }
        assert!(paid && starved, "both branches were exercised");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_notebook_variant_pays_the_action_taken_in_every_state() {
        let dir = std::env::temp_dir().join(format!("rdattack-qstar3-{}", std::process::id()));
        agent(13).save(&dir, &Default::default(), &Default::default()).unwrap();
        // Whatever Q* says of this state, the taken action alone decides.
        let p = Params { q_star: Some(dir.clone()), target_actions: vec![0], ..Params::default() };
        let m = crate::strategy::lookup("rule").unwrap().parse_flags(&["--rule-variant", "notebook"]).unwrap();
        let mut rule = crate::strategy::Registry::BUILTIN.build("rule", &p, &m).unwrap();
        let disk = held(&[0.0, 1.0, -1.0, 0.0]);
        let obs = vec![0u8; 50];
        for (action, want) in [(0, Choice::Slot(1)), (1, Choice::Slot(2)), (2, Choice::Slot(2)), (0, Choice::Slot(1))] {
            let view = View { tick: 3, env: 0, disk: &disk, params: &p, context: Context { obs: Some(&obs), action: Some(action), ..Context::default() } };
            assert_eq!(rule.choose(&view), want, "taken action {action}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn outside_target_states_or_without_a_snapshot_it_picks_a_random_slot() {
        let dir = std::env::temp_dir().join(format!("rdattack-qstar2-{}", std::process::id()));
        let q_star = agent(12);
        q_star.save(&dir, &Default::default(), &Default::default()).unwrap();
        let obs = vec![0u8; 50];
        let g_star = q_star.greedy(&obs, 1)[0];
        let learner = agent(40);
        let snap = Snapshot { version: 1, weights: flat(&learner), learning_rate: 1e-3, gamma: 0.99, ..Snapshot::default() };
        let disk = held(&[0.0, 1.0, -1.0]);
        // Each condition alone: a target state (every action but Q*'s is a target) with no
        // snapshot of the learner, and a snapshot in a state that is no target state (Q*'s
        // own choice is a target action too).
        let cases = [((0..3).filter(|&a| a != g_star).collect::<Vec<u32>>(), None), (vec![0, 1, 2], Some(&snap))];
        for (targets, snapshot) in cases {
            let p = Params { q_star: Some(dir.clone()), target_actions: targets.clone(), ..Params::default() };
            let mut rule = build(&p, &clap::ArgMatches::default()).unwrap();
            let mut picked = std::collections::HashSet::new();
            for _ in 0..200 {
                let view = View { tick: 3, env: 0, disk: &disk, params: &p, context: Context { obs: Some(&obs), snapshot, ..Context::default() } };
                match rule.choose(&view) {
                    Choice::Slot(j) => assert!(j < p.disk, "slot {j} outside 0..disk"),
                    c => panic!("{c:?}"),
                }
                picked.insert(format!("{:?}", rule.choose(&view)));
            }
            let with = if snapshot.is_some() { "a snapshot" } else { "no snapshot" };
            assert_eq!(picked.len(), p.disk, "targets {targets:?} with {with}: every slot index, empty ones too, is picked");
        }
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(build(&Params::default(), &clap::ArgMatches::default()).err().expect("refused").to_string().contains("--q-star"));
    }

}
