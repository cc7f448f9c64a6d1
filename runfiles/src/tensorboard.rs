//! TensorBoard event files: the scalars of a run, and its configuration as text, in the
//! format TensorBoard reads (`tensorboard --logdir runs/`).
//!
//! An event file is a sequence of records, each `length (u64 LE) · masked CRC-32C of the
//! length (u32 LE) · data · masked CRC-32C of the data`, where the data is an `Event`
//! protocol buffer: `wall_time` (1, double), `step` (2, int64), and either
//! `file_version` (3, the first record: `brain.Event:2`) or a `Summary` (5) of `Value`s
//! (`tag` 1, `simple_value` 2 for a scalar; `metadata` 9 naming the `text` plugin and a
//! string `tensor` 8 for text). The few protobuf fields needed are encoded here by hand:
//! no protobuf crate, no generated code.
//!
//! Each record goes out in one `write`, so a killed process leaves whole records (and
//! TensorBoard's reader stops cleanly at a torn last one).

use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), the checksum of TFRecord framing.
fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0x82F6_3B78
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TFRecord's masked CRC.
fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// The protobuf wire pieces an event needs.
mod pb {
    pub(super) fn varint(out: &mut Vec<u8>, mut v: u64) {
        while v >= 0x80 {
            out.push((v as u8) | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    }

    fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
        varint(out, ((field as u64) << 3) | wire as u64);
    }

    pub(super) fn uint(out: &mut Vec<u8>, field: u32, v: u64) {
        key(out, field, 0);
        varint(out, v);
    }

    pub(super) fn double(out: &mut Vec<u8>, field: u32, v: f64) {
        key(out, field, 1);
        out.extend_from_slice(&v.to_le_bytes());
    }

    pub(super) fn float(out: &mut Vec<u8>, field: u32, v: f32) {
        key(out, field, 5);
        out.extend_from_slice(&v.to_le_bytes());
    }

    pub(super) fn bytes(out: &mut Vec<u8>, field: u32, v: &[u8]) {
        key(out, field, 2);
        varint(out, v.len() as u64);
        out.extend_from_slice(v);
    }
}

/// `DT_STRING` of TensorFlow's `DataType`.
const DT_STRING: u64 = 7;

/// One summary value of an event.
enum Value<'a> {
    Scalar(f32),
    Text(&'a str),
}

/// `Summary.Value` bytes.
fn value(tag: &str, v: &Value<'_>) -> Vec<u8> {
    let mut out = Vec::with_capacity(tag.len() + 16);
    pb::bytes(&mut out, 1, tag.as_bytes());
    match v {
        Value::Scalar(x) => pb::float(&mut out, 2, *x),
        Value::Text(text) => {
            let mut plugin = Vec::new();
            pb::bytes(&mut plugin, 1, b"text");
            let mut metadata = Vec::new();
            pb::bytes(&mut metadata, 1, &plugin);
            pb::bytes(&mut out, 9, &metadata);
            let mut tensor = Vec::new();
            pb::uint(&mut tensor, 1, DT_STRING);
            pb::bytes(&mut tensor, 2, &[]);
            pb::bytes(&mut tensor, 8, text.as_bytes());
            pb::bytes(&mut out, 8, &tensor);
        }
    }
    out
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Appends events to one TensorBoard event file.
pub struct EventWriter {
    file: File,
    path: PathBuf,
    record: Vec<u8>,
}

impl EventWriter {
    /// Creates a new event file in `dir` (created if missing), named as TensorBoard
    /// expects (`events.out.tfevents.<seconds>.<host>.<pid>`); each process writes its
    /// own, so a resumed agent adds a file beside the old one.
    pub fn create(dir: &Path) -> io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .unwrap_or_else(|_| "localhost".into());
        let secs = now() as u64;
        let path = dir.join(format!(
            "events.out.tfevents.{secs}.{host}.{}",
            std::process::id()
        ));
        let file = File::create(&path)?;
        let mut w = Self {
            file,
            path,
            record: Vec::new(),
        };
        let mut event = Vec::new();
        pb::double(&mut event, 1, now());
        pb::bytes(&mut event, 3, b"brain.Event:2");
        w.write_event(&event)?;
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_event(&mut self, event: &[u8]) -> io::Result<()> {
        let len = (event.len() as u64).to_le_bytes();
        let r = &mut self.record;
        r.clear();
        r.extend_from_slice(&len);
        r.extend_from_slice(&masked_crc(&len).to_le_bytes());
        r.extend_from_slice(event);
        r.extend_from_slice(&masked_crc(event).to_le_bytes());
        self.file.write_all(r)
    }

    fn summary(&mut self, step: u64, values: &[(&str, Value<'_>)]) -> io::Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values {
            pb::bytes(&mut summary, 1, &value(tag, v));
        }
        let mut event = Vec::with_capacity(summary.len() + 24);
        pb::double(&mut event, 1, now());
        pb::uint(&mut event, 2, step);
        pb::bytes(&mut event, 5, &summary);
        self.write_event(&event)
    }

    /// The scalars `values` (tag, value) at `step`, as one event; values that are not
    /// finite (NaN: nothing to report in that interval) are left out.
    pub fn scalars<'a>(
        &mut self,
        step: u64,
        values: impl IntoIterator<Item = (&'a str, f64)>,
    ) -> io::Result<()> {
        let values: Vec<(&str, Value<'_>)> = values
            .into_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(t, v)| (t, Value::Scalar(v as f32)))
            .collect();
        if values.is_empty() {
            return Ok(());
        }
        self.summary(step, &values)
    }

    /// `text` under `tag` at `step` (TensorBoard's Text tab renders it as Markdown).
    pub fn text(&mut self, tag: &str, step: u64, text: &str) -> io::Result<()> {
        self.summary(step, &[(tag, Value::Text(text))])
    }

    /// `value` as pretty JSON in a code block under `tag` at step 0 (a configuration).
    pub fn json_text<T: serde::Serialize + ?Sized>(
        &mut self,
        tag: &str,
        value: &T,
    ) -> io::Result<()> {
        let json = serde_json::to_string_pretty(value).map_err(io::Error::other)?;
        self.text(tag, 0, &format!("```json\n{json}\n```"))
    }

    /// Flushes the file to disk.
    pub fn sync(&mut self) -> io::Result<()> {
        self.file.sync_data()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The CRC-32C check value of "123456789" (RFC 3720).
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn records_are_framed_with_their_length_and_checksums() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(7, [("a/b", 0.5), ("skipped", f64::NAN)]).unwrap();
        w.scalars(8, [("skipped", f64::NAN)]).unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut records = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let dcrc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(dcrc, masked_crc(data));
            records.push(data.to_vec());
            at += 16 + len;
        }
        assert_eq!(records.len(), 2, "the version record and one scalar event");
        assert!(records[0].windows(13).any(|w| w == b"brain.Event:2"));
        let tag = records[1].windows(3).position(|w| w == b"a/b").unwrap();
        // simple_value (field 2, fixed32) right after the tag.
        assert_eq!(records[1][tag + 3], (2 << 3) | 5);
        assert_eq!(
            f32::from_le_bytes(records[1][tag + 4..tag + 8].try_into().unwrap()),
            0.5
        );
        assert!(!records[1].windows(7).any(|w| w == b"skipped"));
    }
}
