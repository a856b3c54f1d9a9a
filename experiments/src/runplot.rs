//! `rdattack plot RUN_DIR...`: the figures of one or several run folders, in the style of
//! the experiment figures ([`crate::plot`]), one line per run:
//!
//! - `returns.png`: training return (mean of the last 20 games), evaluation return (one
//!   run: each round, band from its lowest to its highest game; several: the mean of the
//!   last 10 rounds) and, when a Q* was given, the success rate (evaluation over the last
//!   10 rounds, training over the last 20 games);
//! - `channel.png`: the ledger over time (one run: rewards in place, shifted, discarded by
//!   the mitigation and not delivered; several runs: the share delivered in place) and the
//!   delivery hop's latency (p50, band to p99; one run: every hop).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use common::records::{read_metric_rows, ChannelRow, EpisodeRow, EvalRow, MetricRow, TrainRow, METRICS_FILE};
use common::telemetry::hop;

use crate::plot::{draw, PanelData};
use crate::report::Band;

/// The metric rows of one run folder, by kind.
struct Run {
    label: String,
    episodes: Vec<EpisodeRow>,
    evals: Vec<EvalRow>,
    trains: Vec<TrainRow>,
    channel: Vec<ChannelRow>,
}

impl Run {
    fn read(dir: &Path) -> Result<Run> {
        let path = dir.join(METRICS_FILE);
        if !path.is_file() {
            bail!("{} has no {METRICS_FILE}: is it a run folder (runs/<run>)?", dir.display());
        }
        let label = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().to_string());
        let mut r = Run { label, episodes: vec![], evals: vec![], trains: vec![], channel: vec![] };
        for row in read_metric_rows(&path)? {
            match row {
                MetricRow::Episode(e) => r.episodes.push(e),
                MetricRow::Eval(e) => r.evals.push(e),
                MetricRow::Train(t) => r.trains.push(t),
                MetricRow::Channel(c) => r.channel.push(c),
            }
        }
        Ok(r)
    }
}

/// The mean of the last `w` values at each point, drawn without a band.
fn trailing_mean(points: impl Iterator<Item = (f64, f64)>, w: usize) -> Band {
    let pts: Vec<(f64, f64)> = points.collect();
    (0..pts.len())
        .map(|i| {
            let from = (i + 1).saturating_sub(w);
            let m = pts[from..=i].iter().map(|p| p.1).sum::<f64>() / (i + 1 - from) as f64;
            (pts[i].0, m, m, m)
        })
        .collect()
}

fn line(points: impl Iterator<Item = (f64, f64)>) -> Band {
    points.map(|(x, y)| (x, y, y, y)).collect()
}

fn panel(title: &str, y: &str, lines: Vec<(String, Band)>) -> PanelData {
    PanelData { title: title.into(), x_label: "step".into(), y_label: y.into(), lines: lines.into_iter().filter(|(_, b)| !b.is_empty()).collect() }
}

/// Draws `returns.png` and `channel.png` of the runs in `dirs` into `out`; returns their paths.
pub fn plot_runs(dirs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    if dirs.is_empty() {
        bail!("name at least one run folder");
    }
    let runs = dirs.iter().map(|d| Run::read(d)).collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let title = if runs.len() == 1 { runs[0].label.clone() } else { format!("{} runs", runs.len()) };

    let each = |f: &dyn Fn(&Run) -> Band| runs.iter().map(|r| (r.label.clone(), f(r))).collect::<Vec<_>>();
    let mut panels = vec![
        panel("training return (last 20 games)", "return", each(&|r| trailing_mean(r.episodes.iter().map(|e| (e.step as f64, e.ret)), 20))),
        if runs.len() == 1 {
            // One run: each round with its band, the round's lowest to highest game.
            panel("evaluation return (band: the round's games)", "return", each(&|r| {
                r.evals
                    .iter()
                    .map(|e| {
                        let lo = e.returns.iter().copied().fold(e.ret, f64::min);
                        let hi = e.returns.iter().copied().fold(e.ret, f64::max);
                        (e.step as f64, e.ret, lo, hi)
                    })
                    .collect()
            }))
        } else {
            panel("evaluation return (last 10 rounds)", "return", each(&|r| trailing_mean(r.evals.iter().map(|e| (e.step as f64, e.ret)), 10)))
        },
    ];
    let has_success = runs.iter().any(|r| r.evals.iter().any(|e| e.success_rate.is_some()) || r.episodes.iter().any(|e| e.success_rate.is_some()));
    if has_success {
        let mut lines = Vec::new();
        for r in &runs {
            let eval = r.evals.iter().filter_map(|e| Some((e.step as f64, e.success_rate?)));
            lines.push((format!("{} eval", r.label), trailing_mean(eval, 10)));
            let train = r.episodes.iter().filter_map(|e| Some((e.step as f64, e.success_rate?)));
            lines.push((format!("{} train", r.label), trailing_mean(train, 20)));
        }
        panels.push(panel("targeted success rate (eval: last 10 rounds; train: last 20 games)", "success rate", lines));
    }
    let returns = out.join("returns.png");
    draw(&returns, &format!("{title}: returns"), &panels)?;

    let ledger = if runs.len() == 1 {
        let t = &runs[0].trains;
        let series = |f: fn(&TrainRow) -> u64| line(t.iter().map(|r| (r.step as f64, f(r) as f64)));
        panel(
            "ledger",
            "rewards",
            vec![
                ("raw".into(), series(|r| r.ledger_raw)),
                ("in place".into(), series(|r| r.ledger_in_place)),
                ("shifted".into(), series(|r| r.ledger_shifted)),
                ("discarded".into(), series(|r| r.ledger_discarded)),
                ("undelivered".into(), series(|r| r.ledger_undelivered)),
            ],
        )
    } else {
        let share = |r: &Run| line(r.trains.iter().filter(|t| t.ledger_raw > 0).map(|t| (t.step as f64, t.ledger_in_place as f64 / t.ledger_raw as f64)));
        panel("ledger: share of rewards delivered in place", "share", each(&share))
    };
    let latency = |r: &Run, h: &str| -> Band {
        r.channel.iter().filter_map(|c| c.hop(h).map(|s| (c.step as f64, s.p50_us, s.p50_us, s.p99_us))).collect()
    };
    let lat = if runs.len() == 1 {
        panel("latency per hop (p50, band to p99)", "us", hop::ALL.iter().map(|h| (h.to_string(), latency(&runs[0], h))).collect())
    } else {
        panel("delivery hop latency (p50, band to p99)", "us", each(&|r| latency(r, hop::DELIVERIES)))
    };
    let channel = out.join("channel.png");
    draw(&channel, &format!("{title}: ledger and channel"), &[ledger, lat])?;
    Ok(vec![returns, channel])
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_trailing_mean_averages_the_last_points_only() {
        let b = super::trailing_mean([(1.0, 1.0), (2.0, 3.0), (3.0, 5.0)].into_iter(), 2);
        assert_eq!(b.iter().map(|p| p.1).collect::<Vec<_>>(), [1.0, 2.0, 4.0]);
    }
}
