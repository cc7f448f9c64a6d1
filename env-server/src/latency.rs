//! A fixed-size histogram of lock-step latencies, so that a run of any length measures its
//! p50/p99 in constant memory (a `Vec` of every sample grew by 4 bytes per lock-step:
//! 400 MB over 100M lock-steps).
//!
//! Latencies below 4,096 µs are counted exactly (1 µs buckets); above that, 64 buckets per
//! doubling (≤ 1.1% wide) up to `u32::MAX` µs. Quantiles use the same rank as sorting all
//! samples and taking `sorted[round((n − 1)·p)]`, so below 4,096 µs they are exact.

/// Exactly counted range, µs.
const FINE: usize = 4096;
/// Buckets per doubling above [`FINE`].
const PER_OCTAVE: f64 = 64.0;
/// Doublings from [`FINE`] to 2^32 µs.
const OCTAVES: usize = 20;

/// Lock-step latency histogram (µs).
#[derive(Clone, Debug)]
pub struct LatencyHist {
    counts: Vec<u64>,
    n: u64,
}

impl Default for LatencyHist {
    fn default() -> Self {
        Self {
            counts: vec![0; FINE + OCTAVES * PER_OCTAVE as usize + 1],
            n: 0,
        }
    }
}

impl LatencyHist {
    /// Counts one latency.
    pub fn record(&mut self, us: u32) {
        let i = bucket(us).min(self.counts.len() - 1);
        self.counts[i] += 1;
        self.n += 1;
    }

    /// Samples counted.
    pub fn len(&self) -> u64 {
        self.n
    }

    /// Whether nothing was counted.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The `p` quantile (0..=1), µs: exact below 4,096 µs, else the lower edge of its
    /// bucket. `None` when empty.
    pub fn quantile(&self, p: f64) -> Option<f64> {
        if self.n == 0 {
            return None;
        }
        let rank = ((self.n - 1) as f64 * p.clamp(0.0, 1.0)).round() as u64;
        let mut seen = 0u64;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen > rank {
                return Some(lower_edge(i));
            }
        }
        None
    }
}

fn bucket(us: u32) -> usize {
    let v = us as usize;
    if v < FINE {
        return v;
    }
    FINE + ((v as f64 / FINE as f64).log2() * PER_OCTAVE).floor() as usize
}

fn lower_edge(i: usize) -> f64 {
    if i < FINE {
        return i as f64;
    }
    (FINE as f64 * 2f64.powf((i - FINE) as f64 / PER_OCTAVE)).ceil()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn sorted_quantile(v: &mut [u32], p: f64) -> f64 {
        v.sort_unstable();
        v[((v.len() - 1) as f64 * p).round() as usize] as f64
    }

    #[test]
    fn exact_below_the_fine_range_like_sorting() {
        let mut r = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        for n in [1usize, 2, 7, 100, 10_001] {
            let mut v: Vec<u32> = (0..n).map(|_| r.random_range(0..4096)).collect();
            let mut h = LatencyHist::default();
            v.iter().for_each(|&x| h.record(x));
            assert_eq!(h.len(), n as u64);
            for p in [0.0, 0.5, 0.9, 0.99, 1.0] {
                assert_eq!(
                    h.quantile(p),
                    Some(sorted_quantile(&mut v, p)),
                    "n {n} p {p}"
                );
            }
        }
    }

    #[test]
    fn within_one_percent_above_it() {
        let mut r = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        let mut v: Vec<u32> = (0..5000).map(|_| r.random_range(0..2_000_000)).collect();
        v.push(u32::MAX);
        let mut h = LatencyHist::default();
        v.iter().for_each(|&x| h.record(x));
        for p in [0.5, 0.99, 1.0] {
            let (got, want) = (h.quantile(p).unwrap(), sorted_quantile(&mut v, p));
            assert!(got <= want && got >= want * 0.989, "p {p}: {got} vs {want}");
        }
        assert!(LatencyHist::default().quantile(0.5).is_none());
    }
}
