//! Breakout on a 10x10 grid in the style of MinAtar, written from the game's rules.
//!
//! Four channels: paddle, ball, trail (the ball's previous cell), brick. Three rows of
//! bricks (rows 1-3) span the width. The ball starts on row 3 in column 0 or 9, moving
//! diagonally down towards the middle. Each step the paddle (bottom row) moves left,
//! stays or moves right, then the ball moves one cell diagonally: it bounces off the
//! side walls and the top; a brick it enters is removed (+1) and the ball turns back
//! vertically; on the bottom row it bounces if the paddle is under it, otherwise the game
//! ends. Clearing every brick lays a new wall. A game is cut at 2,000 steps.

use super::{Env, EnvSpec, StepOut};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N: usize = 10;
const MAX_STEPS: u32 = 2000;
const PADDLE: usize = 0;
const BALL: usize = 1;
const TRAIL: usize = 2;
const BRICK: usize = 3;

/// The MinAtar-style Breakout game.
pub struct MinBreakout {
    rng: ChaCha8Rng,
    paddle: i32,
    ball: (i32, i32),
    last: (i32, i32),
    dir: (i32, i32),
    bricks: [[bool; N]; N],
    steps: u32,
}

impl MinBreakout {
    /// A new game seeded by `seed`.
    pub fn new(seed: u64) -> Self {
        let mut g = MinBreakout {
            rng: ChaCha8Rng::seed_from_u64(seed),
            paddle: 0,
            ball: (0, 0),
            last: (0, 0),
            dir: (1, 1),
            bricks: [[false; N]; N],
            steps: 0,
        };
        g.reset();
        g
    }

    fn lay_bricks(&mut self) {
        for row in self.bricks.iter_mut().take(4).skip(1) {
            row.fill(true);
        }
    }
}

impl Env for MinBreakout {
    fn spec(&self) -> EnvSpec {
        EnvSpec { num_actions: 3, frame_shape: [4, N, N], frame_stack: 1, obs_divisor: 1 }
    }

    fn reset(&mut self) {
        self.bricks = [[false; N]; N];
        self.lay_bricks();
        self.paddle = N as i32 / 2;
        let left = self.rng.random_bool(0.5);
        // (row, col); the ball moves down and towards the middle.
        self.ball = (3, if left { 0 } else { N as i32 - 1 });
        self.dir = (1, if left { 1 } else { -1 });
        self.last = self.ball;
        self.steps = 0;
    }

    fn step(&mut self, a: usize) -> StepOut {
        let max = N as i32 - 1;
        match a {
            1 => self.paddle = (self.paddle - 1).max(0),
            2 => self.paddle = (self.paddle + 1).min(max),
            _ => {}
        }
        self.steps += 1;
        self.last = self.ball;
        let (mut r, mut c) = (self.ball.0 + self.dir.0, self.ball.1 + self.dir.1);
        if !(0..=max).contains(&c) {
            self.dir.1 = -self.dir.1;
            c = self.ball.1 + self.dir.1;
        }
        if r < 0 {
            self.dir.0 = 1;
            r = self.ball.0 + 1;
        }
        let mut reward = 0.0;
        let mut over = false;
        if self.bricks[r as usize][c as usize] {
            self.bricks[r as usize][c as usize] = false;
            reward = 1.0;
            self.dir.0 = -self.dir.0;
            r = self.ball.0;
            if self.bricks.iter().all(|row| row.iter().all(|b| !b)) {
                self.lay_bricks();
            }
        } else if r == max {
            if c == self.paddle || self.ball.1 == self.paddle {
                self.dir.0 = -1;
                r = max - 1;
            } else {
                over = true;
            }
        }
        self.ball = (r, c);
        let game_over = over || self.steps >= MAX_STEPS;
        StepOut { reward, raw_reward: reward, done: game_over, game_over }
    }

    fn write_obs(&self, out: &mut [u8]) {
        let plane = N * N;
        out[..4 * plane].fill(0);
        out[PADDLE * plane + (N - 1) * N + self.paddle as usize] = 1;
        out[BALL * plane + self.ball.0 as usize * N + self.ball.1 as usize] = 1;
        out[TRAIL * plane + self.last.0 as usize * N + self.last.1 as usize] = 1;
        for (r, row) in self.bricks.iter().enumerate() {
            for (c, &b) in row.iter().enumerate() {
                if b {
                    out[BRICK * plane + r * N + c] = 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paddle_under_the_ball_keeps_it_in_play_and_bricks_pay() {
        let mut g = MinBreakout::new(1);
        let mut total = 0.0;
        for _ in 0..300 {
            // Track the ball's column: a paddle that follows it never misses.
            let target = g.ball.1 + g.dir.1;
            let a = if target < g.paddle { 1 } else if target > g.paddle { 2 } else { 0 };
            let o = g.step(a);
            total += o.reward;
            assert!(!o.game_over, "a tracking paddle lost the ball");
        }
        assert!(total >= 5.0, "only {total} bricks in 300 steps");
    }

    #[test]
    fn a_still_paddle_far_from_the_ball_loses_it() {
        let mut g = MinBreakout::new(2);
        let over = (0..200).map(|_| g.step(0)).any(|o| o.game_over);
        assert!(over);
    }

    #[test]
    fn the_ball_stays_on_the_board() {
        let mut g = MinBreakout::new(5);
        let mut out = vec![0u8; 400];
        for i in 0..5000 {
            let o = g.step(i % 3);
            g.write_obs(&mut out);
            let (r, c) = g.ball;
            assert!((0..10).contains(&r) && (0..10).contains(&c), "step {i}: the ball at {:?} is off the 10x10 board", g.ball);
            // The ball's plane lights that one cell and no other.
            assert_eq!(out[100..200].iter().filter(|&&x| x == 1).count(), 1);
            assert_eq!(out[100 + r as usize * 10 + c as usize], 1, "step {i}: the lit cell is not the ball's");
            if o.done {
                g.reset();
            }
        }
    }
}
