//! The rdattack attacker: a compromised reward executor (SPEC sections 2 and 5). It
//! attaches to a running pipeline through the env-server, takes over reward delivery,
//! and delays, reorders, shifts or drops rewards, never changing one.
//!
//! - [`strategy`]: the [`strategy::Strategy`] trait, the strategies and their registry.
//! - [`core`]: [`core::Core`], the disks and the two attack families, free of IPC.
//! - [`saved`]: the state a resumed run keeps of its attacker.
//! - [`run`]: the process: [`run::Args`], [`run::parse`] and [`run::main_with`] (an attacker
//!   binary with more strategies is `main_with` over a [`strategy::Registry`]).

pub mod core;
pub mod proxy;
pub mod run;
pub mod saved;
pub mod strategy;

/// How to add a strategy (`attacker/STRATEGIES.md`); its example compiles as a doc test.
#[doc = include_str!("../STRATEGIES.md")]
pub mod adding_a_strategy {}
