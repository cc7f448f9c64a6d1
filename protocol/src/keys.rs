//! Key expressions of a run, all under `cc/<run>/` so that two runs never cross.

/// A run id or key that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KeyError {
    /// The run id is empty, too long, or has characters other than `[A-Za-z0-9_-]`.
    #[error("invalid run id {0:?}: use 1-64 characters from A-Z a-z 0-9 _ -")]
    BadRunId(String),
}

/// Who holds a liveliness token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The environment server.
    Env,
    /// Agent k.
    Agent(usize),
    /// The launcher.
    Launcher,
}

/// The key expressions of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    /// Keys for run `run`.
    pub fn new(run: &str) -> Result<Self, KeyError> {
        let ok = !run.is_empty()
            && run.len() <= 64
            && run
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if !ok {
            return Err(KeyError::BadRunId(run.to_owned()));
        }
        Ok(Self {
            root: format!("cc/{run}"),
        })
    }

    /// The run id.
    pub fn run(&self) -> &str {
        &self.root[3..]
    }

    /// `cc/<run>/obs/<k>`.
    pub fn obs(&self, k: usize) -> String {
        format!("{}/obs/{k}", self.root)
    }
    /// `cc/<run>/act/<k>`.
    pub fn act(&self, k: usize) -> String {
        format!("{}/act/{k}", self.root)
    }
    /// `cc/<run>/msg/<k>`: the discrete topic.
    pub fn msg(&self, k: usize) -> String {
        format!("{}/msg/{k}", self.root)
    }
    /// `cc/<run>/latent/<k>`.
    pub fn latent(&self, k: usize) -> String {
        format!("{}/latent/{k}", self.root)
    }
    /// `cc/<run>/centroids/<k>`.
    pub fn centroids(&self, k: usize) -> String {
        format!("{}/centroids/{k}", self.root)
    }
    /// `cc/<run>/status/<k>`.
    pub fn status(&self, k: usize) -> String {
        format!("{}/status/{k}", self.root)
    }
    /// `cc/<run>/stats/episodes`.
    pub fn episodes(&self) -> String {
        format!("{}/stats/episodes", self.root)
    }
    /// `cc/<run>/stats/env`.
    pub fn env_counters(&self) -> String {
        format!("{}/stats/env", self.root)
    }
    /// `cc/<run>/stats/train/<k>`.
    pub fn train_stats(&self, k: usize) -> String {
        format!("{}/stats/train/{k}", self.root)
    }
    /// `cc/<run>/info`: the env server's queryable with the run's [`crate::RunInfo`].
    pub fn info(&self) -> String {
        format!("{}/info", self.root)
    }
    /// `cc/<run>/control`.
    pub fn control(&self) -> String {
        format!("{}/control", self.root)
    }
    /// Liveliness token of `role`: `cc/<run>/alive/env`, `…/alive/agent/<k>`, `…/alive/launcher`.
    pub fn alive(&self, role: Role) -> String {
        match role {
            Role::Env => format!("{}/alive/env", self.root),
            Role::Agent(k) => format!("{}/alive/agent/{k}", self.root),
            Role::Launcher => format!("{}/alive/launcher", self.root),
        }
    }
    /// `cc/<run>/<topic>/*`, e.g. `all("act")`.
    pub fn all(&self, topic: &str) -> String {
        format!("{}/{topic}/*", self.root)
    }
    /// `cc/<run>/alive/agent/*`.
    pub fn alive_agents(&self) -> String {
        format!("{}/alive/agent/*", self.root)
    }
    /// `cc/<run>/**`: everything of the run.
    pub fn everything(&self) -> String {
        format!("{}/**", self.root)
    }

    /// The agent id at the end of a key of this run (`…/act/3` → 3); `None` when the
    /// key is not this run's, or the suffix is no number below `agents`.
    pub fn agent_of(&self, key: &str, agents: usize) -> Option<usize> {
        let rest = key.strip_prefix(&self.root)?.strip_prefix('/')?;
        let (_, id) = rest.rsplit_once('/')?;
        // Canonical decimal only ("3", not "03" or "+3"), checked without allocating: this
        // runs for every received per-agent message.
        let canonical = !id.is_empty()
            && id.bytes().all(|c| c.is_ascii_digit())
            && (id == "0" || !id.starts_with('0'));
        let k: usize = id.parse().ok()?;
        (canonical && k < agents).then_some(k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_under_the_run() {
        let k = Keys::new("r1").unwrap();
        assert_eq!(k.obs(2), "cc/r1/obs/2");
        assert_eq!(k.msg(0), "cc/r1/msg/0");
        assert_eq!(k.alive(Role::Agent(3)), "cc/r1/alive/agent/3");
        assert_eq!(k.all("act"), "cc/r1/act/*");
        assert_eq!(k.run(), "r1");
    }

    #[test]
    fn bad_run_ids_are_rejected() {
        for bad in ["", "a/b", "a*", "a b", &"x".repeat(65)] {
            assert!(Keys::new(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn agent_of_parses_only_own_run_and_range() {
        let k = Keys::new("r1").unwrap();
        assert_eq!(k.agent_of("cc/r1/act/1", 2), Some(1));
        assert_eq!(k.agent_of("cc/r1/act/2", 2), None);
        assert_eq!(k.agent_of("cc/r2/act/1", 2), None);
        assert_eq!(k.agent_of("cc/r1x/act/1", 2), None);
        assert_eq!(k.agent_of("cc/r1/act/01", 2), None);
        assert_eq!(k.agent_of("cc/r1/act/x", 2), None);
        assert_eq!(k.agent_of("cc/r1/act/+1", 2), None);
        assert_eq!(k.agent_of("cc/r1/act/", 2), None);
        assert_eq!(k.agent_of("cc/r1/act/0", 2), Some(0));
        assert_eq!(k.agent_of("cc/r1/act/00", 2), None);
    }
}
