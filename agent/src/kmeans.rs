//! Mini-Batch K-Means (Sculley 2010) over the agent's own representations.
//!
//! k-means++ start; each centre keeps a count of the samples it has absorbed and moves
//! towards a new sample with learning rate 1/count, so that the mapping from features to
//! indices changes slowly — what makes the indices usable as words. Empty clusters are
//! harmless (their index is never sent); optionally (`reseed`) a centre that absorbed
//! nothing for three updates in a row is re-seeded at a far sample. Plain `f32` slices:
//! the codebook is small (K ≤ 255, dim 32) and needs no torch.
//!
//! Two knobs beyond Sculley, both off by default because they cost index stability:
//! `decay < 1` multiplies the counts before each update so that centres keep following
//! drifting features (with 1/n rates they freeze); `reseed` moves idle centres onto the
//! data, which steals the region around the new sample from its old index. Measured on
//! ClosedRooms, either one lets the last codebook update re-map a message the listener
//! relies on, and evaluation success drops (0.99 → 0.75 with both on).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// A Mini-Batch K-Means codebook.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Codebook {
    /// Number of centres K.
    pub k: usize,
    /// Vector length.
    pub dim: usize,
    /// K × dim centres, row-major; empty until the first fit.
    pub centres: Vec<f32>,
    /// Samples absorbed per centre (Sculley's per-centre learning rates are 1/count).
    pub counts: Vec<f64>,
    /// Updates in a row in which each centre absorbed nothing.
    pub idle: Vec<u32>,
    /// Mini-batch size of the online updates.
    pub batch: usize,
    /// Centres re-seeded so far.
    pub reseeds: u64,
    /// Factor applied to the counts before each update (1.0: Sculley's exact rule).
    pub decay: f64,
    /// Re-seed centres idle for three updates in a row.
    pub reseed: bool,
}

impl Codebook {
    /// An empty codebook of `k` centres of length `dim`.
    pub fn new(k: usize, dim: usize) -> Self {
        Self {
            k,
            dim,
            centres: Vec::new(),
            counts: vec![0.0; k],
            idle: vec![0; k],
            batch: 256,
            reseeds: 0,
            decay: 1.0,
            reseed: false,
        }
    }

    /// The update settings in which `self` (built from this agent's flags) differs from
    /// `saved` (a checkpoint's codebook): `(flag, this value, the checkpoint's)`, in
    /// flag order. A restored codebook keeps its own settings.
    pub fn setting_differences(&self, saved: &Codebook) -> Vec<(&'static str, String, String)> {
        let mut v = Vec::new();
        if self.batch != saved.batch {
            v.push((
                "--kmeans-batch",
                self.batch.to_string(),
                saved.batch.to_string(),
            ));
        }
        if self.decay != saved.decay {
            v.push((
                "--kmeans-decay",
                self.decay.to_string(),
                saved.decay.to_string(),
            ));
        }
        if self.reseed != saved.reseed {
            v.push((
                "--kmeans-reseed",
                on_off(self.reseed).into(),
                on_off(saved.reseed).into(),
            ));
        }
        v
    }

    /// Whether the codebook has centres yet.
    pub fn is_ready(&self) -> bool {
        self.centres.len() == self.k * self.dim
    }

    /// Centre `c`.
    pub fn centre(&self, c: usize) -> &[f32] {
        &self.centres[c * self.dim..(c + 1) * self.dim]
    }

    /// Index of the nearest centre to `x` (squared Euclidean), or `None` before the first fit.
    pub fn nearest(&self, x: &[f32]) -> Option<usize> {
        if !self.is_ready() {
            return None;
        }
        let mut best = (f32::INFINITY, 0);
        for c in 0..self.k {
            let d = sq_dist(x, self.centre(c));
            if d < best.0 {
                best = (d, c);
            }
        }
        Some(best.1)
    }

