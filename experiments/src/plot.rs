//! PNG figures: one row of panels per experiment, one line per run (mean over seeds) with
//! a shaded band from the lowest to the highest seed.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;

use crate::report::Band;

pub struct PanelData {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub lines: Vec<(String, Band)>,
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(0, 0, 0),
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

/// Fonts searched for the figures' text (Debian's fonts-dejavu-core, which `make setup` installs).
const FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    let r = REGISTERED.get_or_init(|| {
        let candidates = std::env::var("RDATTACK_FONT").ok().into_iter().chain(FONTS.iter().map(|s| s.to_string()));
        let Some(bytes) = candidates.filter_map(|p| std::fs::read(p).ok()).next() else {
            return Err(format!(
                "no font for the figures: install Debian's fonts-dejavu-core (`make setup` does) or set RDATTACK_FONT to a .ttf file (looked in {})",
                FONTS.join(", ")
            ));
        };
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| "the font file is not a TrueType font".to_string())
    });
    r.clone().map_err(|e| anyhow!(e))
}

/// Draws the panels side by side into `path`.
pub fn draw(path: &Path, title: &str, panels: &[PanelData]) -> Result<()> {
    register_font()?;
    let (w, h) = (620u32, 460u32);
    let width = w * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, h + 40)).into_drawing_area();
    let err = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
    root.fill(&WHITE).map_err(err)?;
    let (head, body) = root.split_vertically(40);
    // A title that fits the width: about 0.55 em per character.
    let size = (width as f64 / (title.chars().count() as f64 * 0.55)).clamp(11.0, 20.0);
    head.titled(title, ("sans-serif", size)).map_err(err)?;
    let areas = body.split_evenly((1, panels.len().max(1)));
    for (area, p) in areas.iter().zip(panels) {
        let pts = p.lines.iter().flat_map(|(_, b)| b.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for &(x, _, lo, hi) in pts {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(lo);
            y1 = y1.max(hi);
        }
        if !x0.is_finite() {
            area.titled(&format!("{}: no data", p.title), ("sans-serif", 16)).map_err(err)?;
            continue;
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let pad = ((y1 - y0) * 0.08).max(0.05);
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(p.x_label.as_str())
            .y_desc(&p.y_label)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.2}"))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(err)?;
        for (i, (label, band)) in p.lines.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            let mut poly: Vec<(f64, f64)> = band.iter().map(|b| (b.0, b.3)).collect();
            poly.extend(band.iter().rev().map(|b| (b.0, b.2)));
            chart.draw_series(std::iter::once(Polygon::new(poly, c.mix(0.12).filled()))).map_err(err)?;
            chart
                .draw_series(LineSeries::new(band.iter().map(|b| (b.0, b.1)), c.stroke_width(2)))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(err)?;
    }
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
