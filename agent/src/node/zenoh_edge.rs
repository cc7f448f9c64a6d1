//! The zenoh edge of an agent: its publishers, the run-info query, and the receive path
//! that decodes and validates payloads and hands them to the [`Inlet`].

use std::any::Any;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bus::zenoh::pubsub::Publisher;
use bus::zenoh::{Session, Wait};
use bus::BadPayloadLog;
use protocol::{decode, Centroids, Control, Expect, Keys, Latent, Msg, Obs, Role, RunInfo};

use super::{AgentBus, Inlet, Topic};
use crate::{Error, Result};

/// One agent's zenoh session and publishers (its [`AgentBus`]).
pub struct ZenohAgentBus {
    session: Session,
    keys: Keys,
    me: usize,
    act: Publisher<'static>,
    msg: Publisher<'static>,
    latent: Publisher<'static>,
    centroids: Publisher<'static>,
    status: Publisher<'static>,
    train: Publisher<'static>,
    faults: Arc<BadPayloadLog>,
}

fn z(e: impl std::fmt::Display) -> Error {
    Error::Bus(e.to_string())
}

impl ZenohAgentBus {
    /// Opens a session from the flags and declares agent `me`'s publishers in run `run`.
    pub fn open(args: &bus::ZenohArgs, run: &str, me: usize) -> Result<Self> {
        let keys = Keys::new(run).map_err(|e| Error::Config(e.to_string()))?;
        let session =
            bus::open(args).map_err(|e| Error::Bus(format!("opening the zenoh session: {e}")))?;
        let pubr = |key: String| bus::publisher(&session, key).map_err(z);
        Ok(Self {
            act: pubr(keys.act(me))?,
            msg: pubr(keys.msg(me))?,
            latent: pubr(keys.latent(me))?,
            centroids: pubr(keys.centroids(me))?,
            status: pubr(keys.status(me))?,
            train: pubr(keys.train_stats(me))?,
            faults: Arc::new(BadPayloadLog::new("agent", Duration::from_secs(2))),
            session,
            keys,
            me,
        })
    }

    /// Closes the session, waiting at most `timeout`.
    pub fn close(&self, timeout: Duration) {
        bus::close(self.session.clone(), timeout);
    }
}

impl AgentBus for ZenohAgentBus {
    fn run_info(&self, timeout: Duration) -> Result<RunInfo> {
        let keys = &self.keys;
        let start = Instant::now();
        let mut last_log = Instant::now();
        loop {
            let replies = self
                .session
                .get(keys.info())
                .timeout(Duration::from_millis(500))
                .wait()
                .map_err(|e| z(format!("info query: {e}")))?;
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result() {
                    match decode::<RunInfo>(&sample.payload().to_bytes(), &Expect::default()) {
                        Ok(info) => return Ok(info),
                        Err(e) => tracing::warn!(error = %e, "bad run info reply"),
                    }
                }
            }
            if start.elapsed() > timeout {
                return Err(Error::Join(format!(
                    "no env server answered on {} within {timeout:?}: is `env-server serve \
                     --run {}` running and reachable (--connect)?",
                    keys.info(),
                    keys.run()
                )));
            }
            if last_log.elapsed() > Duration::from_secs(5) {
                tracing::info!(key = %keys.info(), "waiting for the env server");
                last_log = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn attach(&self, inlet: Inlet, expect: &Expect) -> Result<Box<dyn Any>> {
        let (session, keys, faults) = (&self.session, &self.keys, &self.faults);
        let n = expect.agents.unwrap_or(0);
        let [i0, i1, i2, i3, i4, i5, i6] = std::array::from_fn(|_| inlet.clone());
        let subs = vec![
            bus::subscribe(
                session,
                keys.obs(self.me),
                expect.clone(),
                faults.clone(),
                move |_, o: Obs| i0.on_obs(o),
            ),
            bus::subscribe_agents(
                session,
                keys.all("msg"),
                keys,
                n,
                expect.clone(),
                faults.clone(),
                move |from, m: Msg| i1.on_msg(from, m),
            ),
            bus::subscribe_agents(
                session,
                keys.all("latent"),
                keys,
                n,
                expect.clone(),
                faults.clone(),
                move |from, m: Latent| i2.on_latent(from, m),
            ),
            bus::subscribe_agents(
                session,
                keys.all("centroids"),
                keys,
                n,
                expect.clone(),
                faults.clone(),
                move |from, c: Centroids| i3.on_centroids(from, c),
            ),
            bus::subscribe(
                session,
                keys.control(),
                Expect::default(),
                faults.clone(),
                move |_, c: Control| i4.on_control(c),
            ),
            bus::watch_agents(session, keys, n, move |agent, alive| {
                i5.on_peer(agent, alive)
            }),
            bus::watch_env(session, keys, move |alive| i6.on_env(alive)),
        ]
        .into_iter()
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(z)?;
        // The token last: whoever sees it is heard.
        let token = bus::alive(session, keys.alive(Role::Agent(self.me))).map_err(z)?;
        Ok(Box::new((subs, token)))
    }

    fn put(&self, topic: Topic, payload: &[u8]) {
        let publisher = match topic {
            Topic::Act => &self.act,
            Topic::Msg => &self.msg,
            Topic::Latent => &self.latent,
            Topic::Centroids => &self.centroids,
            Topic::Status => &self.status,
            Topic::TrainStats => &self.train,
        };
        bus::put(publisher, payload);
    }

    fn malformed(&self) -> u64 {
        self.faults.count()
    }

    fn fault(&self, key: &str, error: &dyn std::fmt::Display) {
        self.faults.record(key, error);
    }
}