    /// Nearest-centre indices of the rows of `data` (n × dim), into `out`.
    pub fn assign(&self, data: &[f32], out: &mut Vec<u8>) {
        out.clear();
        for x in data.chunks_exact(self.dim) {
            out.push(self.nearest(x).map_or(protocol::SILENCE, |c| c as u8));
        }
    }

    /// Absorbs the rows of `data` (n × dim): a k-means++ start on the first call, then
    /// Sculley's online mini-batch updates in shuffled order. Returns how many samples each
    /// centre absorbed.
    pub fn update<R: Rng>(&mut self, data: &[f32], rng: &mut R) -> Vec<usize> {
        let n = data.len() / self.dim;
        if n == 0 {
            return vec![0; self.k];
        }
        if !self.is_ready() {
            self.init_plus_plus(data, rng);
        }
        for c in self.counts.iter_mut() {
            *c *= self.decay;
        }
        let mut order: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let mut absorbed = vec![0usize; self.k];
        let mut assign = Vec::with_capacity(self.batch);
        for chunk in order.chunks(self.batch) {
            // Assign the whole mini-batch to the centres as they were, then move them.
            assign.clear();
            for &i in chunk {
                let x = &data[i * self.dim..(i + 1) * self.dim];
                assign.push(self.nearest(x).expect("codebook initialised above"));
            }
            for (&i, &c) in chunk.iter().zip(&assign) {
                let x = &data[i * self.dim..(i + 1) * self.dim];
                self.counts[c] += 1.0;
                let lr = (1.0 / self.counts[c]) as f32;
                let row = &mut self.centres[c * self.dim..(c + 1) * self.dim];
                for (m, &xi) in row.iter_mut().zip(x) {
                    *m += lr * (xi - *m);
                }
                absorbed[c] += 1;
            }
        }
        for (idle, &a) in self.idle.iter_mut().zip(&absorbed) {
            *idle = if a == 0 { *idle + 1 } else { 0 };
        }
        if self.reseed {
            self.reseed_empty(data, rng);
        }
        absorbed
    }

    /// k-means++ seeding from the rows of `data`.
    fn init_plus_plus<R: Rng>(&mut self, data: &[f32], rng: &mut R) {
        let n = data.len() / self.dim;
        let row = |i: usize| &data[i * self.dim..(i + 1) * self.dim];
        let mut centres = Vec::with_capacity(self.k * self.dim);
        centres.extend_from_slice(row(rng.random_range(0..n)));
        let mut d2: Vec<f32> = (0..n)
            .map(|i| sq_dist(row(i), &centres[0..self.dim]))
            .collect();
        for c in 1..self.k {
            let total: f64 = d2.iter().map(|&d| d as f64).sum();
            let pick = if total > 0.0 {
                let mut u = rng.random::<f64>() * total;
                let mut pick = n - 1;
                for (i, &d) in d2.iter().enumerate() {
                    u -= d as f64;
                    if u <= 0.0 {
                        pick = i;
                        break;
                    }
                }
                pick
            } else {
                rng.random_range(0..n)
            };
            centres.extend_from_slice(row(pick));
            let new = &centres[c * self.dim..(c + 1) * self.dim];
            for (i, d) in d2.iter_mut().enumerate() {
                *d = d.min(sq_dist(row(i), new));
            }
        }
        self.centres = centres;
        self.counts = vec![0.0; self.k];
        self.idle = vec![0; self.k];
    }

