//! Learning speed from a run's training curve: the env steps it takes to reach a training
//! success rate ([`steps_to_reach`]) and the area under its success curve
//! ([`success_auc`]), together a run's [`LearningSpeed`]. Where every method's evaluation
//! saturates, these are what `paper.md` shows communication buying; [`prob_lower_ci`] is
//! the probability of improvement for measures where less is better.

use super::*;

/// The training success rates whose first crossing [`LearningSpeed`] records.
pub const SPEED_THRESHOLDS: [f64; 2] = [0.9, 0.95];

/// The env steps at which `curve` (bins in env-step order) first reaches `threshold`
/// success: linear between the last bin below it and the first bin at or above it, or
/// the first bin's centre when that bin already is at or above it. `None` when no bin
/// reaches it.
pub fn steps_to_reach(curve: &[CurvePoint], threshold: f64) -> Option<f64> {
    let i = curve.iter().position(|p| p.success_rate >= threshold)?;
    let b = curve[i];
    if i == 0 {
        return Some(b.env_steps);
    }
    let a = curve[i - 1];
    let t = (threshold - a.success_rate) / (b.success_rate - a.success_rate);
    Some(a.env_steps + t * (b.env_steps - a.env_steps))
}

/// The area under the training success curve divided by its span: the trapezoids
/// between the bins' centres over the env steps from the first centre to the last, so a
/// mean training success rate in 0..=1 that rewards learning early. A curve of one bin
/// gives that bin's rate; an empty curve `None`.
pub fn success_auc(curve: &[CurvePoint]) -> Option<f64> {
    let (first, last) = (curve.first()?, curve.last()?);
    let span = last.env_steps - first.env_steps;
    if curve.len() == 1 || span <= 0.0 {
        return Some(curve.iter().map(|p| p.success_rate).sum::<f64>() / curve.len() as f64);
    }
    let area: f64 = curve
        .windows(2)
        .map(|w| (w[1].env_steps - w[0].env_steps) * (w[0].success_rate + w[1].success_rate) / 2.0)
        .sum();
    Some(area / span)
}

/// One run's learning speed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LearningSpeed {
    /// Per [`SPEED_THRESHOLDS`]: the env steps to reach it ([`steps_to_reach`]), or the
    /// run's whole training budget when it never did (right-censored: a lower bound on
    /// what it would have taken, and worse than any run that got there).
    pub steps_to: [f64; 2],
    /// Per [`SPEED_THRESHOLDS`]: whether the run reached it within its budget.
    pub reached: [bool; 2],
    /// [`success_auc`].
    pub auc: f64,
}

impl LearningSpeed {
    /// The speed of a run whose training curve is `curve` and whose training budget was
    /// `budget` env steps; `None` for an empty curve.
    pub fn of(curve: &[CurvePoint], budget: f64) -> Option<Self> {
        let auc = success_auc(curve)?;
        let at = SPEED_THRESHOLDS.map(|t| steps_to_reach(curve, t));
        Some(Self {
            steps_to: at.map(|s| s.unwrap_or(budget)),
            reached: at.map(|s| s.is_some()),
            auc,
        })
    }

    /// The speed of a recorded run, from its curve ([`training_curve`]) and its training
    /// env steps; `None` (logged) when the run has no readable curve.
    pub fn of_run(run: &RunRecord) -> Option<Self> {
        match training_curve(&run.run_dir, CURVE_BINS) {
            Ok(c) => Self::of(&c, run.env_steps as f64),
            Err(e) => {
                tracing::debug!(error = format!("{e:#}"), "no learning speed");
                None
            }
        }
    }
}

/// The probability of improvement of X over Y on a measure where less is better (env
/// steps to a threshold): P(a run of X scores below a run of Y), ties one half, with its
/// 95 % bootstrap interval ([`stats::prob_improvement_ci`] on the negated scores).
pub fn prob_lower_ci(x: &[f64], y: &[f64], samples: usize, seed: u64) -> Estimate {
    let neg = |v: &[f64]| v.iter().map(|a| -a).collect::<Vec<f64>>();
    stats::prob_improvement_ci(&neg(x), &neg(y), samples, seed)
}

/// The IQM of `xs` with its 95 % stratified-bootstrap interval, drawn as every table of
/// the reports draws it; `None` without a value.
pub fn iqm_estimate(xs: &[f64]) -> Option<Estimate> {
    (!xs.is_empty()).then(|| stats::iqm_ci(xs, stats::BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED))
}

/// [`stats::prob_improvement_ci`] (more is better) as every table of the reports draws
/// it; `None` when either side has no value.
pub fn improvement_estimate(x: &[f64], y: &[f64]) -> Option<Estimate> {
    (!x.is_empty() && !y.is_empty())
        .then(|| stats::prob_improvement_ci(x, y, stats::BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED))
}

