//! Windows of training env steps, for the fault-injection flags shared by the launcher and
//! the agent (`FROM..TO`, either side optional, `k`/`M` suffixes: `20k..40k`, `..1M`, `5000..`).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A half-open window `[from, to)` of training env steps (lock-steps × copies).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepWindow {
    /// First env step inside the window.
    pub from: u64,
    /// First env step after the window (`u64::MAX`: open-ended).
    pub to: u64,
}

impl StepWindow {
    /// The whole run.
    pub const ALL: StepWindow = StepWindow {
        from: 0,
        to: u64::MAX,
    };

    /// Whether env step `s` is inside.
    pub fn contains(&self, s: u64) -> bool {
        self.from <= s && s < self.to
    }
}

impl Default for StepWindow {
    fn default() -> Self {
        Self::ALL
    }
}

/// Parses an env-step count with an optional `k` (10³) or `M` (10⁶) suffix.
pub fn parse_steps(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mul) = match t.char_indices().last() {
        Some((i, 'k' | 'K')) => (&t[..i], 1_000.0),
        Some((i, 'm' | 'M')) => (&t[..i], 1_000_000.0),
        _ => (t, 1.0),
    };
    let v: f64 = num
        .parse()
        .map_err(|_| format!("{s:?} is not a number of env steps (e.g. 20000, 20k, 1.5M)"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("{s:?}: env steps must be a non-negative number"));
    }
    Ok((v * mul).round() as u64)
}

impl FromStr for StepWindow {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (a, b) = s.split_once("..").ok_or_else(|| {
            format!("{s:?} is not a window: expected FROM..TO in env steps, e.g. 20k..40k, ..30k or 10k..")
        })?;
        let from = if a.trim().is_empty() {
            0
        } else {
            parse_steps(a)?
        };
        let to = if b.trim().is_empty() {
            u64::MAX
        } else {
            parse_steps(b)?
        };
        if to <= from {
            return Err(format!("{s:?}: the window ends before it starts"));
        }
        Ok(Self { from, to })
    }
}

impl fmt::Display for StepWindow {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.from, self.to) {
            (0, u64::MAX) => write!(f, ".."),
            (a, u64::MAX) => write!(f, "{a}.."),
            (a, b) => write!(f, "{a}..{b}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_windows_with_suffixes() {
        assert_eq!(
            "20k..40k".parse(),
            Ok(StepWindow {
                from: 20_000,
                to: 40_000
            })
        );
        assert_eq!(
            "..1.5M".parse(),
            Ok(StepWindow {
                from: 0,
                to: 1_500_000
            })
        );
        assert_eq!("..".parse(), Ok(StepWindow::ALL));
        let w: StepWindow = "5000..".parse().unwrap();
        assert!(w.contains(5000) && w.contains(u64::MAX - 1) && !w.contains(4999));
        assert_eq!(w.to_string(), "5000..");
        assert_eq!("1..2".parse::<StepWindow>().unwrap().to_string(), "1..2");
    }

    #[test]
    fn rejects_nonsense() {
        for bad in ["20k", "a..b", "40k..20k", "5..5", "-1..", "..x"] {
            assert!(bad.parse::<StepWindow>().is_err(), "{bad}");
        }
    }
}