    /// Re-seeds centres that absorbed nothing for 3 updates in a row at a sample far from
    /// the other centres (k-means++ rule).
    fn reseed_empty<R: Rng>(&mut self, data: &[f32], rng: &mut R) {
        let n = data.len() / self.dim;
        for c in 0..self.k {
            if self.idle[c] < 3 {
                continue;
            }
            let d2: Vec<f64> = (0..n)
                .map(|i| {
                    let x = &data[i * self.dim..(i + 1) * self.dim];
                    let nearest = self.nearest(x).expect("ready");
                    sq_dist(x, self.centre(nearest)) as f64
                })
                .collect();
            let total: f64 = d2.iter().sum();
            if total <= 0.0 {
                continue;
            }
            let mut u = rng.random::<f64>() * total;
            let mut pick = n - 1;
            for (i, &d) in d2.iter().enumerate() {
                u -= d;
                if u <= 0.0 {
                    pick = i;
                    break;
                }
            }
            let x = data[pick * self.dim..(pick + 1) * self.dim].to_vec();
            self.centres[c * self.dim..(c + 1) * self.dim].copy_from_slice(&x);
            self.counts[c] = 1.0;
            self.idle[c] = 0;
            self.reseeds += 1;
        }
    }

    /// Entropy (bits) of the index distribution of `indices` (silence excluded).
    pub fn usage_entropy(&self, indices: &[u8]) -> f64 {
        let mut hist = vec![0u64; self.k];
        let mut n = 0u64;
        for &i in indices {
            if (i as usize) < self.k {
                hist[i as usize] += 1;
                n += 1;
            }
        }
        if n == 0 {
            return 0.0;
        }
        hist.iter()
            .filter(|&&h| h > 0)
            .map(|&h| {
                let p = h as f64 / n as f64;
                -p * p.log2()
            })
            .sum()
    }

    /// Number of centres used by `indices`.
    pub fn used(&self, indices: &[u8]) -> usize {
        let mut seen = vec![false; self.k];
        for &i in indices {
            if (i as usize) < self.k {
                seen[i as usize] = true;
            }
        }
        seen.iter().filter(|&&s| s).count()
    }
}