/// [`prob_lower_ci`] as every table of the reports draws it; `None` when either side has
/// no value.
pub fn lower_estimate(x: &[f64], y: &[f64]) -> Option<Estimate> {
    (!x.is_empty() && !y.is_empty())
        .then(|| prob_lower_ci(x, y, stats::BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(points: &[(f64, f64)]) -> Vec<CurvePoint> {
        points
            .iter()
            .map(|&(x, s)| CurvePoint {
                env_steps: x,
                success_rate: s,
                mean_return: 0.0,
                episodes: 10,
            })
            .collect()
    }

    #[test]
    fn steps_to_reach_interpolates_to_the_first_crossing() {
        let c = curve(&[(10.0, 0.5), (20.0, 0.8), (30.0, 1.0), (40.0, 0.7)]);
        let close = |got: Option<f64>, want: f64| {
            assert!(
                got.is_some_and(|g| (g - want).abs() < 1e-9),
                "{got:?} ≠ {want}"
            )
        };
        // 0.9 lies halfway between 0.8 (at 20) and 1.0 (at 30).
        close(steps_to_reach(&c, 0.9), 25.0);
        // 0.95: three quarters of the way.
        close(steps_to_reach(&c, 0.95), 27.5);
        // A bin exactly at the threshold is the crossing.
        assert_eq!(steps_to_reach(&c, 0.8), Some(20.0));
        // Already there in the first bin: its centre.
        assert_eq!(steps_to_reach(&c, 0.4), Some(10.0));
        assert_eq!(steps_to_reach(&c, 1.01), None);
        assert_eq!(steps_to_reach(&[], 0.9), None);
        // The first crossing counts, not the last: a run that falls back is not reset.
        let spike = curve(&[(10.0, 0.0), (20.0, 0.95), (30.0, 0.2), (40.0, 1.0)]);
        close(steps_to_reach(&spike, 0.9), 10.0 + 0.9 / 0.95 * 10.0);
    }

    #[test]
    fn the_auc_is_the_mean_success_over_the_span() {
        // Trapezoids: 0→1 over [0, 1] gives 0.5, 1→1 over [1, 2] gives 1; 1.5 / 2.
        assert_eq!(
            success_auc(&curve(&[(0.0, 0.0), (1.0, 1.0), (2.0, 1.0)])),
            Some(0.75)
        );
        // Uneven bins (one left out): 0.5 + 2 over a span of 3.
        assert_eq!(
            success_auc(&curve(&[(0.0, 0.0), (1.0, 1.0), (3.0, 1.0)])),
            Some(2.5 / 3.0)
        );
        // Earlier learning, larger area: the same end, reached sooner.
        let late = success_auc(&curve(&[(0.0, 0.0), (1.0, 0.0), (2.0, 1.0)])).unwrap();
        assert_eq!(late, 0.25);
        assert_eq!(success_auc(&curve(&[(5.0, 0.3)])), Some(0.3));
        assert_eq!(success_auc(&[]), None);
    }

    #[test]
    fn a_run_that_never_reaches_a_threshold_counts_its_budget() {
        let c = curve(&[(100.0, 0.2), (300.0, 0.92), (500.0, 0.93)]);
        let s = LearningSpeed::of(&c, 600.0).unwrap();
        // 0.9: 100 + (0.7 / 0.72) · 200.
        assert!(
            (s.steps_to[0] - (100.0 + 0.7 / 0.72 * 200.0)).abs() < 1e-9,
            "{s:?}"
        );
        assert_eq!(s.reached, [true, false]);
        assert_eq!(s.steps_to[1], 600.0);
        // (0.2 + 0.92) / 2 · 200 + (0.92 + 0.93) / 2 · 200 = 112 + 185, over 400.
        assert!((s.auc - 297.0 / 400.0).abs() < 1e-12, "{s:?}");
        assert_eq!(LearningSpeed::of(&[], 600.0), None);
    }

    #[test]
    fn fewer_steps_is_the_improvement_and_two_censored_runs_tie() {
        // X = {100, 200}, Y = {150, 300 (never reached: its budget)}: X lower in
        // (100, 150), (100, 300), (200, 300), not in (200, 150) → 3 / 4.
        let p = prob_lower_ci(&[100.0, 200.0], &[150.0, 300.0], 500, 1);
        assert_eq!(p.point, 0.75);
        assert!(p.lo <= p.point && p.point <= p.hi, "{p:?}");
        // Both runs censored at the same budget: a tie, one half.
        assert_eq!(prob_lower_ci(&[300.0], &[300.0], 100, 1).point, 0.5);
        // X always faster: 1 with a degenerate interval; the other way round 0.
        let p = prob_lower_ci(&[1.0, 2.0], &[5.0, 6.0, 7.0], 500, 1);
        assert_eq!((p.point, p.lo, p.hi), (1.0, 1.0, 1.0));
        assert_eq!(prob_lower_ci(&[5.0, 6.0], &[1.0, 2.0], 500, 1).point, 0.0);
        assert_eq!(lower_estimate(&[], &[1.0]), None);
        assert_eq!(improvement_estimate(&[1.0], &[]), None);
        assert_eq!(iqm_estimate(&[]), None);
        assert_eq!(iqm_estimate(&[2.0, 2.0]).map(|e| e.point), Some(2.0));
    }
}
