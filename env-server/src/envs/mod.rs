//! The environments behind the env-server (SPEC section 8). Each implements [`Env`]:
//! it owns its own frame stack and RNG, so an instance is a deterministic function of
//! its seed and the actions it is given.

pub mod atari;
pub mod catch;
pub mod minatar_breakout;

use common::config::EnvKind;
use std::path::Path;

/// Shape and scale of an environment's observations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvSpec {
    /// Size of the action set.
    pub num_actions: usize,
    /// One frame: channels, height, width.
    pub frame_shape: [usize; 3],
    /// Frames per observation.
    pub frame_stack: usize,
    /// Factor from an observation byte to the network input, as 1/N (255 for Atari).
    pub obs_divisor: u32,
}

impl EnvSpec {
    /// Bytes of one frame.
    pub fn frame_bytes(&self) -> usize {
        self.frame_shape.iter().product()
    }
    /// Bytes of one observation.
    pub fn obs_bytes(&self) -> usize {
        self.frame_bytes() * self.frame_stack
    }
}

/// What one agent step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOut {
    /// The reward the learner is meant to get (clipped to its sign for Atari training).
    pub reward: f32,
    /// The game's own reward, unclipped, for honest returns.
    pub raw_reward: f32,
    /// The training episode ended (for Atari training: a life was lost or the game ended).
    pub done: bool,
    /// The game itself ended (or hit its time limit).
    pub game_over: bool,
}

/// One environment instance.
pub trait Env: Send {
    /// Its observation shape and action count.
    fn spec(&self) -> EnvSpec;
    /// Starts the next episode. After a `done` that was not a `game_over` this continues
    /// the game (episodic life); otherwise it starts a new game.
    fn reset(&mut self);
    /// Applies action `a` (an index into the action set).
    fn step(&mut self, a: usize) -> StepOut;
    /// Writes the current observation, oldest frame first, into `out` (`spec().obs_bytes()` long).
    fn write_obs(&self, out: &mut [u8]);
}

/// Errors making an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The ROM file is not where it should be.
    #[error("ROM not found at {0}: run `make setup` (it fetches pong.bin and breakout.bin from the ale-py wheel) or set RDATTACK_ROM_DIR")]
    MissingRom(String),
    /// The ROM could not be loaded by ALE.
    #[error("ALE could not load the ROM at {0}")]
    BadRom(String),
}

/// Whether it is a training instance (episodic life, clipped rewards) or an evaluation one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A training instance.
    Train,
    /// An evaluation instance: whole games, raw rewards.
    Eval,
}

/// Makes an instance of `kind` with its own `seed`.
pub fn make(kind: EnvKind, seed: u64, role: Role, rom_dir: &Path) -> Result<Box<dyn Env>, EnvError> {
    Ok(match kind {
        EnvKind::Catch => Box::new(catch::Catch::new(seed)),
        EnvKind::MinatarBreakout => Box::new(minatar_breakout::MinBreakout::new(seed)),
        EnvKind::Pong | EnvKind::Breakout => {
            let rom = rom_dir.join(format!("{}.bin", kind.name()));
            let emu = atari::Ale::load(&rom, seed)?;
            let cfg = match role {
                Role::Train => atari::AtariConfig::training(),
                Role::Eval => atari::AtariConfig::evaluation(),
            };
            Box::new(atari::AtariEnv::new(emu, cfg, seed))
        }
    })
}

/// Keeps the last `k` frames of one environment.
#[derive(Debug, Clone)]
pub struct FrameStack {
    frames: Vec<u8>,
    frame_bytes: usize,
    k: usize,
    newest: usize,
}

impl FrameStack {
    /// An all-zero stack of `k` frames of `frame_bytes` each.
    pub fn new(k: usize, frame_bytes: usize) -> Self {
        FrameStack { frames: vec![0; k * frame_bytes], frame_bytes, k, newest: 0 }
    }
    /// Fills every slot with `frame` (what a reset does).
    pub fn fill(&mut self, frame: &[u8]) {
        for i in 0..self.k {
            self.frames[i * self.frame_bytes..(i + 1) * self.frame_bytes].copy_from_slice(frame);
        }
    }
    /// Pushes the newest frame, dropping the oldest.
    pub fn push(&mut self, frame: &[u8]) {
        self.newest = (self.newest + 1) % self.k;
        let at = self.newest * self.frame_bytes;
        self.frames[at..at + self.frame_bytes].copy_from_slice(frame);
    }
    /// Writes the stack oldest first.
    pub fn write(&self, out: &mut [u8]) {
        for i in 0..self.k {
            let slot = (self.newest + 1 + i) % self.k;
            out[i * self.frame_bytes..(i + 1) * self.frame_bytes]
                .copy_from_slice(&self.frames[slot * self.frame_bytes..(slot + 1) * self.frame_bytes]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_stack_writes_oldest_first_and_reset_repeats_the_first_frame() {
        let mut s = FrameStack::new(3, 2);
        s.fill(&[1, 1]);
        let mut out = [0u8; 6];
        s.write(&mut out);
        assert_eq!(out, [1, 1, 1, 1, 1, 1]);
        s.push(&[2, 2]);
        s.push(&[3, 3]);
        s.write(&mut out);
        assert_eq!(out, [1, 1, 2, 2, 3, 3]);
        s.push(&[4, 4]);
        s.write(&mut out);
        assert_eq!(out, [2, 2, 3, 3, 4, 4]);
    }
}
