//! Which checkpoint of each agent an evaluation reads: checked before anything starts
//! (the launcher does not link libtorch, so it reads the files' structure, not their
//! numbers), passed to each agent by name, and recorded in the evaluation's
//! `summary.json`.
//!
//! The newest checkpoint is the one `LATEST` names (the newest complete folder where
//! `LATEST` is missing), as the agents read them. One that cannot be read is an error
//! that names its file; with `--allow-older-checkpoint` the newest readable one is
//! evaluated instead, and what was skipped is printed and recorded.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use protocol::layout::{CHECKPOINTS, CHECKPOINT_PREFIX, LATEST, STATE, TENSORS};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The checkpoint an agent was evaluated from (`summary.json` "checkpoints").
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct CheckpointUsed {
    /// Agent id.
    pub agent: usize,
    /// Its folder, relative to the run folder (`agent-0/checkpoints/ckpt-00000012`).
    pub path: String,
    /// PPO updates done when it was written.
    pub update: u64,
    /// The agent's env steps (lock-steps × copies) when it was written.
    pub env_step: u64,
    /// SHA-256 of its `tensors.safetensors`, hex (`sha256sum` prints the same).
    pub tensors_sha256: String,
    /// SHA-256 of its `state.json`, hex.
    pub state_sha256: String,
    /// Newer checkpoints that could not be read and were passed over
    /// (`--allow-older-checkpoint`), newest first.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<Skipped>,
}

/// A checkpoint passed over, and why.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Skipped {
    /// Its folder, relative to the run folder.
    pub path: String,
    /// Why it could not be read (the file and what is wrong with it).
    pub error: String,
}

impl CheckpointUsed {
    /// Its folder's name inside the agent's `checkpoints` folder (`ckpt-00000012`), what
    /// the agent's `--checkpoint` takes.
    pub fn name(&self) -> &str {
        self.path.rsplit('/').next().unwrap_or(&self.path)
    }
}

/// The checkpoint agent `agent` of the run in `run_dir` is evaluated from: its newest,
/// or (with `allow_older`) its newest readable one. An error names the file that cannot
/// be read.
pub fn pick(run_dir: &Path, agent: usize, allow_older: bool) -> Result<CheckpointUsed> {
    let rel_dir = format!("agent-{agent}/{CHECKPOINTS}");
    let dir = run_dir.join(&rel_dir);
    let mut skipped = Vec::new();
    for name in candidates(&dir) {
        let rel = format!("{rel_dir}/{name}");
        match inspect(&dir.join(&name)) {
            Ok(mut used) => {
                used.agent = agent;
                used.path = rel;
                used.skipped = skipped;
                return Ok(used);
            }
            Err(e) if allow_older => skipped.push(Skipped {
                path: rel,
                error: format!("{e:#}"),
            }),
            Err(e) => bail!(
                "agent {agent}'s newest checkpoint cannot be read: {e:#}. Evaluating an older \
                 one instead would report on other weights than the run's last: pass \
                 --allow-older-checkpoint to evaluate agent {agent}'s newest readable \
                 checkpoint (it is then named in summary.json), or train the run again"
            ),
        }
    }
    match skipped.first() {
        Some(s) => bail!(
            "agent {agent} has no readable checkpoint in {}: the newest, {}, {}",
            dir.display(),
            s.path,
            s.error
        ),
        None => bail!("agent {agent} has no checkpoint in {}", dir.display()),
    }
}

/// The checkpoint folders of `dir` in the order they are tried: the one `LATEST` names,
/// then every `ckpt-*` folder, newest first.
fn candidates(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    if let Ok(latest) = std::fs::read_to_string(dir.join(LATEST)) {
        let name = latest.trim();
        if name.starts_with(CHECKPOINT_PREFIX) && !name.contains('/') {
            out.push(name.to_owned());
        }
    }
    let mut folders: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_owned))
        .filter(|n| n.starts_with(CHECKPOINT_PREFIX))
        .collect();
    folders.sort_unstable_by(|a, b| b.cmp(a));
    for f in folders {
        if !out.contains(&f) {
            out.push(f);
        }
    }
    out
}

/// Reads the checkpoint folder `path` as far as the launcher can: `state.json` is the
/// agent's JSON with its counters, `tensors.safetensors` a whole safetensors file (its
/// header parses and its tensors end where the file ends).
fn inspect(path: &Path) -> Result<CheckpointUsed> {
    let state_path = path.join(STATE);
    let state =
        std::fs::read(&state_path).with_context(|| format!("reading {}", state_path.display()))?;
    let counters = counters(&state).with_context(|| {
        format!(
            "{} is not an agent's checkpoint state",
            state_path.display()
        )
    })?;
    let tensors_path = path.join(TENSORS);
    let tensors = std::fs::read(&tensors_path)
        .with_context(|| format!("reading {}", tensors_path.display()))?;
    check_safetensors(&tensors)
        .with_context(|| format!("{} is damaged", tensors_path.display()))?;
    Ok(CheckpointUsed {
        update: counters.0,
        env_step: counters.1,
        tensors_sha256: sha256_hex(&tensors),
        state_sha256: sha256_hex(&state),
        ..Default::default()
    })
}

