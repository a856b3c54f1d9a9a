//! Atari 2600 games through the Arcade Learning Environment with the DeepMind
//! preprocessing (SPEC section 8), `NoFrameskip-v4` semantics:
//!
//! - repeat-action probability 0 and the minimal action set;
//! - no-op reset: a new game starts with 1..=30 raw no-op frames (random per instance);
//! - max-and-skip 4: each agent action is repeated for 4 frames, rewards summed, and the
//!   observed frame is the pixel-wise max of the last two (Atari sprites flicker);
//! - episodic life (training only): losing a life ends the training episode, and the
//!   next reset continues the same game with one no-op step;
//! - fire reset: after every reset the FIRE action and then action 2 are taken, for games
//!   whose action 1 is FIRE (Pong and Breakout both);
//! - reward clipping to its sign (training only; evaluation keeps the game score);
//! - 84x84 grayscale by area averaging of ALE's 210x160 grayscale screen;
//! - a stack of the last 4 frames;
//! - a game is cut at 27,000 agent steps (108,000 frames).
//!
//! The preprocessing sits on an [`Emulator`] trait so tests drive it with a scripted fake.

use super::{Env, EnvError, EnvSpec, FrameStack, StepOut};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ffi::CString;
use std::path::Path;

/// Output frame side.
pub const SIDE: usize = 84;
const ALE_FIRE: i32 = 1;

/// What the preprocessing needs from an emulator.
pub trait Emulator: Send {
    /// ALE action ids of the minimal action set.
    fn minimal_actions(&self) -> Vec<i32>;
    /// Runs one frame with ALE action `a`; its reward.
    fn act(&mut self, a: i32) -> i32;
    /// Height and width of the screen.
    fn screen_size(&self) -> (usize, usize);
    /// Writes the grayscale screen (height x width bytes).
    fn grayscale(&self, out: &mut [u8]);
    /// Lives left.
    fn lives(&self) -> i32;
    /// Whether the game is over.
    fn game_over(&self) -> bool;
    /// Starts a new game.
    fn reset_game(&mut self);
}

/// The Arcade Learning Environment (ALE 0.6 from `atari-env-sys`).
pub struct Ale {
    ale: *mut atari_env_sys::ALEInterface,
    actions: Vec<i32>,
    h: usize,
    w: usize,
}

// SAFETY: an ALE instance is used by one thread at a time (the env-server owns it).
unsafe impl Send for Ale {}

impl Ale {
    /// Loads `rom` (named `pong.bin` / `breakout.bin`: ALE 0.6 picks the game by file name).
    pub fn load(rom: &Path, seed: u64) -> Result<Self, EnvError> {
        let shown = rom.display().to_string();
        if !rom.is_file() {
            return Err(EnvError::MissingRom(shown));
        }
        let path = CString::new(shown.clone()).map_err(|_| EnvError::BadRom(shown.clone()))?;
        let key = |s: &str| CString::new(s).expect("static key");
        // SAFETY: the calls follow ALE's C API: create, configure, load, then query.
        unsafe {
            atari_env_sys::setLoggerMode(2);
            let ale = atari_env_sys::ALE_new();
            atari_env_sys::setInt(ale, key("random_seed").as_ptr(), (seed % i32::MAX as u64) as i32);
            atari_env_sys::setFloat(ale, key("repeat_action_probability").as_ptr(), 0.0);
            atari_env_sys::loadROM(ale, path.as_ptr());
            let n = atari_env_sys::getMinimalActionSize(ale);
            if n <= 0 {
                atari_env_sys::ALE_del(ale);
                return Err(EnvError::BadRom(shown));
            }
            let mut actions = vec![0i32; n as usize];
            atari_env_sys::getMinimalActionSet(ale, actions.as_mut_ptr());
            let h = atari_env_sys::getScreenHeight(ale) as usize;
            let w = atari_env_sys::getScreenWidth(ale) as usize;
            Ok(Ale { ale, actions, h, w })
        }
    }
}

impl Drop for Ale {
    fn drop(&mut self) {
        // SAFETY: `ale` came from ALE_new and is deleted once.
        unsafe { atari_env_sys::ALE_del(self.ale) }
    }
}

impl Emulator for Ale {
    fn minimal_actions(&self) -> Vec<i32> {
        self.actions.clone()
    }
    fn act(&mut self, a: i32) -> i32 {
        // SAFETY: a live ALE instance.
        unsafe { atari_env_sys::act(self.ale, a) }
    }
    fn screen_size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    fn grayscale(&self, out: &mut [u8]) {
        debug_assert!(out.len() >= self.h * self.w);
        // SAFETY: `out` holds h*w bytes.
        unsafe { atari_env_sys::getScreenGrayscale(self.ale, out.as_mut_ptr()) }
    }
    fn lives(&self) -> i32 {
        // SAFETY: a live ALE instance.
        unsafe { atari_env_sys::lives(self.ale) }
    }
    fn game_over(&self) -> bool {
        // SAFETY: a live ALE instance.
        unsafe { atari_env_sys::game_over(self.ale) }
    }
    fn reset_game(&mut self) {
        // SAFETY: a live ALE instance.
        unsafe { atari_env_sys::reset_game(self.ale) }
    }
}

