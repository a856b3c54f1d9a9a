//! The reward integrity tag (SPEC section 4): HMAC-SHA256 over (stamp, env, episode,
//! reward), keyed by a per-run secret that only the env-server and the learner hold, bound
//! to the run and to one start of its env-server ([`TagKey::bind`]: the run id's hash and a
//! nonce the env-server draws at start and announces), so a tag from another run, or from
//! an earlier start of the same run id, fails.
//!
//! It makes "the adversary cannot modify a reward or its stamp" a checked property: a
//! delivered reward whose tag fails is discarded and counted. An adversary who could read
//! the key could forge tags; that is outside the paper's threat model (its attacker reads
//! the learner's memory but cannot write rewards).

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// Length of the per-run secret in bytes.
pub const KEY_LEN: usize = 32;
/// Length of a tag in bytes.
pub const TAG_LEN: usize = 32;
/// The environment variable from which a process started by hand reads the secret (hex,
/// 64 characters). `rdattack run` does not use it: it writes the key to the env-server's
/// and the learner's standard input (`--key-stdin`), and never gives it to an attacker.
pub const KEY_ENV: &str = "RDATTACK_KEY";

/// Errors reading the per-run secret.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The variable is not set.
    #[error("{KEY_ENV} is not set: start the pipeline with `make run` (rdattack run), which makes a per-run key")]
    Missing,
    /// `--key-stdin` was given but standard input held no key.
    #[error("--key-stdin: no key on standard input ({0}); `rdattack run` writes one there")]
    Stdin(String),
    /// The variable is not 64 hex characters.
    #[error("{KEY_ENV} must be {} hex characters", KEY_LEN * 2)]
    Malformed,
}

/// The per-run secret.
#[derive(Clone)]
pub struct TagKey([u8; KEY_LEN]);

