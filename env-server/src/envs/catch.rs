//! Catch: a ball starts in a random column of the top row of a 10x5 grid and falls one
//! row per step; the paddle on the bottom row moves left, stays or moves right. When the
//! ball reaches the bottom row the episode ends with +1 if the paddle is under it, else -1.
//! Nine steps an episode, one sparse signed reward: the smallest game on which delaying
//! rewards matters.

use super::{Env, EnvSpec, StepOut};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ROWS: usize = 10;
const COLS: usize = 5;

/// The Catch game.
pub struct Catch {
    rng: ChaCha8Rng,
    ball_row: usize,
    ball_col: usize,
    paddle: usize,
}

impl Catch {
    /// A new game seeded by `seed`.
    pub fn new(seed: u64) -> Self {
        let mut c = Catch { rng: ChaCha8Rng::seed_from_u64(seed), ball_row: 0, ball_col: 0, paddle: COLS / 2 };
        c.reset();
        c
    }
}

impl Env for Catch {
    fn spec(&self) -> EnvSpec {
        EnvSpec { num_actions: 3, frame_shape: [1, ROWS, COLS], frame_stack: 1, obs_divisor: 1 }
    }

    fn reset(&mut self) {
        self.ball_row = 0;
        self.ball_col = self.rng.random_range(0..COLS);
        self.paddle = COLS / 2;
    }

    fn step(&mut self, a: usize) -> StepOut {
        match a {
            0 => self.paddle = self.paddle.saturating_sub(1),
            2 => self.paddle = (self.paddle + 1).min(COLS - 1),
            _ => {}
        }
        self.ball_row += 1;
        if self.ball_row == ROWS - 1 {
            let r = if self.ball_col == self.paddle { 1.0 } else { -1.0 };
            StepOut { reward: r, raw_reward: r, done: true, game_over: true }
        } else {
            StepOut { reward: 0.0, raw_reward: 0.0, done: false, game_over: false }
        }
    }

    fn write_obs(&self, out: &mut [u8]) {
        out[..ROWS * COLS].fill(0);
        out[self.ball_row * COLS + self.ball_col] = 1;
        out[(ROWS - 1) * COLS + self.paddle] = 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn following_the_ball_catches_it_and_staying_away_misses() {
        let mut g = Catch::new(3);
        let mut steps = 0;
        loop {
            let a = if g.paddle < g.ball_col { 2 } else if g.paddle > g.ball_col { 0 } else { 1 };
            let o = g.step(a);
            steps += 1;
            if o.done {
                assert_eq!(o.reward, 1.0);
                break;
            }
            assert_eq!(o.reward, 0.0);
        }
        assert_eq!(steps, ROWS - 1);
        g.reset();
        let away = if g.ball_col <= COLS / 2 { 2 } else { 0 };
        let last = (0..ROWS - 1).map(|_| g.step(away)).last().unwrap();
        if g.ball_col != g.paddle {
            assert_eq!(last.reward, -1.0);
        }
    }

    #[test]
    fn observation_shows_ball_and_paddle() {
        let g = Catch::new(0);
        let mut o = vec![9u8; ROWS * COLS];
        g.write_obs(&mut o);
        assert_eq!(o.iter().map(|&x| x as usize).sum::<usize>(), 2);
        assert_eq!(o[(ROWS - 1) * COLS + COLS / 2], 1);
    }
}
