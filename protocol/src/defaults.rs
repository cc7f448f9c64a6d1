//! Per-environment defaults of the agents' settings that the launcher must know too: the
//! codebook size K (which the env server serves in [`crate::RunInfo`], so that an agent
//! with another K refuses to join) and the rollout length (one PPO update per rollout: a
//! training budget shorter than one learns nothing). The agents resolve their `--k` and
//! `--num-steps` from these when the flags are absent; the launcher reads them here
//! because it does not link the agent library (and with it libtorch).

/// Codebook size K of `env` when `--k` is not given: 8 for Bottleneck and ClosedRooms,
/// 16 for RedBlueDoors and Level-based Foraging.
pub fn codebook_size(env: &str) -> usize {
    if matches!(env, "bottleneck" | "closedrooms") {
        8
    } else {
        16
    }
}

/// Lock-steps per env copy in one rollout of `env` when `--num-steps` is not given: 32
/// for ClosedRooms, 64 for Bottleneck, 128 for the others. One rollout is this many
/// lock-steps × copies env steps.
pub fn rollout_steps(env: &str) -> usize {
    match env {
        "closedrooms" => 32,
        "bottleneck" => 64,
        _ => 128,
    }
}

/// Whether agents can join and leave a running team of `env` (`env-server serve
/// --max-agents`): Level-based Foraging only. Only there can an agent be without a body
/// in a copy, which it then sees as an all-zero frame (see `EnvName::open_team` in the
/// env server for why the others cannot).
pub fn takes_open_teams(env: &str) -> bool {
    env == "lbf"
}

#[cfg(test)]
mod tests {
    use super::{codebook_size, rollout_steps};

    #[test]
    fn defaults_per_environment() {
        assert_eq!(codebook_size("closedrooms"), 8);
        assert_eq!(codebook_size("bottleneck"), 8);
        assert_eq!(codebook_size("redbluedoors"), 16);
        assert_eq!(codebook_size("lbf"), 16);
        assert_eq!(rollout_steps("closedrooms"), 32);
        assert_eq!(rollout_steps("bottleneck"), 64);
        assert_eq!(rollout_steps("redbluedoors"), 128);
        assert_eq!(rollout_steps("lbf"), 128);
    }
}