/// Share of positions at which two index vectors differ.
pub fn churn(before: &[u8], after: &[u8]) -> f64 {
    if before.is_empty() {
        return 0.0;
    }
    let changed = before.iter().zip(after).filter(|(a, b)| a != b).count();
    changed as f64 / before.len() as f64
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// M codebooks over the M equal parts of a representation (product quantisation,
/// `--msg-indices M`): a message is M indices, part p's index the nearest centre of
/// codebook p to the p-th slice of z. With M = 1 it is exactly one [`Codebook`] over the
/// whole vector.
#[derive(Clone, Debug, PartialEq)]
pub struct ProductCodebook {
    /// One codebook per part, each over `dim / M` entries; never empty.
    parts: Vec<Codebook>,
}

impl ProductCodebook {
    /// M empty codebooks of `k` centres over the M slices of a `dim`-vector; `None` unless
    /// M divides `dim`.
    pub fn new(k: usize, dim: usize, m: usize) -> Option<Self> {
        (m >= 1 && dim.is_multiple_of(m)).then(|| Self {
            parts: (0..m).map(|_| Codebook::new(k, dim / m)).collect(),
        })
    }

    /// Builds the product from codebooks already made (a checkpoint's); `None` when they
    /// are empty or differ in K or length.
    pub fn from_parts(parts: Vec<Codebook>) -> Option<Self> {
        let first = parts.first()?;
        let same = parts.iter().all(|p| p.k == first.k && p.dim == first.dim);
        same.then_some(Self { parts })
    }

    /// The codebooks, part 0 first.
    pub fn parts(&self) -> &[Codebook] {
        &self.parts
    }

    /// The codebooks, to change their update settings.
    pub fn parts_mut(&mut self) -> &mut [Codebook] {
        &mut self.parts
    }

    /// Indices per message M.
    pub fn m(&self) -> usize {
        self.parts.len()
    }

    /// Centres per codebook K.
    pub fn k(&self) -> usize {
        self.parts[0].k
    }

    /// Length of the whole vector (M × part length).
    pub fn dim(&self) -> usize {
        self.parts[0].dim * self.parts.len()
    }

    /// Whether every part has centres yet.
    pub fn is_ready(&self) -> bool {
        self.parts.iter().all(Codebook::is_ready)
    }

    /// The M indices of every row of `data` (n × dim), row-major (row r's part p at
    /// `r·M + p`), into `out`; silence for a part before its first fit.
    pub fn assign(&self, data: &[f32], out: &mut Vec<u8>) {
        if let [one] = self.parts.as_slice() {
            return one.assign(data, out);
        }
        out.clear();
        let d = self.parts[0].dim;
        for x in data.chunks_exact(self.dim()) {
            for (p, cb) in self.parts.iter().enumerate() {
                let i = cb.nearest(&x[p * d..(p + 1) * d]);
                out.push(i.map_or(protocol::SILENCE, |c| c as u8));
            }
        }
    }

    /// Absorbs the rows of `data` (n × dim): each part's codebook its slice of every row,
    /// in part order, from the same random stream.
    pub fn update<R: Rng>(&mut self, data: &[f32], rng: &mut R) {
        if let [one] = self.parts.as_mut_slice() {
            one.update(data, rng);
            return;
        }
        let (dim, d) = (self.dim(), self.parts[0].dim);
        let mut slice = Vec::with_capacity(data.len() / self.parts.len());
        for (p, cb) in self.parts.iter_mut().enumerate() {
            slice.clear();
            for x in data.chunks_exact(dim) {
                slice.extend_from_slice(&x[p * d..(p + 1) * d]);
            }
            cb.update(&slice, rng);
        }
    }

    /// Distinct messages (M-tuples without silence) in `indices` (M per row).
    pub fn used(&self, indices: &[u8]) -> usize {
        if let [one] = self.parts.as_slice() {
            return one.used(indices);
        }
        self.tuples(indices).len()
    }

    /// Entropy (bits) of the distribution of messages (M-tuples, silence excluded).
    pub fn usage_entropy(&self, indices: &[u8]) -> f64 {
        if let [one] = self.parts.as_slice() {
            return one.usage_entropy(indices);
        }
        let hist = self.tuples(indices);
        let n: u64 = hist.values().sum();
        let mut counts: Vec<u64> = hist.into_values().collect();
        counts.sort_unstable();
        counts
            .iter()
            .map(|&h| {
                let p = h as f64 / n as f64;
                -p * p.log2()
            })
            .sum()
    }

    fn tuples<'a>(&self, indices: &'a [u8]) -> std::collections::HashMap<&'a [u8], u64> {
        let mut hist = std::collections::HashMap::new();
        for t in indices.chunks_exact(self.parts.len()) {
            if t.iter().all(|&i| (i as usize) < self.k()) {
                *hist.entry(t).or_insert(0) += 1;
            }
        }
        hist
    }

    /// Centres re-seeded so far, over all parts.
    pub fn reseeds(&self) -> u64 {
        self.parts.iter().map(|p| p.reseeds).sum()
    }
}

