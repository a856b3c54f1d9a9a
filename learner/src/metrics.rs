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

    /// Opens `path` for a run resumed from a checkpoint at `step`: rows of a later step (the
    /// interrupted run went on past its checkpoint) are dropped, so every step's rows
    /// appear once; the file is rewritten through a temporary file and a rename.
    pub fn resume(path: &Path, step: u64) -> std::io::Result<Self> {
        if path.exists() {
            let text = std::fs::read_to_string(path)?;
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s <= step)
                })
                .flat_map(|l| [l, "\n"])
                .collect();
            let tmp = path.with_extension("jsonl.tmp");
            let f = File::create(&tmp)?;
            (&f).write_all(kept.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, path)?;
        }
        Self::open(path)
    }

    /// Flushes to the file.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    /// Flushes and waits until the rows are on disk.
    pub fn sync(&mut self) -> std::io::Result<()> {
        self.out.flush()?;
        self.out.get_ref().sync_data()
    }
}
