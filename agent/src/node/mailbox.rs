//! What the agent has heard from its peers: their recent messages by step, their frozen
//! centres and whether they are in sight; and when an observation may be stepped.

use std::collections::VecDeque;

use protocol::{CommMode, Obs};

/// The last few messages of one peer, by step.
#[derive(Debug)]
pub(crate) struct Inbox<T> {
    recent: VecDeque<(u64, T)>,
}

impl<T> Default for Inbox<T> {
    fn default() -> Self {
        Self {
            recent: VecDeque::new(),
        }
    }
}

impl<T> Inbox<T> {
    /// Keeps the message of `step` (and the three before it).
    pub(crate) fn put(&mut self, step: u64, v: T) {
        self.recent.push_back((step, v));
        while self.recent.len() > 4 {
            self.recent.pop_front();
        }
    }

    /// The message of `step`, if it came.
    pub(crate) fn get(&self, step: u64) -> Option<&T> {
        self.recent
            .iter()
            .rev()
            .find(|(s, _)| *s == step)
            .map(|(_, v)| v)
    }
}

/// The peers' messages as the receive callbacks put them and the step reads them.
#[derive(Debug)]
pub(crate) struct Mailbox {
    me: usize,
    mode: CommMode,
    /// Indices on the discrete topic, per peer.
    pub(crate) inbox: Vec<Inbox<Vec<u8>>>,
    /// Vectors on the latent topic, per peer.
    pub(crate) latent: Vec<Inbox<Vec<f32>>>,
    /// The other agents' frozen centres (CentroidComm evaluation).
    pub(crate) centres: Vec<Option<Vec<f32>>>,
    /// Whether each agent's liveliness token is in sight.
    pub(crate) alive: Vec<bool>,
}

impl Mailbox {
    /// An empty mailbox of agent `me` in a team of `n` talking in `mode`.
    pub(crate) fn new(me: usize, n: usize, mode: CommMode) -> Self {
        Self {
            me,
            mode,
            inbox: (0..n).map(|_| Inbox::default()).collect(),
            latent: (0..n).map(|_| Inbox::default()).collect(),
            centres: vec![None; n],
            alive: vec![false; n],
        }
    }

    /// Whether every present peer's message of `step` is in.
    fn have_messages(&self, step: u64) -> bool {
        (0..self.alive.len())
            .filter(|&j| j != self.me && self.alive[j])
            .all(|j| match self.mode {
                CommMode::Cluster | CommMode::ClusterSpherical => self.inbox[j].get(step).is_some(),
                CommMode::Latent => self.latent[j].get(step).is_some(),
                CommMode::Centroid => {
                    self.latent[j].get(step).is_some()
                        || (self.inbox[j].get(step).is_some() && self.centres[j].is_some())
                }
                CommMode::None | CommMode::Random => true,
            })
    }

    /// Whether every other agent's liveliness token is in sight.
    fn all_in_sight(&self) -> bool {
        (0..self.alive.len()).all(|j| j == self.me || self.alive[j])
    }

    /// Whether observation `obs` may be stepped: nobody talks; or it is the first step of
    /// a phase and every peer is in sight (a peer declares its subscriptions before its
    /// token, so a message sent before its token is seen may reach nobody: at the start
    /// of a run the links between agents come up after the env server has seen them all);
    /// or its previous step's messages are in.
    pub(crate) fn ready(&self, obs: &Obs) -> bool {
        if !self.mode.communicates() {
            return true;
        }
        match obs.step.checked_sub(1) {
            None => self.all_in_sight(),
            Some(prev) => self.have_messages(prev),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use protocol::Phase;

    /// A one-copy training observation of `step`.
    pub(crate) fn obs(step: u64) -> Obs {
        Obs {
            step,
            phase: Phase::Train,
            obs: vec![0; 2],
            rewards: vec![0.0],
            dones: vec![false],
            truncated: vec![false],
            final_obs: Vec::new(),
            dense: Vec::new(),
            final_dense: Vec::new(),
            successes: vec![false],
            missed: false,
        }
    }

    #[test]
    fn the_first_step_waits_until_every_peer_is_in_sight() {
        let mut m = Mailbox::new(0, 3, CommMode::Cluster);
        assert!(!m.ready(&obs(0)), "nobody in sight yet");
        m.alive[1] = true;
        assert!(!m.ready(&obs(0)), "agent 2 not in sight");
        m.alive[2] = true;
        assert!(m.ready(&obs(0)));
        // Without a channel nothing is waited for.
        assert!(Mailbox::new(0, 3, CommMode::None).ready(&obs(0)));
    }

    #[test]
    fn a_later_step_waits_for_the_messages_of_the_peers_in_sight_only() {
        let mut m = Mailbox::new(0, 3, CommMode::Cluster);
        m.alive[1] = true;
        assert!(!m.ready(&obs(5)), "agent 1's message of step 4 is missing");
        m.inbox[1].put(4, vec![3]);
        assert!(m.ready(&obs(5)), "agent 2 is out of sight: not waited for");
        m.alive[2] = true;
        assert!(!m.ready(&obs(5)));
        m.inbox[2].put(4, vec![1]);
        assert!(m.ready(&obs(5)));
    }

    #[test]
    fn an_inbox_keeps_the_last_four_steps() {
        let mut i = Inbox::default();
        for s in 0..6 {
            i.put(s, s * 10);
        }
        assert_eq!(i.get(1), None);
        assert_eq!(i.get(2), Some(&20));
        assert_eq!(i.get(5), Some(&50));
    }
}