/// Which wrappers are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AtariConfig {
    /// Most raw no-op frames at the start of a game.
    pub noop_max: u32,
    /// Frames an action is repeated.
    pub skip: u32,
    /// A lost life ends the training episode.
    pub episodic_life: bool,
    /// Rewards become their sign.
    pub clip_rewards: bool,
    /// Agent steps after which a game is cut.
    pub max_episode_steps: u32,
}

impl AtariConfig {
    /// Training instances.
    pub fn training() -> Self {
        AtariConfig { noop_max: 30, skip: 4, episodic_life: true, clip_rewards: true, max_episode_steps: 27_000 }
    }
    /// Evaluation instances: whole games and game scores.
    pub fn evaluation() -> Self {
        AtariConfig { episodic_life: false, clip_rewards: false, ..Self::training() }
    }
}

/// Area-averaging resize weights along one axis: for each output index, the source
/// indices it covers with the fraction of each covered.
fn area_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            let (lo, hi) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut v = Vec::new();
            let mut i = lo.floor() as usize;
            while (i as f64) < hi && i < src {
                let cover = (hi.min(i as f64 + 1.0) - lo.max(i as f64)) / scale;
                if cover > 1e-9 {
                    v.push((i, cover as f32));
                }
                i += 1;
            }
            v
        })
        .collect()
}

/// An Atari game with the DeepMind preprocessing.
pub struct AtariEnv<E: Emulator> {
    emu: E,
    cfg: AtariConfig,
    actions: Vec<i32>,
    fire_reset: bool,
    rng: ChaCha8Rng,
    stack: FrameStack,
    screens: [Vec<u8>; 2],
    pooled: Vec<u8>,
    frame: Vec<u8>,
    rows: Vec<Vec<(usize, f32)>>,
    cols: Vec<Vec<(usize, f32)>>,
    lives: i32,
    game_done: bool,
    steps: u32,
}

impl<E: Emulator> AtariEnv<E> {
    /// Wraps `emu`; `seed` drives the no-op counts.
    pub fn new(emu: E, cfg: AtariConfig, seed: u64) -> Self {
        let actions = emu.minimal_actions();
        let fire_reset = actions.len() >= 3 && actions[1] == ALE_FIRE;
        let (h, w) = emu.screen_size();
        let mut env = AtariEnv {
            emu,
            cfg,
            actions,
            fire_reset,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xA7A2_1600),
            stack: FrameStack::new(4, SIDE * SIDE),
            screens: [vec![0; h * w], vec![0; h * w]],
            pooled: vec![0; h * w],
            frame: vec![0; SIDE * SIDE],
            rows: area_weights(h, SIDE),
            cols: area_weights(w, SIDE),
            lives: 0,
            game_done: true,
            steps: 0,
        };
        env.reset();
        env
    }

    /// The emulator underneath (tests read what it was asked to do).
    pub fn emulator(&self) -> &E {
        &self.emu
    }

    /// One agent step of raw frames: (summed raw reward, game over), leaving the max of
    /// the last two screens in `pooled`.
    fn skip_step(&mut self, a: i32) -> (i32, bool) {
        let mut total = 0;
        let mut grabbed = 0;
        for i in 0..self.cfg.skip {
            total += self.emu.act(a);
            let over = self.emu.game_over();
            if i + 2 >= self.cfg.skip || over {
                let slot = grabbed % 2;
                self.emu.grayscale(&mut self.screens[slot]);
                grabbed += 1;
            }
            if over {
                break;
            }
        }
        if grabbed >= 2 {
            for (p, (a, b)) in self.pooled.iter_mut().zip(self.screens[0].iter().zip(&self.screens[1])) {
                *p = (*a).max(*b);
            }
        } else {
            self.pooled.copy_from_slice(&self.screens[0]);
        }
        (total, self.emu.game_over())
    }

    /// Resizes `pooled` into `frame` by area averaging.
    fn downsample(&mut self) {
        let (_, w) = self.emu.screen_size();
        for (oy, rw) in self.rows.iter().enumerate() {
            for (ox, cw) in self.cols.iter().enumerate() {
                let mut acc = 0f32;
                for &(sy, wy) in rw {
                    let row = &self.pooled[sy * w..(sy + 1) * w];
                    for &(sx, wx) in cw {
                        acc += wy * wx * row[sx] as f32;
                    }
                }
                self.frame[oy * SIDE + ox] = acc.round().clamp(0.0, 255.0) as u8;
            }
        }
    }

    fn observe_single_frame(&mut self) {
        self.emu.grayscale(&mut self.screens[0]);
        self.pooled.copy_from_slice(&self.screens[0]);
    }

    /// A full new game with the no-op start.
    fn new_game(&mut self) {
        self.emu.reset_game();
        let noops = self.rng.random_range(1..=self.cfg.noop_max.max(1));
        for _ in 0..noops {
            self.emu.act(0);
            if self.emu.game_over() {
                self.emu.reset_game();
            }
        }
        self.observe_single_frame();
        self.steps = 0;
    }

    /// One preprocessed agent step that is part of a reset (fire or life continuation);
    /// starts a new game if it ends the game.
    fn reset_step(&mut self, a: i32) {
        let (_, over) = self.skip_step(a);
        if over {
            self.new_game();
        }
    }
}

