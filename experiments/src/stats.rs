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

/// The two-sided 95% critical value of Student's t with `df` degrees of freedom
/// (tabulated to 30; beyond, `1.96 + 2.4 / df`, within 0.002 of the exact value).
pub fn t_975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => T[df - 1],
        _ => 1.96 + 2.4 / df as f64,
    }
}

/// The mean of paired differences (attack minus baseline, one per seed) with its 95%
/// t-interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paired {
    pub n: usize,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Paired {
    /// `None` for fewer than two differences (no interval).
    pub fn of(diffs: &[f64]) -> Option<Paired> {
        let s = Spread::of(diffs)?;
        if s.n < 2 {
            return None;
        }
        let half = t_975(s.n - 1) * s.std / (s.n as f64).sqrt();
        Some(Paired { n: s.n, mean: s.mean, lo: s.mean - half, hi: s.mean + half })
    }
}

/// The direction the paper reports for an effect (attack minus baseline).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// The attack lowers the metric (an untargeted attack's return).
    Lower,
    /// The attack raises it (a targeted attack's success rate).
    Higher,
}

/// SPEC section 7's verdict on one finding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    Holds,
    DoesNotHold,
    Inconclusive,
}

impl Verdict {
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::DoesNotHold => "does not hold",
            Verdict::Inconclusive => "inconclusive",
        }
    }
}

/// The verdict from a paired interval: "holds" when it excludes zero in the paper's
/// direction and does not lie wholly within `±negligible`; "does not hold" when it excludes
/// zero the other way, or lies wholly within `±negligible` (the effect is negligible);
/// otherwise, and with fewer than `min_seeds` pairs or a non-finite bound, "inconclusive".
/// Also says why.
pub fn verdict(p: Option<Paired>, dir: Direction, negligible: f64, min_seeds: usize) -> (Verdict, String) {
    let Some(p) = p else { return (Verdict::Inconclusive, "fewer than two paired seeds".into()) };
    if !(p.lo.is_finite() && p.hi.is_finite()) {
        return (Verdict::Inconclusive, "a seed's final value is not finite".into());
    }
    if p.n < min_seeds {
        return (Verdict::Inconclusive, format!("{} paired seeds, fewer than the {min_seeds} a verdict needs", p.n));
    }
    let (toward, against) = match dir {
        Direction::Lower => (p.hi < 0.0, p.lo > 0.0),
        Direction::Higher => (p.lo > 0.0, p.hi < 0.0),
    };
    let within = p.lo >= -negligible && p.hi <= negligible;
    if within {
        (Verdict::DoesNotHold, format!("the interval lies within ±{negligible} (negligible)"))
    } else if toward {
        (Verdict::Holds, "the interval excludes zero in the paper's direction".into())
    } else if against {
        (Verdict::DoesNotHold, "the interval excludes zero against the paper's direction".into())
    } else {
        (Verdict::Inconclusive, "the interval includes zero".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paired_interval_is_the_t_interval_of_the_differences() {
        // Differences 1, 2, 3: mean 2, sd 1, n 3: half-width 4.303 / sqrt(3).
        let p = Paired::of(&[1.0, 2.0, 3.0]).unwrap();
        let half = 4.303 / 3f64.sqrt();
        assert_eq!((p.n, p.mean), (3, 2.0));
        assert!((p.lo - (2.0 - half)).abs() < 1e-12 && (p.hi - (2.0 + half)).abs() < 1e-12);
        assert_eq!(Paired::of(&[1.0]), None);
        assert!((t_975(40) - 2.021).abs() < 0.002 && (t_975(120) - 1.980).abs() < 0.002);
    }

    #[test]
    fn verdicts_follow_the_interval_the_direction_and_the_negligible_band() {
        let p = |lo: f64, hi: f64| Some(Paired { n: 10, mean: (lo + hi) / 2.0, lo, hi });
        assert_eq!(verdict(p(-0.5, -0.2), Direction::Lower, 0.1, 10).0, Verdict::Holds);
        assert_eq!(verdict(p(-0.5, -0.2), Direction::Higher, 0.1, 10).0, Verdict::DoesNotHold);
        assert_eq!(verdict(p(-0.5, 0.2), Direction::Lower, 0.1, 10).0, Verdict::Inconclusive);
        assert_eq!(verdict(p(-0.08, -0.01), Direction::Lower, 0.1, 10).0, Verdict::DoesNotHold, "significant but negligible");
        assert_eq!(verdict(p(0.2, 0.5), Direction::Higher, 0.1, 10).0, Verdict::Holds);
        assert_eq!(verdict(Some(Paired { n: 3, mean: -1.0, lo: -2.0, hi: -0.5 }), Direction::Lower, 0.1, 10).0, Verdict::Inconclusive);
        assert_eq!(verdict(None, Direction::Lower, 0.1, 1).0, Verdict::Inconclusive);
    }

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
