//! Order statistics of the bench's samples, and of its figures over repeated runs.

use serde_json::Value;

/// Median and 99th percentile of a set of samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(super) struct Percentiles {
    pub(super) p50: f64,
    pub(super) p99: f64,
}

/// Nearest-rank percentiles (the env server's rule: index round((n − 1)·p)).
pub(super) fn percentiles(samples: &mut [f64]) -> Percentiles {
    if samples.is_empty() {
        return Percentiles::default();
    }
    samples.sort_unstable_by(f64::total_cmp);
    let q = |p: f64| samples[((samples.len() - 1) as f64 * p).round() as usize];
    Percentiles {
        p50: q(0.5),
        p99: q(0.99),
    }
}

/// The median of `xs`: the middle value, or the mean of the two middle values of an even
/// count; NaN for none.
pub(super) fn median(xs: &mut [f64]) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_unstable_by(f64::total_cmp);
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

/// Which statistic [`combine`] takes of each figure over the runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Pick {
    /// The median ([`median`]).
    Median,
    /// The smallest value.
    Min,
    /// The largest value.
    Max,
}

impl Pick {
    fn of(self, xs: &mut [f64]) -> f64 {
        match self {
            Pick::Median => median(xs),
            Pick::Min => xs.iter().copied().fold(f64::INFINITY, f64::min),
            Pick::Max => xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// Combines several runs' figures, JSON values of one shape, figure by figure: every number
/// becomes `pick` of that number over the values that have it (integers stay integers,
/// rounded to the nearest); objects and arrays are combined member by member, for the
/// members of the first value that is not null (one that other values lack is combined
/// over those that have it, so reports with fewer keys still combine); anything else is
/// taken from that first value.
pub(super) fn combine(values: &[&Value], pick: Pick) -> Value {
    let Some(first) = values.iter().find(|v| !v.is_null()) else {
        return Value::Null;
    };
    let members = |get: &dyn Fn(&Value) -> Option<&Value>| {
        let of: Vec<&Value> = values.iter().filter_map(|v| get(v)).collect();
        combine(&of, pick)
    };
    match first {
        Value::Object(m) => Value::Object(
            m.keys()
                .map(|k| (k.clone(), members(&|v| v.get(k))))
                .collect(),
        ),
        Value::Array(a) => Value::Array((0..a.len()).map(|i| members(&|v| v.get(i))).collect()),
        Value::Number(_) => {
            let numbers: Vec<&Value> = values.iter().copied().filter(|v| v.is_number()).collect();
            let mut xs: Vec<f64> = numbers.iter().filter_map(|v| v.as_f64()).collect();
            let x = pick.of(&mut xs);
            if numbers.iter().all(|v| v.is_u64()) {
                Value::from(x.round() as u64)
            } else {
                serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
            }
        }
        other => (*other).clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = percentiles(&mut v);
        // Index round(99 · 0.5) = 50 → 51; round(99 · 0.99) = 98 → 99.
        assert_eq!(p.p50, 51.0);
        assert_eq!(p.p99, 99.0);
        assert_eq!(percentiles(&mut []), Percentiles::default());
    }

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut [7.0]), 7.0);
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn runs_combine_figure_by_figure() {
        let runs = [
            serde_json::json!({"p50": 40.0, "steps": 10, "rows": [{"a": 2, "x": 1.0}], "kind": "max"}),
            serde_json::json!({"p50": 30.0, "steps": 13, "rows": [{"a": 2, "x": 5.0}], "kind": "max"}),
            serde_json::json!({"p50": 90.0, "steps": 12, "rows": [{"a": 2, "x": 2.0}], "kind": "max"}),
            serde_json::json!({"p50": 35.0, "steps": 11, "rows": [{"a": 2}], "kind": "max"}),
        ];
        let refs: Vec<&Value> = runs.iter().collect();
        let med = combine(&refs, Pick::Median);
        assert_eq!(med["p50"], 37.5, "(35 + 40) / 2");
        assert_eq!(
            med["steps"], 12,
            "an integer stays one: (11 + 12) / 2 rounded"
        );
        assert!(med["steps"].is_u64());
        assert_eq!(med["rows"][0]["a"], 2);
        assert_eq!(med["rows"][0]["x"], 2.0, "over the three runs that have it");
        assert_eq!(med["kind"], "max");
        let lo = combine(&refs, Pick::Min);
        let hi = combine(&refs, Pick::Max);
        assert_eq!(
            (lo["p50"].as_f64(), hi["p50"].as_f64()),
            (Some(30.0), Some(90.0))
        );
        assert_eq!(
            (lo["rows"][0]["x"].as_f64(), hi["rows"][0]["x"].as_f64()),
            (Some(1.0), Some(5.0))
        );
        // One run: every figure is that run's own.
        assert_eq!(combine(&refs[..1], Pick::Median), runs[0]);
        // A figure that one run lacks (an older report) and a null (NaN) are skipped.
        let older = serde_json::json!({"p50": 50.0});
        let nan = serde_json::json!({"p50": null, "cpu": 3.0});
        let med = combine(&[&runs[0], &older, &nan], Pick::Median);
        assert_eq!(med["p50"], 45.0);
        assert!(med.get("cpu").is_none(), "the first run's keys decide");
        assert_eq!(combine(&[], Pick::Median), Value::Null);
    }
}
