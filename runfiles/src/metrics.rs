//! `agent-<k>/metrics.csv`: one whole row per PPO update, numbers only (NaN written as an
//! empty field), flushed after each row so that a killed process leaves only whole rows
//! behind. [`MetricsWriter`] is the agents' writer; [`MetricsTable`] the one reader of the
//! launcher's reports, records and benchmarks.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::Path;

/// Appends rows with a fixed set of columns.
pub struct MetricsWriter {
    file: File,
    columns: Vec<String>,
}

impl MetricsWriter {
    /// Opens (or creates) `path` with these columns; an existing file with the same header
    /// is appended to (resume), a different header starts a new file beside it.
    pub fn open(path: &Path, columns: Vec<String>) -> io::Result<Self> {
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
    /// resumed process starts from: that process writes them again), atomically. Returns
    /// how many went.
    pub fn drop_rows_after(path: &Path, column: &str, max: f64) -> io::Result<usize> {
        let Ok(table) = MetricsTable::read(path) else {
            return Ok(0);
        };
        let Some(values) = table.values(column) else {
            return Ok(0);
        };
        let keep: Vec<usize> = (0..table.len())
            .filter(|&i| values[i].is_none_or(|v| v <= max))
            .collect();
        let dropped = table.len() - keep.len();
        if dropped > 0 {
            let all: Vec<&str> = table.columns().iter().map(String::as_str).collect();
            crate::write_atomic(path, table.to_csv(&all, &keep).as_bytes())?;
        }
        Ok(dropped)
    }

    /// The columns.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// Writes one row (values in column order; NaN is written as empty) in a single write.
    pub fn row(&mut self, values: &[f64]) -> io::Result<()> {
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
        self.file.write_all(line.as_bytes())
    }

    /// Flushes to disk.
    pub fn sync(&mut self) -> io::Result<()> {
        self.file.sync_data()
    }
}

/// A `metrics.csv` as read back: its header and its whole rows (a last line cut short by
/// a killed writer, and any row whose field count differs from the header's, are left
/// out).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MetricsTable {
    columns: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl MetricsTable {
    /// Reads `path`.
    pub fn read(path: &Path) -> io::Result<Self> {
        Ok(Self::parse(&std::fs::read_to_string(path)?))
    }

    /// Parses the text of a `metrics.csv`.
    pub fn parse(text: &str) -> Self {
        let whole = match text.rfind('\n') {
            Some(i) => &text[..=i],
            None => "",
        };
        let mut lines = whole.lines();
        let columns: Vec<String> = lines
            .next()
            .map(|h| h.split(',').map(str::to_owned).collect())
            .unwrap_or_default();
        let rows = lines
            .map(|l| l.split(',').map(str::to_owned).collect::<Vec<_>>())
            .filter(|r| r.len() == columns.len())
            .collect();
        Self { columns, rows }
    }

    /// The header.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// Rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there is no row.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The position of column `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Column `name`, one value per row: `None` where the field is empty (NaN), not a
    /// number, or not finite; `None` for the whole column where there is no such column.
    pub fn values(&self, name: &str) -> Option<Vec<Option<f64>>> {
        let c = self.column(name)?;
        Some(self.rows.iter().map(|r| number(&r[c])).collect())
    }

    /// The finite values of column `name`, in row order.
    pub fn finite(&self, name: &str) -> Option<Vec<f64>> {
        Some(self.values(name)?.into_iter().flatten().collect())
    }

    /// The last row's value of column `name`.
    pub fn last(&self, name: &str) -> Option<f64> {
        let c = self.column(name)?;
        number(&self.rows.last()?[c])
    }

    /// The columns `names` (those the table has, in that order) of the rows `rows`, as
    /// CSV text with a header line.
    pub fn to_csv(&self, names: &[&str], rows: &[usize]) -> String {
        let cols: Vec<(usize, &str)> = names
            .iter()
            .filter_map(|&n| self.column(n).map(|i| (i, n)))
            .collect();
        let mut out = cols.iter().map(|c| c.1).collect::<Vec<_>>().join(",");
        out.push('\n');
        for &i in rows {
            let Some(row) = self.rows.get(i) else {
                continue;
            };
            let fields: Vec<&str> = cols.iter().map(|c| row[c.0].as_str()).collect();
            out.push_str(&fields.join(","));
            out.push('\n');
        }
        out
    }
}

/// A field as a finite number; empty (NaN in the writer) or anything else is `None`.
fn number(field: &str) -> Option<f64> {
    field.trim().parse::<f64>().ok().filter(|v| v.is_finite())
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

    #[test]
    fn the_reader_keeps_whole_rows_and_reads_empty_fields_as_missing() {
        let t = MetricsTable::parse(
            "global_step,update,x\n512,1,0.5\n1024,2,\n1,2\n2048,3,1.5\n3072,4",
        );
        assert_eq!(
            t.len(),
            3,
            "the short row and the cut last line are left out"
        );
        assert_eq!(t.values("x"), Some(vec![Some(0.5), None, Some(1.5)]));
        assert_eq!(t.finite("x"), Some(vec![0.5, 1.5]));
        assert_eq!(t.last("global_step"), Some(2048.0));
        assert_eq!(t.values("nope"), None);
        assert_eq!(
            t.to_csv(&["x", "global_step", "nope"], &[0, 2]),
            "x,global_step\n0.5,512\n1.5,2048\n"
        );
        assert!(MetricsTable::parse("").is_empty());
    }

    #[test]
    fn rows_after_a_checkpoint_are_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.csv");
        std::fs::write(&p, "global_step,update\n512,1\n1024,2\n1536,3\n").unwrap();
        assert_eq!(
            MetricsWriter::drop_rows_after(&p, "update", 1.0).unwrap(),
            2
        );
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "global_step,update\n512,1\n"
        );
        assert_eq!(
            MetricsWriter::drop_rows_after(&p, "update", 1.0).unwrap(),
            0
        );
        assert_eq!(
            MetricsWriter::drop_rows_after(&dir.path().join("none"), "update", 1.0).unwrap(),
            0
        );
    }
}
