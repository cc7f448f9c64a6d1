//! The progress bar of a run, fed from the bus: env steps and episodes from the env
//! server's stats, recent return and success from the last 200 training episodes.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bus::zenoh::Session;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use protocol::{EnvCounters, EpisodeStats, Expect, Keys, Phase};

#[derive(Default)]
struct Shared {
    env_steps: u64,
    episodes: VecDeque<(f64, bool)>,
    eval_done: u64,
    missed: u64,
}

/// A progress bar following one run.
pub struct Progress {
    bar: ProgressBar,
    shared: Arc<Mutex<Shared>>,
    eval_total: u64,
    _subs: Vec<bus::zenoh::pubsub::Subscriber<()>>,
}

impl Progress {
    /// A bar for `total` env steps (and `eval` evaluation episodes), following run `keys`
    /// on `session`; hidden when `quiet` or when stderr is not a terminal.
    pub fn new(session: Option<&Session>, keys: &Keys, total: u64, eval: u64, quiet: bool) -> Self {
        let bar = ProgressBar::new(total.max(1));
        if quiet {
            bar.set_draw_target(ProgressDrawTarget::hidden());
        }
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {human_pos}/{human_len} env steps, ETA {eta} | {msg}",
            )
            .expect("valid template"),
        );
        bar.enable_steady_tick(Duration::from_millis(200));
        let shared = Arc::new(Mutex::new(Shared::default()));
        let mut subs = Vec::new();
        if let Some(s) = session {
            // The launcher only watches: a bad stats payload is dropped, counted here.
            let faults = Arc::new(bus::BadPayloadLog::new("launcher", Duration::from_secs(10)));
            let sh = shared.clone();
            let episodes = bus::subscribe(
                s,
                keys.episodes(),
                Expect::default(),
                faults.clone(),
                move |_, st: EpisodeStats| {
                    let Ok(mut g) = sh.lock() else { return };
                    for e in &st.episodes {
                        match st.phase {
                            Phase::Train => {
                                let r = e.returns.iter().map(|&x| x as f64).sum::<f64>()
                                    / e.returns.len().max(1) as f64;
                                g.episodes.push_back((r, e.success));
                                while g.episodes.len() > 200 {
                                    g.episodes.pop_front();
                                }
                            }
                            Phase::Eval => g.eval_done += 1,
                        }
                    }
                },
            );
            let sh = shared.clone();
            let counters = bus::subscribe(
                s,
                keys.env_counters(),
                Expect::default(),
                faults,
                move |_, c: EnvCounters| {
                    if let Ok(mut g) = sh.lock() {
                        g.env_steps = c.env_steps;
                        g.missed = c.missed_actions.iter().sum();
                    }
                },
            );
            subs.extend(episodes.ok());
            subs.extend(counters.ok());
        }
        Self {
            bar,
            shared,
            eval_total: eval,
            _subs: subs,
        }
    }

    /// Training env steps the env server has reported so far.
    pub fn env_steps(&self) -> u64 {
        self.shared.lock().map(|g| g.env_steps).unwrap_or(0)
    }

    /// Redraws from what the bus said.
    pub fn tick(&mut self) {
        let Ok(g) = self.shared.lock() else { return };
        self.bar.set_position(g.env_steps);
        let n = g.episodes.len();
        let secs = self.bar.elapsed().as_secs_f64().max(1e-3);
        let mut msg = format!("{:.0} steps/s", g.env_steps as f64 / secs);
        if n > 0 {
            let ret = g.episodes.iter().map(|e| e.0).sum::<f64>() / n as f64;
            let succ = g.episodes.iter().filter(|e| e.1).count() as f64 / n as f64;
            msg.push_str(&format!(" | return {ret:.2} success {succ:.2}"));
        }
        if g.eval_done > 0 {
            msg.push_str(&format!(" | eval {}/{}", g.eval_done, self.eval_total));
        }
        if g.missed > 0 {
            msg.push_str(&format!(" | missed actions {}", g.missed));
        }
        self.bar.set_message(msg);
    }

    /// Ends the bar with a word.
    pub fn finish(&mut self, word: &str) {
        self.tick();
        self.bar
            .abandon_with_message(format!("{} ({word})", self.bar.message()));
    }
}