fn on_off(b: bool) -> &'static str {
    if b {
        "on"
    } else {
        "off"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    #[test]
    fn settings_that_differ_from_a_saved_codebook_are_listed_by_flag() {
        let saved = Codebook::new(8, 2);
        assert!(Codebook::new(8, 2).setting_differences(&saved).is_empty());
        let mut mine = Codebook::new(8, 2);
        mine.batch = 64;
        mine.decay = 0.9;
        mine.reseed = true;
        assert_eq!(
            mine.setting_differences(&saved),
            [
                ("--kmeans-batch", "64".into(), "256".into()),
                ("--kmeans-decay", "0.9".into(), "1".into()),
                ("--kmeans-reseed", "on".into(), "off".into()),
            ]
        );
        // Centres and counts are the learned state, not settings.
        let mut learned = saved.clone();
        learned.counts[0] = 5.0;
        assert!(saved.setting_differences(&learned).is_empty());
    }

    fn blobs(
        rng: &mut Pcg64Mcg,
        centres: &[[f32; 2]],
        per: usize,
        spread: f32,
    ) -> (Vec<f32>, Vec<usize>) {
        let mut data = Vec::new();
        let mut labels = Vec::new();
        for _ in 0..per {
            for (l, c) in centres.iter().enumerate() {
                data.push(c[0] + spread * (rng.random::<f32>() - 0.5));
                data.push(c[1] + spread * (rng.random::<f32>() - 0.5));
                labels.push(l);
            }
        }
        (data, labels)
    }

    /// Every true cluster maps to exactly one index, and different clusters to different ones.
    fn purity(cb: &Codebook, data: &[f32], labels: &[usize], n_true: usize) -> bool {
        let mut map = vec![None; n_true];
        for (x, &l) in data.chunks_exact(2).zip(labels) {
            let c = cb.nearest(x).unwrap();
            match map[l] {
                None => map[l] = Some(c),
                Some(m) if m != c => return false,
                _ => {}
            }
        }
        let mut seen: Vec<_> = map.iter().flatten().collect();
        seen.sort();
        seen.dedup();
        seen.len() == n_true
    }

    #[test]
    fn recovers_well_separated_clusters() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let truth = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]];
        let (data, labels) = blobs(&mut rng, &truth, 200, 1.0);
        let mut cb = Codebook::new(4, 2);
        cb.update(&data, &mut rng);
        cb.update(&data, &mut rng);
        assert!(purity(&cb, &data, &labels, 4));
        for t in truth {
            let c = cb.centre(cb.nearest(&t).unwrap());
            assert!(
                (c[0] - t[0]).abs() < 0.5 && (c[1] - t[1]).abs() < 0.5,
                "{c:?} vs {t:?}"
            );
        }
    }

    #[test]
    fn indices_stay_stable_on_slowly_drifting_data() {
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let mut truth = [[0.0f32, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let (data, _) = blobs(&mut rng, &truth, 100, 1.0);
        let mut cb = Codebook::new(3, 2);
        cb.decay = 0.9;
        cb.update(&data, &mut rng);
        let probe: Vec<f32> = truth.iter().flatten().copied().collect();
        let mut before = Vec::new();
        cb.assign(&probe, &mut before);
        let mut total_churn = 0.0;
        for _ in 0..50 {
            for t in truth.iter_mut() {
                t[0] += 0.1;
                t[1] += 0.05;
            }
            let (data, _) = blobs(&mut rng, &truth, 100, 1.0);
            cb.update(&data, &mut rng);
            let probe: Vec<f32> = truth.iter().flatten().copied().collect();
            let mut after = Vec::new();
            cb.assign(&probe, &mut after);
            total_churn += churn(&before, &after);
            before = after;
        }
        assert_eq!(
            total_churn, 0.0,
            "indices changed while the data drifted slowly"
        );
        // With decay the centres also followed the drift (5 units in x).
        let c = cb.centre(cb.nearest(&truth[0]).unwrap());
        assert!(
            (c[0] - truth[0][0]).abs() < 1.5,
            "{c:?} did not follow {:?}",
            truth[0]
        );
    }

    #[test]
    fn empty_clusters_are_reseeded() {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut cb = Codebook::new(3, 2);
        cb.reseed = true;
        let (data, _) = blobs(&mut rng, &[[0.0, 0.0], [5.0, 5.0], [9.0, 0.0]], 50, 0.5);
        cb.update(&data, &mut rng);
        // Now the data moves to one place far away: two centres go idle.
        let (far, _) = blobs(&mut rng, &[[100.0, 100.0], [110.0, 100.0]], 200, 0.5);
        for _ in 0..5 {
            cb.update(&far, &mut rng);
        }
        let mut idx = Vec::new();
        cb.assign(&far, &mut idx);
        assert!(
            cb.used(&idx) >= 2,
            "reseeding should put centres where the data is"
        );
        assert!(cb.reseeds >= 1);
    }

    #[test]
    fn sculley_rates_keep_indices_on_drift_and_idle_centres_stay_put() {
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        let mut truth = [[0.0f32, 0.0], [10.0, 0.0]];
        let (data, _) = blobs(&mut rng, &truth, 100, 1.0);
        let mut cb = Codebook::new(3, 2);
        cb.update(&data, &mut rng);
        let probe: Vec<f32> = truth.iter().flatten().copied().collect();
        let (mut before, mut after) = (Vec::new(), Vec::new());
        cb.assign(&probe, &mut before);
        for _ in 0..20 {
            for t in truth.iter_mut() {
                t[1] += 0.05;
            }
            let (data, _) = blobs(&mut rng, &truth, 100, 1.0);
            cb.update(&data, &mut rng);
        }
        cb.assign(&probe, &mut after);
        assert_eq!(before, after);
        assert_eq!(cb.reseeds, 0);
    }

    #[test]
    fn entropy_and_churn_by_hand() {
        let cb = Codebook::new(4, 1);
        assert!((cb.usage_entropy(&[0, 1, 2, 3]) - 2.0).abs() < 1e-12);
        assert_eq!(cb.usage_entropy(&[1, 1, protocol::SILENCE]), 0.0);
        assert_eq!(churn(&[0, 1, 2, 3], &[0, 1, 3, 3]), 0.25);
    }

    #[test]
    fn unfit_codebook_answers_silence() {
        let cb = Codebook::new(4, 2);
        let mut out = Vec::new();
        cb.assign(&[1.0, 2.0], &mut out);
        assert_eq!(out, vec![protocol::SILENCE]);
    }

    #[test]
    fn product_of_one_is_the_plain_codebook() {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let data: Vec<f32> = (0..64 * 4).map(|_| rng.random::<f32>()).collect();
        let mut plain = Codebook::new(4, 4);
        let mut product = ProductCodebook::new(4, 4, 1).unwrap();
        let (mut r1, mut r2) = (Pcg64Mcg::seed_from_u64(9), Pcg64Mcg::seed_from_u64(9));
        plain.update(&data, &mut r1);
        product.update(&data, &mut r2);
        assert_eq!(product.parts[0], plain);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        plain.assign(&data, &mut a);
        product.assign(&data, &mut b);
        assert_eq!(a, b);
        assert_eq!(product.usage_entropy(&b), plain.usage_entropy(&a));
        assert_eq!(product.used(&b), plain.used(&a));
    }

    #[test]
    fn product_parts_quantise_their_own_slices() {
        // Part 0 sees x ∈ {0, 10}, part 1 sees y ∈ {0, 10, 20, 30}: two and four clusters.
        let mut data = Vec::new();
        for r in 0..400 {
            data.extend_from_slice(&[(r % 2) as f32 * 10.0, ((r / 2) % 4) as f32 * 10.0]);
        }
        let mut pc = ProductCodebook::new(4, 2, 2).unwrap();
        assert!(
            ProductCodebook::new(4, 3, 2).is_none(),
            "2 does not divide 3"
        );
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for _ in 0..5 {
            pc.update(&data, &mut rng);
        }
        assert!(pc.is_ready());
        let mut out = Vec::new();
        pc.assign(&data, &mut out);
        assert_eq!(out.len(), 800);
        // The same x always gets the same part-0 index, distinct x distinct ones.
        let p0 = |x: usize| out[2 * x];
        assert_ne!(p0(0), p0(1));
        assert!((0..400).all(|r| p0(r) == p0(r % 2)));
        let p1 = |r: usize| out[2 * r + 1];
        let distinct: std::collections::BTreeSet<u8> = (0..8).map(p1).collect();
        assert_eq!(distinct.len(), 4);
        // 8 distinct (x, y) messages, uniform: 3 bits.
        assert_eq!(pc.used(&out), 8);
        assert!((pc.usage_entropy(&out) - 3.0).abs() < 1e-9);
    }
}