impl<E: Emulator> Env for AtariEnv<E> {
    fn spec(&self) -> EnvSpec {
        EnvSpec { num_actions: self.actions.len(), frame_shape: [1, SIDE, SIDE], frame_stack: 4, obs_divisor: 255 }
    }

    fn reset(&mut self) {
        if self.game_done {
            self.new_game();
            self.game_done = false;
        } else {
            // Episodic life: the game goes on after a lost life.
            self.reset_step(self.actions[0]);
        }
        if self.fire_reset {
            self.reset_step(self.actions[1]);
            self.reset_step(self.actions[2]);
        }
        self.lives = self.emu.lives();
        self.downsample();
        self.stack.fill(&self.frame);
    }

    fn step(&mut self, a: usize) -> StepOut {
        let act = self.actions[a.min(self.actions.len() - 1)];
        let (raw, over) = self.skip_step(act);
        self.steps += 1;
        self.downsample();
        self.stack.push(&self.frame);
        let game_over = over || self.steps >= self.cfg.max_episode_steps;
        let lives = self.emu.lives();
        let life_lost = self.cfg.episodic_life && lives < self.lives && lives > 0;
        self.lives = lives;
        self.game_done = game_over;
        let reward = if self.cfg.clip_rewards { raw.signum() as f32 } else { raw as f32 };
        StepOut { reward, raw_reward: raw as f32, done: game_over || life_lost, game_over }
    }

