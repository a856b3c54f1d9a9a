//! The paper's experiment grid (experiments/grid.toml) over the rdattack pipeline, and the
//! figures and RESULTS.md drawn from its run folders.
//!
//! - [`grid`]: the grid as data ([`grid::Grid`], [`grid::RunSpec`], budgets, experiments).
//! - [`runner`]: runs every (run, seed) not finished yet, a few at a time, each through
//!   `rdattack run`; a finished run leaves an [`common::records::ExperimentMarker`].
//! - [`report`]: loads finished runs ([`report::SeedRun`]) and writes figures and tables.
//! - [`stats`]: the statistics every table uses ("final" = mean of the last tenth, spreads).
//! - [`carry`]: run folders carried to another machine and back, to go on there.
//! - [`cli`]: the `rdattack experiments run|report|budget` subcommands.

pub mod carry;
pub mod cli;
pub mod grid;
mod plot;
pub mod report;
pub mod runner;
pub mod runplot;
pub mod slurm;
pub mod stats;
