//! The statistics of every table (the report's, `rdattack sweep`'s and `rdattack demo`'s),
//! written once.

/// Mean and spread over seeds of a per-seed figure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    /// Sample standard deviation (0 for one seed).
    pub std: f64,
    pub n: usize,
}

impl Spread {
    pub fn of(xs: &[f64]) -> Option<Spread> {
        let m = mean(xs)?;
        let n = xs.len();
        let var = if n > 1 { xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
        Some(Spread { mean: m, std: var.sqrt(), n })
    }
}

/// The mean; `None` for no values.
pub fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// The mean of the values from fraction `from` of the way in (0.8: the last fifth); `None`
/// when that leaves nothing.
pub fn tail_mean(xs: &[f64], from: f64) -> Option<f64> {
    mean(&xs[((xs.len() as f64 * from) as usize).min(xs.len())..])
}

/// "Final": the mean over the last tenth of the points (at least one).
pub fn final_value(points: &[(f64, f64)]) -> Option<f64> {
    if points.is_empty() {
        return None;
    }
    let k = (points.len() / 10).max(1);
    mean(&points[points.len() - k..].iter().map(|p| p.1).collect::<Vec<_>>())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tail_mean_starts_at_its_fraction() {
        let xs: Vec<f64> = (0..10).map(f64::from).collect();
        assert_eq!(tail_mean(&xs, 0.8), Some(8.5));
        assert_eq!(tail_mean(&xs, 0.0), Some(4.5));
        assert_eq!(tail_mean(&[1.0, 2.0], 0.8), Some(2.0));
        assert_eq!(tail_mean(&[], 0.8), None);
        assert_eq!(mean(&[]), None);
    }
}
