//! The zenoh edge of the env server: publishers for [`ServerBus`] and the receive path
//! that decodes, validates and hands actions, statuses and presence as [`Event`]s to the
//! [`crate::server::Server`].

use std::sync::Arc;
use std::time::Duration;

use bus::zenoh::pubsub::{Publisher, Subscriber};
use bus::zenoh::{Session, Wait};
use bus::BadPayloadLog;
use protocol::{encode, Act, Expect, Keys, Role, RunInfo, Status};

use crate::server::{Event, ServerBus};
use crate::{Error, Result};

/// The publishers of one env server on a zenoh session (its [`ServerBus`]).
pub struct ZenohServerBus {
    obs: Vec<Publisher<'static>>,
    episodes: Publisher<'static>,
    counters: Publisher<'static>,
    control: Publisher<'static>,
    faults: Arc<BadPayloadLog>,
}

/// The receive side, live while held: subscriptions, the run-info queryable and the env
/// server's liveliness token (declared last, so that an agent that sees it is heard).
pub struct Listening {
    _subs: Vec<Subscriber<()>>,
    _info: bus::zenoh::query::Queryable<()>,
    _token: bus::zenoh::liveliness::LivelinessToken,
}

fn z(e: impl std::fmt::Display) -> Error {
    Error::Zenoh(e.to_string())
}

impl ZenohServerBus {
    /// Declares the publishers for `agents` agents.
    pub fn new(session: &Session, keys: &Keys, agents: usize) -> Result<Self> {
        let pubr = |key: String| bus::publisher(session, key).map_err(z);
        let obs = (0..agents)
            .map(|k| pubr(keys.obs(k)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            obs,
            episodes: pubr(keys.episodes())?,
            counters: pubr(keys.env_counters())?,
            control: pubr(keys.control())?,
            faults: Arc::new(BadPayloadLog::new("env-server", Duration::from_secs(2))),
        })
    }

    /// Answers the info queryable with `info`, and hands every action, status and
    /// presence change of the agents (payloads validated against `expect`; bad ones are
    /// counted in [`ServerBus::malformed`]) to `sink`, on zenoh's receive threads.
    pub fn listen(
        &self,
        session: &Session,
        keys: &Keys,
        info: &RunInfo,
        expect: Expect,
        sink: impl Fn(Event) + Send + Sync + 'static,
    ) -> Result<Listening> {
        let agents = expect.agents.unwrap_or(0);
        let sink = Arc::new(sink);
        let faults = &self.faults;
        let (t0, t1, t2) = (sink.clone(), sink.clone(), sink);
        let subs = vec![
            bus::subscribe_agents(
                session,
                keys.all("act"),
                keys,
                agents,
                expect.clone(),
                faults.clone(),
                move |agent, a: Act| {
                    t0(Event::Act {
                        agent,
                        step: a.step,
                        actions: a.actions,
                    })
                },
            )
            .map_err(z)?,
            {
                let (f, k) = (faults.clone(), keys.clone());
                bus::subscribe_agents(
                    session,
                    keys.all("status"),
                    keys,
                    agents,
                    expect,
                    faults.clone(),
                    move |agent, s: Status| {
                        if s.agent as usize == agent {
                            t1(Event::Status {
                                agent,
                                state: s.state,
                                step: s.step,
                            });
                        } else {
                            let key = k.status(agent);
                            f.record(
                                &key,
                                &format!("status of agent {} on agent {agent}'s key", s.agent),
                            );
                        }
                    },
                )
                .map_err(z)?
            },
            bus::watch_agents(session, keys, agents, move |agent, alive| {
                t2(Event::Presence { agent, alive })
            })
            .map_err(z)?,
        ];
        let info_bytes = encode(info);
        let info = session
            .declare_queryable(keys.info())
            .callback(move |query| {
                if let Err(e) = query
                    .reply(query.key_expr().clone(), info_bytes.clone())
                    .wait()
                {
                    tracing::warn!(error = %e, "cannot answer the info query");
                }
            })
            .wait()
            .map_err(z)?;
        let token = bus::alive(session, keys.alive(Role::Env)).map_err(z)?;
        Ok(Listening {
            _subs: subs,
            _info: info,
            _token: token,
        })
    }
}

impl ServerBus for ZenohServerBus {
    fn obs(&self, agent: usize, payload: &[u8]) {
        if let Some(p) = self.obs.get(agent) {
            bus::put(p, payload);
        }
    }
    fn episodes(&self, payload: &[u8]) {
        bus::put(&self.episodes, payload);
    }
    fn counters(&self, payload: &[u8]) {
        bus::put(&self.counters, payload);
    }
    fn control(&self, payload: &[u8]) {
        bus::put(&self.control, payload);
    }
    fn malformed(&self) -> u64 {
        self.faults.count()
    }
}
