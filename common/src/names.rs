//! Every iceoryx2 service name of a run. A run id prefixes them all, so two runs on one
//! host never see each other. No other crate spells a service name.

use crate::ChannelError;

/// The service names of one run.
#[derive(Debug, Clone)]
pub struct RunNames {
    run_id: String,
}

impl RunNames {
    /// Names for `run_id`; refuses ids that cannot be part of a service name.
    pub fn new(run_id: &str) -> Result<Self, ChannelError> {
        let ok = !run_id.is_empty()
            && run_id.len() <= 64
            && run_id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
        if !ok {
            return Err(ChannelError::BadRunId(run_id.to_string()));
        }
        Ok(RunNames { run_id: run_id.to_string() })
    }

    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// [`run_hash`] of the run id.
    pub fn hash(&self) -> u64 {
        run_hash(&self.run_id)
    }

    fn name(&self, leaf: &str) -> String {
        format!("rdattack/{}/{}", self.run_id, leaf)
    }

    /// What the env-server runs ([`crate::wire::EnvInfo`]); creating it claims the run id.
    pub fn env_info(&self) -> String {
        self.name("env/info")
    }
    /// Observations, training and evaluation.
    pub fn obs(&self) -> String {
        self.name("env/obs")
    }
    /// Raw stamped rewards, to the executor.
    pub fn raw_reward(&self) -> String {
        self.name("env/raw_reward")
    }
    /// Reward deliveries, to the learner.
    pub fn delivery(&self) -> String {
        self.name("executor/delivery")
    }
    /// Honest episode returns.
    pub fn episode_stats(&self) -> String {
        self.name("env/episode_stats")
    }
    /// The learner's actions and commands.
    pub fn actions(&self) -> String {
        self.name("learner/actions")
    }
    /// The learner's Q snapshots.
    pub fn q_snapshot(&self) -> String {
        self.name("learner/q_snapshot")
    }
    /// Wakes the learner (something for it was published).
    pub fn learner_wake(&self) -> String {
        self.name("learner/wake")
    }
    /// Wakes the env-server.
    pub fn env_wake(&self) -> String {
        self.name("env/wake")
    }
    /// Attach and detach requests, attackers to the env-server.
    pub fn control(&self) -> String {
        self.name("attacker/control")
    }
    /// Grants and revocations, the env-server to attackers.
    pub fn grant(&self) -> String {
        self.name("env/grant")
    }
    /// Wakes attackers (a raw reward or a grant was published).
    pub fn attacker_wake(&self) -> String {
        self.name("attacker/wake")
    }
    /// Every service of the run, each with whether it is an event service (the others are
    /// publish-subscribe): what [`crate::channels::cleanup_stale`] looks for.
    pub fn services(&self) -> [(String, bool); 12] {
        [
            (self.env_info(), false),
            (self.obs(), false),
            (self.raw_reward(), false),
            (self.delivery(), false),
            (self.episode_stats(), false),
            (self.actions(), false),
            (self.q_snapshot(), false),
            (self.control(), false),
            (self.grant(), false),
            (self.learner_wake(), true),
            (self.env_wake(), true),
            (self.attacker_wake(), true),
        ]
    }
    /// Node names, so a process is recognisable in `iox2 node list`.
    pub fn node(&self, role: &str) -> String {
        format!("rdattack-{}-{}", role, self.run_id)
    }
}

/// FNV-1a hash of a run id, carried in every message header.
pub fn run_hash(run_id: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in run_id.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_prefixed_by_the_run_id_and_bad_ids_refused() {
        let n = RunNames::new("catch-1").unwrap();
        assert_eq!(n.obs(), "rdattack/catch-1/env/obs");
        assert_ne!(run_hash("a"), run_hash("b"));
        assert!(RunNames::new("").is_err());
        assert!(RunNames::new("a/b").is_err());
        assert!(RunNames::new(&"x".repeat(65)).is_err());
    }
}
