//! Replay memory that stores each frame once.
//!
//! Each training env instance has its own ring of steps. Step `j` of an env holds the
//! newest frame of `s_j`, the action `a_j`, the reward `r_j` once alignment has settled it,
//! and flags: whether `s_j` is the first state of an episode, whether `a_j` ended it, and
//! whether the transition is pending, ready to train on, or dropped. The stacks of `s_j`
//! and `s_{j+1}` are rebuilt from the frames of steps `j-k+1..=j+1`; at an episode start
//! the first frame is repeated, as the env's frame stack does after a reset.
//!
//! Rewards reach a step after its frame (alignment may wait up to `reward_deadline`
//! ticks), so completion is by step index, and a step the ring has already overwritten
//! reports that it is gone. The oldest `k - 1` steps of a ring are never sampled: their
//! stacks would need frames already overwritten.

use rand::Rng;
use serde::{Deserialize, Serialize};

const FIRST: u8 = 1;
const DONE: u8 = 2;
const READY: u8 = 4;
const DROPPED: u8 = 8;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Ring {
    frames: Vec<u8>,
    actions: Vec<u8>,
    rewards: Vec<f32>,
    flags: Vec<u8>,
    /// Steps written so far; step `j` lives in slot `j % cap`.
    head: u64,
    ready: usize,
}

/// A sampled minibatch, observations as bytes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// `B x stack x frame` bytes of `s`.
    pub obs: Vec<u8>,
    /// `B x stack x frame` bytes of `s'`.
    pub next_obs: Vec<u8>,
    /// `a`, `[B]`.
    pub actions: Vec<i64>,
    /// `r`, `[B]`.
    pub rewards: Vec<f32>,
    /// 1.0 where `a` ended the episode, `[B]`.
    pub dones: Vec<f32>,
}

/// The replay memory of all training env instances.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Replay {
    rings: Vec<Ring>,
    cap: usize,
    frame_bytes: usize,
    stack: usize,
}

impl Replay {
    /// Room for `capacity` transitions in all, shared equally by `envs` instances.
    pub fn new(capacity: usize, envs: usize, frame_bytes: usize, stack: usize) -> Self {
        let cap = (capacity / envs).max(stack + 2);
        let ring = Ring {
            frames: vec![0; cap * frame_bytes],
            actions: vec![0; cap],
            rewards: vec![0.0; cap],
            flags: vec![0; cap],
            head: 0,
            ready: 0,
        };
        Replay { rings: vec![ring; envs], cap, frame_bytes, stack }
    }

    /// Bytes of memory per stored transition (frame, action, reward, flags).
    pub fn bytes_per_transition(&self) -> usize {
        self.frame_bytes + 1 + 4 + 1
    }

    /// Transitions held in all.
    pub fn capacity(&self) -> usize {
        self.cap * self.rings.len()
    }

    /// Transitions ready to train on.
    pub fn ready(&self) -> usize {
        self.rings.iter().map(|r| r.ready).sum()
    }

    /// Appends the newest frame of env `env`'s next state; returns its step index.
    pub fn push_frame(&mut self, env: usize, frame: &[u8], first: bool) -> u64 {
        let (cap, fb) = (self.cap, self.frame_bytes);
        let r = &mut self.rings[env];
        let j = r.head;
        let slot = (j % cap as u64) as usize;
        if r.flags[slot] & READY != 0 {
            r.ready -= 1;
        }
        r.frames[slot * fb..(slot + 1) * fb].copy_from_slice(&frame[frame.len() - fb..]);
        r.flags[slot] = if first { FIRST } else { 0 };
        r.actions[slot] = 0;
        r.rewards[slot] = 0.0;
        r.head += 1;
        j
    }

    fn slot(&self, env: usize, j: u64) -> Option<usize> {
        let r = &self.rings[env];
        (j < r.head && j + self.cap as u64 >= r.head).then_some((j % self.cap as u64) as usize)
    }

    /// Records `a_j` (and whether it ended the episode) for step `j`.
    pub fn set_action(&mut self, env: usize, j: u64, action: u32, done: bool) {
        if let Some(s) = self.slot(env, j) {
            let r = &mut self.rings[env];
            r.actions[s] = action as u8;
            if done {
                r.flags[s] |= DONE;
            }
        }
    }

    /// Settles the reward of transition `j`: `Some(r)` makes it trainable, `None` drops it.
    /// Returns false if the ring has already overwritten it.
    pub fn complete(&mut self, env: usize, j: u64, reward: Option<f32>) -> bool {
        let Some(s) = self.slot(env, j) else { return false };
        let r = &mut self.rings[env];
        match reward {
            Some(x) => {
                r.rewards[s] = x;
                if r.flags[s] & READY == 0 {
                    r.ready += 1;
                }
                r.flags[s] |= READY;
            }
            None => r.flags[s] |= DROPPED,
        }
        true
    }

    fn write_stack(&self, env: usize, j: u64, out: &mut Vec<u8>) {
        let (cap, fb) = (self.cap as u64, self.frame_bytes);
        let r = &self.rings[env];
        let mut idx = vec![j; self.stack];
        for k in (0..self.stack - 1).rev() {
            let cur = idx[k + 1];
            idx[k] = if r.flags[(cur % cap) as usize] & FIRST != 0 { cur } else { cur - 1 };
        }
        for i in idx {
            let s = (i % cap) as usize;
            out.extend_from_slice(&r.frames[s * fb..(s + 1) * fb]);
        }
    }

