//! `launcher router`: a zenoh router for runs across hosts, from the same zenoh as the
//! binaries, for hosts where `zenohd` is not installed.

use super::*;

#[derive(clap::Args)]
pub(super) struct RouterArgs {
    /// Zenoh flags: e.g. --zenoh-config deploy/zenohd.json5, or --listen
    /// tcp/0.0.0.0:7447. The mode is router whatever the file says.
    #[command(flatten)]
    zenoh: bus::ZenohArgs,
}

/// Runs a router session until SIGINT/SIGTERM: what `zenohd -c FILE` runs, without
/// zenohd's plugins (REST, storages), which no run uses.
pub(super) fn router(a: RouterArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let mut z = a.zenoh;
    match z.mode {
        None | Some(bus::Mode::Router) => z.mode = Some(bus::Mode::Router),
        Some(m) => bail!("--mode {m:?}: `launcher router` is a router; leave --mode out"),
    }
    if z.config.is_none() && z.listen.is_empty() {
        bail!("give the router an endpoint: --listen tcp/0.0.0.0:7447, or --zenoh-config deploy/zenohd.json5");
    }
    let session = bus::open(&z).context("opening the router session")?;
    eprintln!(
        "zenoh router {} listening on {}; clients connect with --mode client --connect <endpoint>; Ctrl-C stops it",
        session.zid(),
        if z.listen.is_empty() {
            "the endpoints of the config file".to_owned()
        } else {
            z.listen.join(", ")
        }
    );
    while !cancel.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(200));
    }
    bus::close(session, Duration::from_secs(2));
    Ok(())
}
