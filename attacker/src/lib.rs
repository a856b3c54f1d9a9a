//! The rdattack attacker: a compromised reward executor (SPEC sections 2 and 5). It
//! attaches to a running pipeline through the env-server, takes over reward delivery,
//! and delays, reorders, shifts or drops rewards, never changing one.
//!
//! - [`strategy`]: the [`strategy::Strategy`] trait, the strategies and their registry.
//! - [`core`]: [`core::Core`], the disks and the two attack families, free of IPC.
//! - [`run`]: the process: [`run::Args`] and [`run::run`].

pub mod core;
pub mod proxy;
pub mod run;
pub mod strategy;
