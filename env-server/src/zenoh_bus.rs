//! The zenoh edge of the env server: publishers for [`ServerBus`] and the receive path
//! that decodes, validates and forwards actions, statuses and presence as [`Event`]s.

use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;

use bus::zenoh::pubsub::{Publisher, Subscriber};
use bus::zenoh::sample::SampleKind;
use bus::zenoh::{Session, Wait};
use bus::FaultLog;
use protocol::{decode, encode, Act, Expect, Keys, Role, RunInfo, Status};

use crate::server::{Event, ServerBus};
use crate::{Error, Result};

/// Publishers and subscriptions of one env server on a zenoh session.
pub struct ZenohServerBus {
    obs: Vec<Publisher<'static>>,
    episodes: Publisher<'static>,
    counters: Publisher<'static>,
    control: Publisher<'static>,
    faults: Arc<FaultLog>,
    _subs: Vec<Subscriber<()>>,
    _info: bus::zenoh::query::Queryable<()>,
    _token: bus::zenoh::liveliness::LivelinessToken,
}

fn z(e: impl std::fmt::Display) -> Error {
    Error::Zenoh(e.to_string())
}

impl ZenohServerBus {
    /// Declares everything for `agents` agents, answers the info queryable with `info`, and
    /// starts forwarding their payloads (validated against `expect`) to `events`.
    pub fn new(
        session: &Session,
        keys: &Keys,
        info: &RunInfo,
        expect: Expect,
        events: Sender<Event>,
    ) -> Result<Self> {
        let agents = expect.agents.unwrap_or(0);
        let pubr = |key: String| bus::publisher(session, key).map_err(z);
        let obs = (0..agents)
            .map(|k| pubr(keys.obs(k)))
            .collect::<Result<Vec<_>>>()?;
        let faults = Arc::new(FaultLog::new("env-server", Duration::from_secs(2)));
        let mut subs = Vec::new();

        let (tx, f, k2, e2) = (events.clone(), faults.clone(), keys.clone(), expect.clone());
        subs.push(
            session
                .declare_subscriber(keys.all("act"))
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    let Some(agent) = k2.agent_of(key, agents) else {
                        f.record(key, &"key names no agent of this run");
                        return;
                    };
                    match decode::<Act>(&sample.payload().to_bytes(), &e2) {
                        Ok(a) => {
                            let _ = tx.send(Event::Act {
                                agent,
                                step: a.step,
                                actions: a.actions,
                            });
                        }
                        Err(err) => f.record(key, &err),
                    }
                })
                .wait()
                .map_err(z)?,
        );
        let (tx, f, k2, e2) = (events.clone(), faults.clone(), keys.clone(), expect.clone());
        subs.push(
            session
                .declare_subscriber(keys.all("status"))
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    let Some(agent) = k2.agent_of(key, agents) else {
                        f.record(key, &"key names no agent of this run");
                        return;
                    };
                    match decode::<Status>(&sample.payload().to_bytes(), &e2) {
                        Ok(s) if s.agent as usize == agent => {
                            let _ = tx.send(Event::Status {
                                agent,
                                state: s.state,
                            });
                        }
                        Ok(s) => f.record(
                            key,
                            &format!("status of agent {} on agent {agent}'s key", s.agent),
                        ),
                        Err(err) => f.record(key, &err),
                    }
                })
                .wait()
                .map_err(z)?,
        );
        let (tx, k2) = (events, keys.clone());
        let live = session
            .liveliness()
            .declare_subscriber(keys.alive_agents())
            .history(true)
            .callback(move |sample| {
                if let Some(agent) = k2.agent_of(sample.key_expr().as_str(), agents) {
                    let alive = sample.kind() == SampleKind::Put;
                    let _ = tx.send(Event::Presence { agent, alive });
                }
            })
            .wait()
            .map_err(z)?;
        subs.push(live);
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
        Ok(Self {
            obs,
            episodes: pubr(keys.episodes())?,
            counters: pubr(keys.env_counters())?,
            control: pubr(keys.control())?,
            faults,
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