    /// Samples `n` ready transitions uniformly over envs and steps (with replacement).
    /// `None` if none is ready.
    pub fn sample<R: Rng>(&self, n: usize, rng: &mut R) -> Option<Batch> {
        if self.ready() == 0 {
            return None;
        }
        let mut b = Batch::default();
        let cap = self.cap as u64;
        let mut tries = 0usize;
        while b.actions.len() < n {
            tries += 1;
            if tries > 10_000 * n {
                return None;
            }
            let env = rng.random_range(0..self.rings.len());
            let r = &self.rings[env];
            if r.ready == 0 || r.head < 2 {
                continue;
            }
            let lo = r.head.saturating_sub(cap) + (self.stack as u64 - 1);
            let hi = r.head - 1; // exclusive: the next frame must exist
            if lo >= hi {
                continue;
            }
            let j = rng.random_range(lo..hi);
            let s = (j % cap) as usize;
            if r.flags[s] & READY == 0 {
                continue;
            }
            self.write_stack(env, j, &mut b.obs);
            self.write_stack(env, j + 1, &mut b.next_obs);
            b.actions.push(r.actions[s] as i64);
            b.rewards.push(r.rewards[s]);
            b.dones.push(if r.flags[s] & DONE != 0 { 1.0 } else { 0.0 });
        }
        Some(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// One env, frames numbered by step, episodes of length `ep`.
    fn filled(steps: u64, cap: usize, ep: u64) -> Replay {
        let mut m = Replay::new(cap, 1, 1, 4);
        for t in 0..steps {
            let j = m.push_frame(0, &[t as u8], t % ep == 0);
            assert_eq!(j, t);
            if t > 0 {
                let done = t % ep == 0;
                m.set_action(0, t - 1, (t % 3) as u32, done);
                m.complete(0, t - 1, Some(t as f32));
            }
        }
        m
    }

    #[test]
    fn stacks_are_rebuilt_from_single_frames_and_repeat_the_first_frame_of_an_episode() {
        let m = filled(20, 100, 10);
        let mut out = vec![];
        m.write_stack(0, 7, &mut out);
        assert_eq!(out, vec![4, 5, 6, 7]);
        out.clear();
        m.write_stack(0, 11, &mut out);
        assert_eq!(out, vec![10, 10, 10, 11], "episode started at step 10");
        out.clear();
        m.write_stack(0, 10, &mut out);
        assert_eq!(out, vec![10, 10, 10, 10]);
    }

    #[test]
    fn samples_pair_each_state_with_its_successor_reward_and_done() {
        let m = filled(50, 100, 10);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let b = m.sample(64, &mut rng).unwrap();
        for i in 0..64 {
            let s = &b.obs[i * 4..i * 4 + 4];
            let s2 = &b.next_obs[i * 4..i * 4 + 4];
            let j = s[3] as u64;
            assert_eq!(b.rewards[i], (j + 1) as f32, "reward of step j was set to j+1");
            assert_eq!(b.dones[i] == 1.0, (j + 1) % 10 == 0);
            assert_eq!(s2[3] as u64, j + 1);
            if b.dones[i] == 0.0 {
                assert_eq!(&s2[..3], &s[1..], "successor stack shifts by one frame");
            }
        }
    }

    #[test]
    fn overwritten_steps_cannot_be_completed_nor_sampled() {
        let mut m = Replay::new(8, 1, 1, 4);
        for t in 0..20u64 {
            m.push_frame(0, &[t as u8], t == 0);
        }
        assert!(!m.complete(0, 3, Some(1.0)), "step 3 was overwritten");
        assert!(m.complete(0, 15, Some(1.0)));
        assert!(m.complete(0, 17, Some(1.0)));
        assert_eq!(m.ready(), 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = m.sample(10, &mut rng).unwrap();
        assert!(b.obs.chunks(4).all(|s| s[3] == 15 || s[3] == 17));
        // Writing over a ready step forgets it.
        for t in 20..30u64 {
            m.push_frame(0, &[t as u8], false);
        }
        assert_eq!(m.ready(), 0);
        assert!(m.sample(1, &mut rng).is_none());
    }

    #[test]
    fn dropped_transitions_are_never_sampled() {
        let mut m = Replay::new(100, 1, 1, 1);
        for t in 0..10u64 {
            m.push_frame(0, &[t as u8], t == 0);
        }
        for j in 0..9u64 {
            m.complete(0, j, if j == 4 { Some(1.0) } else { None });
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let b = m.sample(20, &mut rng).unwrap();
        assert!(b.obs.iter().all(|&f| f == 4));
    }

    #[test]
    fn memory_per_transition_is_one_frame_plus_a_few_bytes() {
        let m = Replay::new(1000, 2, 84 * 84, 4);
        assert_eq!(m.bytes_per_transition(), 84 * 84 + 6);
        assert_eq!(m.capacity(), 1000);
        // The figure the summary reports is what the rings' buffers hold.
        let held: usize = m
            .rings
            .iter()
            .map(|r| {
                std::mem::size_of_val(r.frames.as_slice())
                    + std::mem::size_of_val(r.actions.as_slice())
                    + std::mem::size_of_val(r.rewards.as_slice())
                    + std::mem::size_of_val(r.flags.as_slice())
            })
            .sum();
        assert_eq!(held, m.capacity() * m.bytes_per_transition());
    }
}