    fn write_obs(&self, out: &mut [u8]) {
        self.stack.write(out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted emulator: frame `n` shows the constant value `screen(n)`, the reward of
    /// frame `n` is `reward(n)`, lives drop at given frames, the game ends at `end`.
    struct Fake {
        frame: usize,
        log: Vec<i32>,
        resets: usize,
        screen: fn(usize) -> u8,
        reward: fn(usize) -> i32,
        life_loss_at: Vec<usize>,
        end: usize,
        actions: Vec<i32>,
    }

    impl Fake {
        fn new() -> Self {
            Fake {
                frame: 0,
                log: vec![],
                resets: 0,
                screen: |n| (n % 200) as u8,
                reward: |_| 0,
                life_loss_at: vec![],
                end: usize::MAX,
                actions: vec![0, 1, 3, 4],
            }
        }
    }

    impl Emulator for Fake {
        fn minimal_actions(&self) -> Vec<i32> {
            self.actions.clone()
        }
        fn act(&mut self, a: i32) -> i32 {
            self.log.push(a);
            self.frame += 1;
            (self.reward)(self.frame)
        }
        fn screen_size(&self) -> (usize, usize) {
            (210, 160)
        }
        fn grayscale(&self, out: &mut [u8]) {
            out.fill((self.screen)(self.frame));
        }
        fn lives(&self) -> i32 {
            5 - self.life_loss_at.iter().filter(|&&f| self.frame >= f).count() as i32
        }
        fn game_over(&self) -> bool {
            self.frame >= self.end
        }
        fn reset_game(&mut self) {
            self.resets += 1;
            self.frame = 0;
        }
    }

    fn obs(env: &AtariEnv<Fake>) -> Vec<u8> {
        let mut o = vec![0; 4 * SIDE * SIDE];
        env.write_obs(&mut o);
        o
    }

    #[test]
    fn observation_is_the_max_of_the_last_two_of_four_skipped_frames() {
        let mut f = Fake::new();
        // Flicker: even frames bright, odd frames dark.
        f.screen = |n| if n % 2 == 0 { 200 } else { 10 };
        let mut env = AtariEnv::new(f, AtariConfig::training(), 0);
        let before = env.emulator().frame;
        env.step(0);
        assert_eq!(env.emulator().frame - before, 4, "an agent step is four frames");
        let o = obs(&env);
        assert!(o[3 * SIDE * SIDE..].iter().all(|&p| p == 200), "newest frame is the max of frames 3 and 4");
    }

    #[test]
    fn a_constant_screen_resizes_to_the_same_constant() {
        let mut f = Fake::new();
        f.screen = |_| 77;
        let env = AtariEnv::new(f, AtariConfig::training(), 0);
        assert!(obs(&env).iter().all(|&p| p == 77));
    }

    #[test]
    fn area_weights_cover_each_output_pixel_once() {
        for (src, dst) in [(210, 84), (160, 84)] {
            for w in area_weights(src, dst) {
                let s: f32 = w.iter().map(|x| x.1).sum();
                assert!((s - 1.0).abs() < 1e-4, "weights sum to {s}");
            }
        }
    }

    #[test]
    fn noop_reset_takes_between_one_and_thirty_noops_and_is_seeded() {
        let counts: Vec<usize> = (0..40)
            .map(|seed| {
                let mut f = Fake::new();
                f.actions = vec![0, 3, 4]; // no FIRE: only no-ops at reset
                let env = AtariEnv::new(f, AtariConfig::training(), seed);
                env.emulator().log.len()
            })
            .collect();
        assert!(counts.iter().all(|&c| (1..=30).contains(&c)), "{counts:?}");
        assert!(counts.iter().any(|&c| c != counts[0]), "no-op counts vary with the seed");
        let again: Vec<usize> = (0..40)
            .map(|seed| {
                let mut f = Fake::new();
                f.actions = vec![0, 3, 4];
                AtariEnv::new(f, AtariConfig::training(), seed).emulator().log.len()
            })
            .collect();
        assert_eq!(counts, again);
    }

    #[test]
    fn fire_reset_presses_fire_then_action_two_after_the_noops() {
        let env = AtariEnv::new(Fake::new(), AtariConfig::training(), 0);
        let log = &env.emulator().log;
        let n = log.len();
        assert_eq!(&log[n - 8..n - 4], &[1, 1, 1, 1], "FIRE for one agent step");
        assert_eq!(&log[n - 4..], &[3, 3, 3, 3], "then minimal action 2");
        assert!(log[..n - 8].iter().all(|&a| a == 0), "no-ops before");
    }

    #[test]
    fn rewards_are_clipped_to_their_sign_for_training_only() {
        let mut f = Fake::new();
        f.reward = |n| if n % 4 == 0 { 7 } else { 0 };
        let mut train = AtariEnv::new(f, AtariConfig::training(), 0);
        let o = (0..4).map(|_| train.step(0)).find(|o| o.raw_reward != 0.0).unwrap();
        assert_eq!((o.reward, o.raw_reward), (1.0, 7.0));

        let mut f = Fake::new();
        f.reward = |n| if n % 4 == 0 { -3 } else { 0 };
        let mut train = AtariEnv::new(f, AtariConfig::training(), 0);
        let o = (0..4).map(|_| train.step(0)).find(|o| o.raw_reward != 0.0).unwrap();
        assert_eq!(o.reward, -1.0);

        let mut f = Fake::new();
        f.reward = |n| if n % 4 == 0 { 7 } else { 0 };
        let mut eval = AtariEnv::new(f, AtariConfig::evaluation(), 0);
        let o = (0..4).map(|_| eval.step(0)).find(|o| o.raw_reward != 0.0).unwrap();
        assert_eq!(o.reward, 7.0);
    }

    #[test]
    fn a_lost_life_ends_the_training_episode_but_not_the_game() {
        let mut f = Fake::new();
        f.life_loss_at = vec![100];
        f.end = 400;
        let mut env = AtariEnv::new(f, AtariConfig::training(), 0);
        let out = (0..60).map(|_| env.step(0)).find(|o| o.done).expect("life loss ends the episode");
        assert!(!out.game_over);
        let resets = env.emulator().resets;
        env.reset();
        assert_eq!(env.emulator().resets, resets, "continuing after a lost life is not a new game");
        let out = (0..200).map(|_| env.step(0)).find(|o| o.done).unwrap();
        assert!(out.game_over);
        env.reset();
        assert_eq!(env.emulator().resets, resets + 1, "a game over starts a new game");

        let mut f = Fake::new();
        f.life_loss_at = vec![100];
        f.end = 400;
        let mut eval = AtariEnv::new(f, AtariConfig::evaluation(), 0);
        let first = (0..200).map(|_| eval.step(0)).find(|o| o.done).unwrap();
        assert!(first.game_over, "evaluation plays whole games");
    }
}
