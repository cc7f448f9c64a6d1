//! Aggregate statistics over seeds that a reviewer accepts, after rliable (Agarwal et al.,
//! 2021) and the MARL evaluation protocol of Gorsane et al. (2022): the interquartile mean
//! (IQM) with a 95 % stratified-bootstrap confidence interval, and the probability of
//! improvement of one method over another with its own bootstrap interval.
//!
//! Every function is deterministic: the bootstrap draws from a generator seeded by the
//! caller, so a report written twice from the same runs is the same.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// Bootstrap resamples behind every interval in the reports.
pub const BOOTSTRAP_SAMPLES: usize = 2000;

/// A point estimate with a two-sided 95 % confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Estimate {
    /// The estimate on the runs themselves.
    pub point: f64,
    /// 2.5th percentile of the bootstrap distribution.
    pub lo: f64,
    /// 97.5th percentile of the bootstrap distribution.
    pub hi: f64,
}

/// The interquartile mean: the mean of the middle half of `xs`, after dropping the
/// ⌊n/4⌋ lowest and ⌊n/4⌋ highest values (as `scipy.stats.trim_mean(xs, 0.25)`, which
/// rliable uses). NaN for no values.
pub fn iqm(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// The percentile `q` (0..=1) of sorted `v`, linearly interpolated (numpy's default).
fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let pos = q * (v.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    if i + 1 < v.len() {
        v[i] + frac * (v[i + 1] - v[i])
    } else {
        v[i]
    }
}

/// `stat` over bootstrap resamples of each task's runs (a resample draws, for every task
/// separately, as many runs as it has, with replacement: the stratified bootstrap).
fn bootstrap(
    tasks: &[&[f64]],
    samples: usize,
    seed: u64,
    stat: impl Fn(&[Vec<f64>]) -> f64,
) -> (f64, f64) {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut out: Vec<f64> = (0..samples)
        .map(|_| {
            let drawn: Vec<Vec<f64>> = tasks
                .iter()
                .map(|runs| {
                    (0..runs.len())
                        .map(|_| runs[rng.random_range(0..runs.len())])
                        .collect()
                })
                .collect();
            stat(&drawn)
        })
        .filter(|x| x.is_finite())
        .collect();
    out.sort_by(f64::total_cmp);
    (percentile(&out, 0.025), percentile(&out, 0.975))
}

/// The IQM of `runs` (one score per seed) with its 95 % bootstrap interval over `samples`
/// resamples drawn from `seed`.
pub fn iqm_ci(runs: &[f64], samples: usize, seed: u64) -> Estimate {
    let (lo, hi) = bootstrap(&[runs], samples, seed, |d| iqm(&d[0]));
    Estimate {
        point: iqm(runs),
        lo,
        hi,
    }
}

/// P(X > Y): the chance that a run of X scores above a run of Y, ties counting one half
/// (the Mann–Whitney U statistic over m·n). NaN when either has no runs.
pub fn prob_improvement(x: &[f64], y: &[f64]) -> f64 {
    if x.is_empty() || y.is_empty() {
        return f64::NAN;
    }
    let mut s = 0.0;
    for &a in x {
        for &b in y {
            s += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    s / (x.len() * y.len()) as f64
}

/// [`prob_improvement`] with its 95 % bootstrap interval (X's and Y's runs resampled
/// independently).
pub fn prob_improvement_ci(x: &[f64], y: &[f64], samples: usize, seed: u64) -> Estimate {
    let (lo, hi) = bootstrap(&[x, y], samples, seed, |d| prob_improvement(&d[0], &d[1]));
    Estimate {
        point: prob_improvement(x, y),
        lo,
        hi,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_by_hand() {
        // n = 8: drop the 2 lowest and 2 highest; the mean of 3, 4, 5, 6.
        assert_eq!(iqm(&[8.0, 1.0, 3.0, 100.0, 4.0, 5.0, 6.0, -50.0]), 4.5);
        // n = 5: drop one at each end.
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 50.0]), 3.0);
        // n < 4 drops nothing.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        assert!(iqm(&[]).is_nan());
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 1.0), 4.0);
        // numpy.percentile([1, 2, 3, 4], 50) = 2.5; 2.5 % → 1 + 0.075.
        assert_eq!(percentile(&v, 0.5), 2.5);
        assert!((percentile(&v, 0.025) - 1.075).abs() < 1e-12);
    }

    #[test]
    fn probability_of_improvement_by_hand() {
        // x = {1, 3}, y = {2, 3}: pairs (1,2) 0, (1,3) 0, (3,2) 1, (3,3) ½ → 1.5 / 4.
        assert_eq!(prob_improvement(&[1.0, 3.0], &[2.0, 3.0]), 0.375);
        assert_eq!(prob_improvement(&[5.0], &[1.0, 2.0]), 1.0);
        assert_eq!(prob_improvement(&[1.0, 1.0], &[1.0]), 0.5);
        assert!(prob_improvement(&[], &[1.0]).is_nan());
    }

    #[test]
    fn intervals_hold_the_estimate_and_collapse_on_constant_runs() {
        let runs = [0.9, 1.0, 0.95, 0.7, 1.0, 0.85, 0.99, 0.93, 0.97, 0.6];
        let e = iqm_ci(&runs, BOOTSTRAP_SAMPLES, 7);
        assert!(e.lo <= e.point && e.point <= e.hi, "{e:?}");
        assert!(e.lo >= 0.6 && e.hi <= 1.0 && e.hi > e.lo, "{e:?}");
        // Deterministic for a seed.
        assert_eq!(e, iqm_ci(&runs, BOOTSTRAP_SAMPLES, 7));
        let flat = iqm_ci(&[0.5; 5], 200, 1);
        assert_eq!((flat.point, flat.lo, flat.hi), (0.5, 0.5, 0.5));
        // X always better than Y: P = 1 with a degenerate interval.
        let p = prob_improvement_ci(&[2.0, 3.0, 4.0], &[0.0, 1.0], 500, 3);
        assert_eq!((p.point, p.lo, p.hi), (1.0, 1.0, 1.0));
        // Overlapping runs: an interval around the point, inside [0, 1].
        let p = prob_improvement_ci(&[1.0, 2.0, 3.0, 4.0], &[2.5, 3.5, 0.5], 2000, 3);
        assert!(
            p.lo < p.point && p.point < p.hi && p.lo >= 0.0 && p.hi <= 1.0,
            "{p:?}"
        );
    }
}
