//! Runs of `--env pettingzoo:MODULE:FACTORY`: the Python host (`python -m
//! clustercomm.host`) takes the env server's place, and its `describe` command tells the
//! launcher the team before any agent starts.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use env_server::cli::EnvArgs;
use serde::Deserialize;

/// One agent of a PettingZoo environment, as the host describes it.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct AgentSpace {
    /// The environment's name of the agent (`possible_agents[k]`).
    pub name: String,
    /// Observation values per frame.
    pub obs_dim: usize,
    /// Actions.
    pub actions: usize,
}

/// What `python -m clustercomm.host describe` says of an environment.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct Described {
    /// `pettingzoo:MODULE:FACTORY`.
    pub env: String,
    /// Its agents, in the order of their ids.
    pub agents: Vec<AgentSpace>,
    /// Its episode length limit (0: none known).
    pub max_steps: u32,
}

/// The Python that runs the host: `$CLUSTERCOMM_HOST_PYTHON`, else the Python client's
/// venv that `./run.sh` makes (`$CLUSTERCOMM_PYCLIENT_PYTHON`), else `python3`.
pub fn python() -> PathBuf {
    ["CLUSTERCOMM_HOST_PYTHON", "CLUSTERCOMM_PYCLIENT_PYTHON"]
        .iter()
        .find_map(std::env::var_os)
        .map_or_else(|| PathBuf::from("python3"), PathBuf::from)
}

/// The folder holding the `clustercomm` package: `$CLUSTERCOMM_PYTHON_SRC`, else this
/// repository's `python/`.
pub fn python_src() -> PathBuf {
    std::env::var_os("CLUSTERCOMM_PYTHON_SRC").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../python")),
        PathBuf::from,
    )
}

/// The host's `PYTHONPATH`: [`python_src`], then the launcher's own `PYTHONPATH` (where a
/// user's environment module may be; the working folder is on the path too).
pub fn python_path() -> std::ffi::OsString {
    let mut paths = vec![python_src()];
    if let Some(p) = std::env::var_os("PYTHONPATH") {
        paths.extend(std::env::split_paths(&p));
    }
    std::env::join_paths(paths).unwrap_or_else(|_| python_src().into_os_string())
}

/// The host's environment flags of `env`: `--env MODULE:FACTORY` and the options given.
pub fn env_flags(env: &EnvArgs) -> Result<Vec<String>> {
    let Some(target) = env.pettingzoo() else {
        bail!("{} is not a pettingzoo:MODULE:FACTORY environment", env.env);
    };
    let mut v = vec!["--env".to_owned(), target.to_owned()];
    if let Some(k) = &env.env_kwargs {
        v.extend(["--env-kwargs".to_owned(), k.clone()]);
    }
    if let Some(m) = env.max_steps {
        v.extend(["--max-steps".to_owned(), m.to_string()]);
    }
    if let Some(k) = &env.success_key {
        v.extend(["--success-key".to_owned(), k.clone()]);
    }
    if let Some(x) = env.success_return {
        v.push(format!("--success-return={x}"));
    }
    Ok(v)
}

/// The command line of the host: the Python and its arguments up to the subcommand's
/// flags (`-m clustercomm.host SUBCOMMAND`).
pub fn host_args(subcommand: &str) -> Vec<String> {
    ["-m", "clustercomm.host", subcommand]
        .map(String::from)
        .to_vec()
}

/// Asks the host to describe `env` (it imports and builds the environment once).
pub fn describe(env: &EnvArgs) -> Result<Described> {
    let py = python();
    let mut args = host_args("describe");
    args.extend(env_flags(env)?);
    let out = Command::new(&py)
        .args(&args)
        .env("PYTHONPATH", python_path())
        .output()
        .with_context(|| {
            format!(
                "starting {} to describe {} (set CLUSTERCOMM_HOST_PYTHON to a Python with \
                 eclipse-zenoh, numpy and pettingzoo; ./run.sh installs one)",
                py.display(),
                env.env
            )
        })?;
    if !out.status.success() {
        bail!(
            "{}: the PettingZoo host could not describe it:\n{}",
            env.env,
            String::from_utf8_lossy(&out.stderr).trim_end()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("");
    serde_json::from_str(line).with_context(|| {
        format!(
            "{}: the host's description is not the JSON expected: {line:?}",
            env.env
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_host_gets_the_environment_and_its_options() {
        let mut env = EnvArgs::named("pettingzoo:mymod:make", None);
        env.env_kwargs = Some("{\"n\": 3}".into());
        env.success_return = Some(-0.5);
        env.max_steps = Some(25);
        assert_eq!(
            env_flags(&env).unwrap(),
            [
                "--env",
                "mymod:make",
                "--env-kwargs",
                "{\"n\": 3}",
                "--max-steps",
                "25",
                "--success-return=-0.5"
            ]
        );
        assert!(env_flags(&EnvArgs::named("lbf", None)).is_err());
    }
}
