//! `metrics.csv`: one whole row per PPO update, flushed after each row so that a killed
//! process leaves only whole rows behind.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;

use crate::Result;

/// Appends rows with a fixed set of columns.
pub struct MetricsWriter {
    file: File,
    columns: Vec<String>,
}

impl MetricsWriter {
    /// Opens (or creates) `path` with these columns; an existing file with the same header
    /// is appended to (resume), a different header starts a new file beside it.
    pub fn open(path: &Path, columns: Vec<String>) -> Result<Self> {
        let header = columns.join(",");
        let mut path = path.to_path_buf();
        let mut fresh = false;
        if let Ok(text) = std::fs::read_to_string(&path) {
            if text.trim().is_empty() {
                // Killed between creating the file and writing its header.
                fresh = true;
                std::fs::write(&path, b"")?;
            } else if text.lines().next() != Some(header.as_str()) {
                path = path.with_extension(format!("{}.csv", std::process::id()));
            } else if !text.ends_with('\n') {
                // A row cut short (power loss, full disk): drop it so that every row is whole.
                let keep = text.rfind('\n').map_or(0, |i| i + 1);
                OpenOptions::new()
                    .write(true)
                    .open(&path)?
                    .set_len(keep as u64)?;
            }
        }
        let fresh = fresh || !path.exists();
        let mut file = OpenOptions::new().create(true).append(true).open(&path)?;
        if fresh {
            file.write_all(format!("{header}\n").as_bytes())?;
        }
        Ok(Self { file, columns })
    }

    /// Drops the rows whose `column` is above `max` (rows written after the checkpoint a
    /// resumed process starts from: that process writes them again), atomically.
    pub fn drop_rows_after(path: &Path, column: &str, max: f64) -> Result<usize> {
        let Ok(text) = std::fs::read_to_string(path) else {
            return Ok(0);
        };
        let mut lines = text.lines();
        let Some(header) = lines.next() else {
            return Ok(0);
        };
        let Some(col) = header.split(',').position(|c| c == column) else {
            return Ok(0);
        };
        let mut out = format!("{header}\n");
        let mut dropped = 0;
        for line in lines {
            let v: Option<f64> = line.split(',').nth(col).and_then(|x| x.parse().ok());
            if v.is_some_and(|v| v > max) {
                dropped += 1;
            } else {
                out.push_str(line);
                out.push('\n');
            }
        }
        if dropped > 0 {
            runfiles::write_atomic(path, out.as_bytes())?;
        }
        Ok(dropped)
    }

    /// The columns.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// Writes one row (values in column order; NaN is written as empty) in a single write.
    pub fn row(&mut self, values: &[f64]) -> Result<()> {
        let mut line = String::with_capacity(values.len() * 12);
        for (i, v) in values.iter().enumerate() {
            if i > 0 {
                line.push(',');
            }
            if v.is_finite() {
                if v.fract() == 0.0 && v.abs() < 1e15 {
                    line.push_str(&format!("{}", *v as i64));
                } else {
                    line.push_str(&format!("{v:.6}"));
                }
            }
        }
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        Ok(())
    }

    /// Flushes to disk.
    pub fn sync(&mut self) -> Result<()> {
        self.file.sync_data()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_whole_and_resume_appends() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.csv");
        let cols = vec!["a".to_string(), "b".to_string()];
        let mut w = MetricsWriter::open(&p, cols.clone()).unwrap();
        w.row(&[1.0, 0.5]).unwrap();
        drop(w);
        // A torn row, as a SIGKILL mid-write could leave.
        std::fs::OpenOptions::new()
            .append(true)
            .open(&p)
            .unwrap()
            .write_all(b"2,0.")
            .unwrap();
        let mut w = MetricsWriter::open(&p, cols).unwrap();
        w.row(&[3.0, f64::NAN]).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text, "a,b\n1,0.500000\n3,\n");
    }
}
