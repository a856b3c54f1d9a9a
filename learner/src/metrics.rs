//! Metrics as JSON lines with CleanRL-style grouped names (`charts/episodic_return`,
//! `losses/td_loss`, `eval/return`, ...). Every line carries `step` and `episode`.
//! Fields that depend on wall-clock time are named in [`WALL_CLOCK_FIELDS`], so a
//! determinism check can leave them out.

use serde_json::{Map, Value};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::Path;

/// Fields whose values depend on wall-clock time rather than on the seed.
pub const WALL_CLOCK_FIELDS: &[&str] = &["charts/SPS", "time/elapsed_s"];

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

    /// Writes one line: `step`, `episode`, then `fields`.
    pub fn write(&mut self, step: u64, episode: u64, fields: &[(&str, Value)]) -> std::io::Result<()> {
        let mut m = Map::new();
        m.insert("step".into(), step.into());
        m.insert("episode".into(), episode.into());
        for (k, v) in fields {
            m.insert((*k).into(), v.clone());
        }
        serde_json::to_writer(&mut self.out, &Value::Object(m))?;
        self.out.write_all(b"\n")
    }

    /// Flushes to disk.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