/// `learner.update` and `learner.global_step` of a checkpoint's `state.json`.
fn counters(state: &[u8]) -> Result<(u64, u64)> {
    let v: serde_json::Value = serde_json::from_slice(state).context("not JSON")?;
    let field = |name: &str| {
        v.pointer(&format!("/learner/{name}"))
            .and_then(serde_json::Value::as_u64)
            .with_context(|| format!("no learner.{name}"))
    };
    Ok((field("update")?, field("global_step")?))
}

/// Checks that `bytes` is a whole safetensors file: an 8-byte little-endian header
/// length, a JSON header, and tensor data that ends where the header says.
fn check_safetensors(bytes: &[u8]) -> Result<()> {
    let Some(len) = bytes.get(..8) else {
        bail!("{} bytes, too short for a safetensors file", bytes.len());
    };
    let n = u64::from_le_bytes(len.try_into().expect("8 bytes"));
    let data = bytes.len() as u64 - 8;
    if n > data {
        bail!(
            "its header of {n} bytes runs past the end of the file ({} bytes): cut short",
            bytes.len()
        );
    }
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n as usize]).context("its header is not JSON")?;
    let mut end = 0u64;
    for (name, t) in &header {
        if name == "__metadata__" {
            continue;
        }
        let offsets = t
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .and_then(|o| Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?)))
            .with_context(|| format!("tensor {name} has no data offsets"))?;
        if offsets.0 > offsets.1 {
            bail!("tensor {name} has data offsets {offsets:?}");
        }
        end = end.max(offsets.1);
    }
    let held = data - n;
    if end != held {
        bail!(
            "its tensors need {end} bytes of data, the file holds {held}: cut short or overwritten"
        );
    }
    Ok(())
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The folder of agent `agent`'s checkpoints in `run_dir`.
pub fn folder(run_dir: &Path, agent: usize) -> PathBuf {
    run_dir.join(format!("agent-{agent}")).join(CHECKPOINTS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file of one f32 tensor of `n` values.
    fn safetensors(n: usize) -> Vec<u8> {
        let header = format!(
            r#"{{"w":{{"dtype":"F32","shape":[{n}],"data_offsets":[0,{}]}}}}"#,
            4 * n
        );
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend(header.as_bytes());
        out.extend(std::iter::repeat_n(0u8, 4 * n));
        out
    }

    fn write_ckpt(dir: &Path, name: &str, update: u64, tensors: &[u8]) {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(TENSORS), tensors).unwrap();
        let state = serde_json::json!({"version": 1, "learner": {"update": update, "global_step": update * 512}});
        std::fs::write(d.join(STATE), state.to_string()).unwrap();
    }

    #[test]
    fn sha256_is_the_standard_one() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn a_whole_safetensors_file_passes_and_a_cut_or_garbage_one_does_not() {
        let good = safetensors(100);
        check_safetensors(&good).unwrap();
        let half = &good[..good.len() / 2];
        let msg = format!("{:#}", check_safetensors(half).unwrap_err());
        assert!(msg.contains("cut short"), "{msg}");
        assert!(check_safetensors(b"garbage").is_err());
        assert!(check_safetensors(b"").is_err());
        let mut long = good.clone();
        long.push(0);
        assert!(check_safetensors(&long).is_err());
    }

    #[test]
    fn a_damaged_newest_checkpoint_is_an_error_unless_an_older_one_is_allowed() {
        let run = tempfile::tempdir().unwrap();
        let dir = folder(run.path(), 1);
        write_ckpt(&dir, "ckpt-00000002", 2, &safetensors(10));
        write_ckpt(&dir, "ckpt-00000003", 3, &safetensors(10));
        std::fs::write(dir.join(LATEST), "ckpt-00000003").unwrap();
        let used = pick(run.path(), 1, false).unwrap();
        assert_eq!(
            (used.name(), used.update, used.env_step),
            ("ckpt-00000003", 3, 1536)
        );
        assert_eq!(used.path, "agent-1/checkpoints/ckpt-00000003");
        assert_eq!(used.tensors_sha256, sha256_hex(&safetensors(10)));
        assert!(used.skipped.is_empty());
        // The newest cut in half.
        let t = dir.join("ckpt-00000003").join(TENSORS);
        let bytes = std::fs::read(&t).unwrap();
        std::fs::write(&t, &bytes[..bytes.len() / 2]).unwrap();
        let msg = format!("{:#}", pick(run.path(), 1, false).unwrap_err());
        assert!(msg.contains(&t.display().to_string()), "{msg}");
        assert!(msg.contains("--allow-older-checkpoint"), "{msg}");
        let used = pick(run.path(), 1, true).unwrap();
        assert_eq!(used.name(), "ckpt-00000002");
        assert_eq!(used.skipped.len(), 1);
        assert_eq!(used.skipped[0].path, "agent-1/checkpoints/ckpt-00000003");
        // A garbage state.json is named too.
        std::fs::write(dir.join("ckpt-00000003").join(TENSORS), safetensors(10)).unwrap();
        let s = dir.join("ckpt-00000003").join(STATE);
        std::fs::write(&s, "garbage").unwrap();
        let msg = format!("{:#}", pick(run.path(), 1, false).unwrap_err());
        assert!(msg.contains(&s.display().to_string()), "{msg}");
        // Nothing readable at all.
        std::fs::write(dir.join("ckpt-00000002").join(STATE), "garbage").unwrap();
        let msg = format!("{:#}", pick(run.path(), 1, true).unwrap_err());
        assert!(msg.contains("no readable checkpoint"), "{msg}");
    }
}
