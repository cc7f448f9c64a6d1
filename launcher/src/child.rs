//! Children that die with the launcher.
//!
//! Every process the launcher starts for a run (the env server, the agents, an
//! experiment's `launcher up` per cell, the bench's helpers) asks the kernel for a
//! parent-death signal before it runs: when the launcher dies, by any signal or a crash,
//! its children are killed with it instead of training on under PID 1. Agents started by
//! hand, on this host or another, are not the launcher's children and are unaffected.

use std::process::Command;

/// The signal a child gets when the launcher dies: SIGKILL, the one a child stopped by a
/// `--pause` fault cannot leave pending. Checkpoints and metric rows survive SIGKILL (they
/// are written atomically), and a child `launcher up` killed this way takes its own
/// children with it, since they hold the same request.
pub const DEATH_SIGNAL: libc::c_int = libc::SIGKILL;

/// Makes the process `cmd` will start die with this one ([`DEATH_SIGNAL`]). Call it on
/// the thread that stays for the child's whole life (the main thread): Linux delivers the
/// signal when the thread that forked exits.
pub fn die_with_launcher(cmd: &mut Command) -> &mut Command {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: the hook runs in the forked child before exec and calls only
        // async-signal-safe functions (prctl, getppid); it allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    DEATH_SIGNAL as libc::c_ulong,
                    0,
                    0,
                    0,
                ) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                // The launcher died between fork and prctl: nothing will signal us.
                if libc::getppid() != parent {
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                Ok(())
            });
        }
    }
    cmd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_is_started_with_the_death_signal() {
        // Hooks run in the child in the order given: a second hook that reads the request
        // back fails the spawn unless the first one made it.
        let mut cmd = Command::new("true");
        die_with_launcher(&mut cmd);
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::process::CommandExt;
            // SAFETY: as above, prctl only.
            unsafe {
                cmd.pre_exec(|| {
                    let mut sig: libc::c_int = 0;
                    libc::prctl(
                        libc::PR_GET_PDEATHSIG,
                        &mut sig as *mut libc::c_int,
                        0,
                        0,
                        0,
                    );
                    if sig == DEATH_SIGNAL {
                        Ok(())
                    } else {
                        Err(std::io::Error::from_raw_os_error(libc::EINVAL))
                    }
                });
            }
        }
        let status = cmd.status().expect("the hooks pass and `true` runs");
        assert!(status.success());
    }
}