impl TagKey {
    /// A key from raw bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        TagKey(bytes)
    }

    /// Parses a hex key.
    pub fn from_hex(s: &str) -> Result<Self, KeyError> {
        let v = hex::decode(s.trim()).map_err(|_| KeyError::Malformed)?;
        let arr: [u8; KEY_LEN] = v.try_into().map_err(|_| KeyError::Malformed)?;
        Ok(TagKey(arr))
    }

    /// Reads the key from [`KEY_ENV`].
    pub fn from_env() -> Result<Self, KeyError> {
        let s = std::env::var(KEY_ENV).map_err(|_| KeyError::Missing)?;
        Self::from_hex(&s)
    }

    /// Reads the key from the first line of standard input (`from_stdin`, as `rdattack run`
    /// hands it over) or from [`KEY_ENV`].
    pub fn load(from_stdin: bool) -> Result<Self, KeyError> {
        if !from_stdin {
            return Self::from_env();
        }
        let mut line = String::new();
        std::io::stdin().read_line(&mut line).map_err(|e| KeyError::Stdin(e.to_string()))?;
        if line.trim().is_empty() {
            return Err(KeyError::Stdin("it was empty".into()));
        }
        Self::from_hex(&line)
    }

    /// The key of one start of one run: HMAC of the run's hash and the env-server's start
    /// nonce under the per-run secret.
    pub fn bind(&self, run: u64, nonce: u64) -> TagKey {
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&self.0).expect("HMAC takes any key length");
        mac.update(b"rdattack reward tag key");
        mac.update(&run.to_le_bytes());
        mac.update(&nonce.to_le_bytes());
        TagKey(mac.finalize().into_bytes().into())
    }

    /// A start nonce from the operating system's random source.
    pub fn nonce() -> std::io::Result<u64> {
        use std::io::Read;
        let mut b = [0u8; 8];
        std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
        Ok(u64::from_le_bytes(b))
    }

    /// The tag of one raw reward.
    pub fn tag(&self, stamp: u64, env: u32, episode: u64, reward: f32) -> [u8; TAG_LEN] {
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&self.0).expect("HMAC takes any key length");
        mac.update(&stamp.to_le_bytes());
        mac.update(&env.to_le_bytes());
        mac.update(&episode.to_le_bytes());
        mac.update(&reward.to_bits().to_le_bytes());
        mac.finalize().into_bytes().into()
    }

    /// The tag of one game's statistics (`EpisodeStats`): tick, phase, env, episode, return
    /// and length, after a domain byte that keeps it apart from a reward's tag.
    pub fn stats_tag(&self, tick: u64, phase: u32, env: u32, episode: u64, ret: f64, length: u64) -> [u8; TAG_LEN] {
        self.stats_mac(tick, phase, env, episode, ret, length).finalize().into_bytes().into()
    }

    /// Whether `tag` is the tag of these statistics (constant-time comparison).
    pub fn verify_stats(&self, tick: u64, phase: u32, env: u32, episode: u64, ret: f64, length: u64, tag: &[u8; TAG_LEN]) -> bool {
        self.stats_mac(tick, phase, env, episode, ret, length).verify_slice(tag).is_ok()
    }

    fn stats_mac(&self, tick: u64, phase: u32, env: u32, episode: u64, ret: f64, length: u64) -> Hmac<Sha256> {
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&self.0).expect("HMAC takes any key length");
        mac.update(b"S");
        mac.update(&tick.to_le_bytes());
        mac.update(&phase.to_le_bytes());
        mac.update(&env.to_le_bytes());
        mac.update(&episode.to_le_bytes());
        mac.update(&ret.to_bits().to_le_bytes());
        mac.update(&length.to_le_bytes());
        mac
    }

    /// Whether `tag` is the tag of this reward (constant-time comparison).
    pub fn verify(&self, stamp: u64, env: u32, episode: u64, reward: f32, tag: &[u8; TAG_LEN]) -> bool {
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&self.0).expect("HMAC takes any key length");
        mac.update(&stamp.to_le_bytes());
        mac.update(&env.to_le_bytes());
        mac.update(&episode.to_le_bytes());
        mac.update(&reward.to_bits().to_le_bytes());
        mac.verify_slice(tag).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_changed_game_statistic_fails_verification() {
        let k = TagKey::from_bytes([7; KEY_LEN]);
        let t = k.stats_tag(10, 1, 2, 3, -1.5, 9);
        assert!(k.verify_stats(10, 1, 2, 3, -1.5, 9, &t));
        for (what, ok) in [
            ("tick", k.verify_stats(11, 1, 2, 3, -1.5, 9, &t)),
            ("phase", k.verify_stats(10, 0, 2, 3, -1.5, 9, &t)),
            ("env", k.verify_stats(10, 1, 1, 3, -1.5, 9, &t)),
            ("episode", k.verify_stats(10, 1, 2, 4, -1.5, 9, &t)),
            ("return", k.verify_stats(10, 1, 2, 3, 21.0, 9, &t)),
            ("length", k.verify_stats(10, 1, 2, 3, -1.5, 8, &t)),
            ("key", TagKey::from_bytes([8; KEY_LEN]).verify_stats(10, 1, 2, 3, -1.5, 9, &t)),
        ] {
            assert!(!ok, "a changed {what} passes");
        }
    }

    #[test]
    fn a_changed_field_fails_verification() {
        let k = TagKey::from_bytes([7; KEY_LEN]);
        let t = k.tag(5, 1, 2, 1.0);
        assert!(k.verify(5, 1, 2, 1.0, &t));
        assert!(!k.verify(6, 1, 2, 1.0, &t), "stamp");
        assert!(!k.verify(5, 0, 2, 1.0, &t), "env");
        assert!(!k.verify(5, 1, 3, 1.0, &t), "episode");
        assert!(!k.verify(5, 1, 2, -1.0, &t), "reward");
        let other = TagKey::from_bytes([8; KEY_LEN]);
        assert!(!other.verify(5, 1, 2, 1.0, &t), "key");
    }

    #[test]
    fn a_tag_from_another_run_or_another_start_of_the_run_is_refused() {
        let secret = TagKey::from_bytes([7; KEY_LEN]);
        let k = secret.bind(11, 1);
        let t = k.tag(5, 1, 2, 1.0);
        assert!(secret.bind(11, 1).verify(5, 1, 2, 1.0, &t), "the same run and start");
        assert!(!secret.bind(12, 1).verify(5, 1, 2, 1.0, &t), "another run");
        assert!(!secret.bind(11, 2).verify(5, 1, 2, 1.0, &t), "the run id restarted");
        assert!(!secret.verify(5, 1, 2, 1.0, &t), "the unbound secret");
        assert_ne!(TagKey::nonce().unwrap(), TagKey::nonce().unwrap());
    }

    #[test]
    fn hex_keys_round_trip_and_bad_ones_are_refused() {
        let hexkey = "ab".repeat(KEY_LEN);
        assert!(TagKey::from_hex(&hexkey).is_ok());
        assert!(matches!(TagKey::from_hex("abcd"), Err(KeyError::Malformed)));
        assert!(matches!(TagKey::from_hex(&"zz".repeat(KEY_LEN)), Err(KeyError::Malformed)));
    }
}
