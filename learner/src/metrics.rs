//! Metrics as JSON lines with CleanRL-style grouped names (`charts/episodic_return`,
//! `losses/td_loss`, `eval/return`, ...). Every line carries `step` and `episode`.
//! Fields that depend on wall-clock time are named in
//! [`common::records::WALL_CLOCK_FIELDS`], so a determinism check can leave them out.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::Path;

/// Appends JSON lines to `metrics.jsonl`.
pub struct Metrics {
    out: BufWriter<File>,
}

impl Metrics {
    /// Opens (appending, so a resumed run continues the file) `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let f = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Metrics { out: BufWriter::new(f) })
    }

    /// Writes one typed row ([`common::records::EvalRow`], `EpisodeRow`, `TrainRow`): its
    /// fields in name order (a `serde_json::Map` is sorted).
    pub fn write_row<T: serde::Serialize>(&mut self, row: &T) -> std::io::Result<()> {
        let v = serde_json::to_value(row).map_err(std::io::Error::other)?;
        serde_json::to_writer(&mut self.out, &v)?;
        self.out.write_all(b"\n")
    }

    /// Flushes to disk.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
