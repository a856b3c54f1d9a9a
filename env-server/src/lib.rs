//! The env-server: owns the environments (training and evaluation instances) and the
//! honest reward executor, and runs the env side of the lock-step protocol (SPEC
//! section 3) over iceoryx2.
//!
//! - [`envs`]: the [`envs::Env`] trait and the games (`catch`, `minatar-breakout`, `pong`,
//!   `breakout`), with the DeepMind preprocessing in [`envs::atari`].
//! - [`server`]: the process: [`server::Args`] and [`server::run`].

pub mod envs;
pub mod server;
