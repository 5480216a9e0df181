//! `mbmpc log`: pairs state k, command k and state k+1 into one transition row of
//! `DIR/dataset.csv`. Checks seq numbers (a gap or a duplicate is counted, never written
//! silently); at the end of each episode it flushes and fsyncs, then publishes
//! `episode_report_t` with the episode's evaluation costs and success.

use std::collections::{BTreeMap, VecDeque};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::config::Config;
use crate::control::state_vector;
use crate::dataset::{self, DatasetWriter, Row};
use crate::msg::{
    episode_control_t, episode_report_t, robot_command_t, robot_state_t, robot_substates_t,
};
use crate::proc::{self, Heartbeat};

/// Accumulates one episode.
struct EpisodeLog {
    iteration: i32,
    episode: i32,
    /// Steps the episode was started with (from episode control), if known.
    steps: Option<i64>,
    expected: i64,
    prev_x: Option<Vec<f64>>,
    last_x: Option<Vec<f64>>,
    commands: BTreeMap<i64, robot_command_t>,
    rows: usize,
    state_cost: f64,
    input_cost: f64,
    compute_us: Vec<i64>,
    gaps: i32,
    duplicates: i32,
}

impl EpisodeLog {
    fn new(iteration: i32, episode: i32, steps: Option<i64>) -> EpisodeLog {
        EpisodeLog {
            iteration,
            episode,
            steps,
            expected: 0,
            prev_x: None,
            last_x: None,
            commands: BTreeMap::new(),
            rows: 0,
            state_cost: 0.0,
            input_cost: 0.0,
            compute_us: Vec::new(),
            gaps: 0,
            duplicates: 0,
        }
    }
}

/// The logger's state machine, separate from LCM so that it can be tested directly.
pub struct Logger {
    config: Config,
    writer: DatasetWriter,
    current: Option<EpisodeLog>,
    steps_of: BTreeMap<(i32, i32), i64>,
    /// Malformed messages dropped by the transport, added to the next report.
    pub dropped: i32,
    /// States waiting for the command they say was applied, with their arrival time
    /// ([`Logger::state_arrived`]).
    held: VecDeque<(robot_state_t, Instant)>,
    /// `substates.csv`, with `[model] substate_samples` > 0.
    substates: Option<DatasetWriter>,
    /// The report of the episode that ended last, sent again when its last state comes
    /// again (the plant repeats it until the next episode: a lost report cannot stall
    /// the run).
    last_report: Option<episode_report_t>,
    /// The samples of the periods whose transitions are not written yet, by (iteration,
    /// episode, seq of the state that ends the period).
    samples: BTreeMap<(i32, i32, i64), robot_substates_t>,
}

/// Periods' samples kept waiting for their transitions at most (the oldest go first).
const SAMPLES_KEPT: usize = 256;

/// How long a state waits for the command it says was applied before it is taken as a
/// gap. Commands and states come from different processes, and on a loaded machine the
/// command of step k can reach the log after the state of step k+1 that applied it
/// (seen with several lock-step runs on two cores).
pub const COMMAND_WAIT: Duration = Duration::from_millis(200);

impl Logger {
    pub fn open(config: &Config, out_dir: &Path) -> Result<Logger> {
        std::fs::create_dir_all(out_dir)
            .with_context(|| format!("creating {}", out_dir.display()))?;
        let header = dataset::header(&config.state_names(), &config.action_names());
        let writer = DatasetWriter::open(&out_dir.join("dataset.csv"), &header)?;
        let substates = if config.model.substate_samples > 0 {
            let header = dataset::substates_header(&config.state_names());
            Some(DatasetWriter::open(
                &out_dir.join("substates.csv"),
                &header,
            )?)
        } else {
            None
        };
        Ok(Logger {
            config: config.clone(),
            writer,
            current: None,
            steps_of: BTreeMap::new(),
            dropped: 0,
            held: VecDeque::new(),
            substates,
            samples: BTreeMap::new(),
            last_report: None,
        })
    }

    /// The states sampled inside a period arrived: kept until the transition of that
    /// period is written (then they go to `substates.csv` beside it). A message of the
    /// wrong shape or with a non-finite value is dropped and counted; without
    /// `[model] substate_samples` the messages are ignored.
    pub fn on_substates(&mut self, msg: robot_substates_t) {
        if self.substates.is_none() {
            return;
        }
        let n = self.config.state_dim();
        let k = msg.num_samples.max(0) as usize;
        let well_formed = k > 0
            && msg.state_dim as usize == n
            && msg.fraction.len() == k
            && msg.state.len() == k
            && msg.fraction.iter().all(|f| *f > 0.0 && *f < 1.0)
            && msg
                .state
                .iter()
                .all(|x| x.len() == n && x.iter().all(|v| v.is_finite()));
        if !well_formed {
            eprintln!(
                "log: substates of iteration {} episode {} seq {} are malformed; dropped",
                msg.iteration, msg.episode, msg.seq
            );
            self.dropped += 1;
            return;
        }
        self.samples
            .insert((msg.iteration, msg.episode, msg.seq), msg);
        while self.samples.len() > SAMPLES_KEPT {
            self.samples.pop_first();
        }
    }

    /// A state arrived at `now`: handled in arrival order, each once the command it
    /// says was applied is there or it has waited [`COMMAND_WAIT`]. Returns the reports
    /// of the episodes that ended.
    pub fn state_arrived(
        &mut self,
        st: robot_state_t,
        now: Instant,
    ) -> Result<Vec<episode_report_t>> {
        self.held.push_back((st, now));
        self.release(now)
    }

    /// A command arrived at `now`; the states waiting for it are handled.
    pub fn command_arrived(
        &mut self,
        cmd: robot_command_t,
        now: Instant,
    ) -> Result<Vec<episode_report_t>> {
        self.on_command(cmd);
        self.release(now)
    }

    /// Handles the held states that no longer wait (call it now and then: a state whose
    /// command never comes is handled, as a gap, after [`COMMAND_WAIT`]).
    pub fn release(&mut self, now: Instant) -> Result<Vec<episode_report_t>> {
        let mut reports = Vec::new();
        while let Some((st, at)) = self.held.front() {
            if self.awaits_command(st) && now.saturating_duration_since(*at) < COMMAND_WAIT {
                break;
            }
            let (st, _) = self.held.pop_front().expect("a front");
            reports.extend(self.on_state(&st)?);
        }
        Ok(reports)
    }

    /// Whether `st` would pair with a command the log has not seen (yet).
    fn awaits_command(&self, st: &robot_state_t) -> bool {
        self.current.as_ref().is_some_and(|ep| {
            (ep.iteration, ep.episode) == (st.iteration, st.episode)
                && st.seq == ep.expected
                && ep.prev_x.is_some()
                && st.command_seq >= 0
                && !ep.commands.contains_key(&st.command_seq)
        })
    }

    pub fn on_episode(&mut self, ctl: &episode_control_t) {
        if ctl.action == episode_control_t::ACTION_RESET {
            self.steps_of
                .insert((ctl.iteration, ctl.episode), ctl.steps as i64);
            if self.steps_of.len() > 1000 {
                let first = self.steps_of.keys().next().copied();
                if let Some(k) = first {
                    self.steps_of.remove(&k);
                }
            }
        }
    }

    pub fn on_command(&mut self, cmd: robot_command_t) {
        if let Some(ep) = self.current.as_mut() {
            if cmd.iteration == ep.iteration && cmd.episode == ep.episode {
                if ep.commands.contains_key(&cmd.seq) {
                    ep.duplicates += 1;
                } else if cmd.seq + 1 >= ep.expected {
                    ep.compute_us.push(cmd.compute_us);
                    ep.commands.insert(cmd.seq, cmd);
                }
            }
        }
    }

    /// Handles a state; returns the report when it ended an episode.
    pub fn on_state(&mut self, st: &robot_state_t) -> Result<Option<episode_report_t>> {
        let mut report = None;
        let key = (st.iteration, st.episode);
        let is_current = self
            .current
            .as_ref()
            .is_some_and(|e| (e.iteration, e.episode) == key);
        if !is_current {
            if st.seq != 0 {
                // A late state of an episode already closed (or never opened): not used.
                // The last state of the episode that ended last, repeated by the plant:
                // its report again, in case the first was lost.
                let again = self.last_report.as_ref().filter(|r| {
                    (r.iteration, r.episode) == key && st.status != robot_state_t::STATUS_RUNNING
                });
                return Ok(again.cloned());
            }
            if self.current.is_some() {
                report = self.finish(None)?;
            }
            let steps = self.steps_of.get(&key).copied();
            self.current = Some(EpisodeLog::new(st.iteration, st.episode, steps));
        }
        let joints = self.config.plant.joints.len();
        let points = self.config.plant.points.len();
        let Some(ep) = self.current.as_mut() else {
            return Ok(report);
        };
        if st.seq < ep.expected {
            ep.duplicates += 1;
            return Ok(report);
        }
        let x = match state_vector(st, joints, points) {
            Ok(x) => x,
            Err(why) => {
                eprintln!("log: {why}; state dropped");
                self.dropped += 1;
                return Ok(report);
            }
        };
        if st.seq > ep.expected {
            ep.gaps += (st.seq - ep.expected) as i32;
            ep.prev_x = None;
        }
        if let Some(prev) = ep.prev_x.take() {
            // The action of the transition is the command the plant applied over the
            // step: command seq-1 in lock-step; in real time possibly an older one (the
            // plant holds the last command) or none (zero torque after a timeout).
            let m = self.config.action_dim();
            let u = match st.command_seq {
                -1 => Some(vec![0.0; m]),
                k => ep
                    .commands
                    .get(&k)
                    .filter(|c| c.joint_torque.len() == m)
                    .map(|c| c.joint_torque.clone()),
            };
            match u {
                Some(u) => {
                    let row = Row {
                        iteration: ep.iteration,
                        episode: ep.episode,
                        step: st.seq - 1,
                        x: prev,
                        u,
                        x_next: x.clone(),
                    };
                    ep.input_cost += row.u.iter().map(|v| v * v).sum::<f64>();
                    self.writer.append(&row)?;
                    let key = (ep.iteration, ep.episode, st.seq);
                    if let (Some(w), Some(s)) = (self.substates.as_mut(), self.samples.remove(&key))
                    {
                        for (f, x) in s.fraction.iter().zip(&s.state) {
                            let mut v = Vec::with_capacity(1 + x.len());
                            v.push(*f);
                            v.extend_from_slice(x);
                            w.append_values(row.iteration, row.episode, row.step, &v)?;
                        }
                    }
                    ep.rows += 1;
                    ep.state_cost += self.config.task.eval_cost(&x);
                }
                None => ep.gaps += 1,
            }
        }
        // Commands older than the one this state says was applied can no longer pair.
        let keep_from = st.command_seq.max(0);
        ep.commands.retain(|&s, _| s >= keep_from);
        ep.expected = st.seq + 1;
        ep.prev_x = Some(x.clone());
        ep.last_x = Some(x);
        if st.status != robot_state_t::STATUS_RUNNING {
            report = self.finish(Some(st))?;
        }
        Ok(report)
    }

    /// Closes the current episode: fsync, then its report.
    fn finish(&mut self, last: Option<&robot_state_t>) -> Result<Option<episode_report_t>> {
        let Some(ep) = self.current.take() else {
            return Ok(None);
        };
        self.writer.sync()?;
        if let Some(w) = self.substates.as_mut() {
            w.sync()?;
        }
        let key = (ep.iteration, ep.episode);
        self.samples.retain(|k, _| (k.0, k.1) != key);
        let steps_taken = ep.expected - 1;
        let x_final = ep.last_x.clone().unwrap_or_default();
        let completed = last.is_some_and(|s| s.status == robot_state_t::STATUS_DONE)
            && ep.steps.is_none_or(|n| steps_taken >= n)
            && !self.config.task.terminated(&x_final);
        let success = !x_final.is_empty() && self.config.task.success(&x_final, completed);
        let n = ep.compute_us.len().max(1) as f64;
        let mean = ep.compute_us.iter().sum::<i64>() as f64 / n / 1000.0;
        let max = ep.compute_us.iter().copied().max().unwrap_or(0) as f64 / 1000.0;
        let report = episode_report_t {
            utime: proc::now_us(),
            iteration: ep.iteration,
            episode: ep.episode,
            steps: steps_taken.max(0) as i32,
            rows_written: ep.rows as i32,
            state_cost: ep.state_cost,
            input_cost: ep.input_cost,
            success,
            compute_ms_mean: mean,
            compute_ms_max: max,
            faults: last.map_or(0, |s| s.faults)
                + i32::from(last.is_some_and(|s| s.status == robot_state_t::STATUS_FAULT)),
            deadline_misses: last.map_or(0, |s| s.deadline_misses),
            gaps: ep.gaps,
            duplicates: ep.duplicates,
            dropped: std::mem::take(&mut self.dropped),
        };
        self.last_report = Some(report.clone());
        Ok(Some(report))
    }
}

pub fn run(config: &Config, out_dir: &Path) -> Result<()> {
    use crate::lcm::transport::escape_channel;
    use crate::lcm::LcmMessage;
    let mut logger = Logger::open(config, out_dir)?;
    let mut lcm = proc::open_lcm(config)?;
    let ch = config.lcm.channels();
    // One inbox for the three channels, so that messages are handled in arrival order
    // (a command arrives after the state it answers; it usually arrives before the next
    // state too, and when it does not, that state waits for it: Logger::state_arrived).
    let pattern = format!(
        "({}|{}|{}|{})",
        escape_channel(&ch.episode),
        escape_channel(&ch.state),
        escape_channel(&ch.substates),
        escape_channel(&ch.command)
    );
    let inbox = lcm.subscribe_raw_pattern(&pattern, 10_000)?;
    let mut hb = Heartbeat::start(&lcm, &ch, "log");
    let result = (|| -> Result<()> {
        while proc::turn(&mut lcm, &mut hb, Duration::from_millis(20))? {
            let mut shutdown = false;
            // The reports of the episodes that ended this turn, published after it.
            let mut reports = Vec::new();
            while let Some(raw) = inbox.pop() {
                let data = &raw.data;
                if raw.channel == ch.state {
                    match robot_state_t::decode(data) {
                        Ok(st) => reports.extend(logger.state_arrived(st, Instant::now())?),
                        Err(_) => logger.dropped += 1,
                    }
                } else if raw.channel == ch.substates {
                    match robot_substates_t::decode(data) {
                        Ok(msg) => logger.on_substates(msg),
                        Err(_) => logger.dropped += 1,
                    }
                } else if raw.channel == ch.command {
                    match robot_command_t::decode(data) {
                        Ok(cmd) => reports.extend(logger.command_arrived(cmd, Instant::now())?),
                        Err(_) => logger.dropped += 1,
                    }
                } else {
                    match episode_control_t::decode(data) {
                        Ok(ctl) => {
                            shutdown |= ctl.action == episode_control_t::ACTION_SHUTDOWN;
                            logger.on_episode(&ctl);
                        }
                        Err(_) => logger.dropped += 1,
                    }
                }
            }
            reports.extend(logger.release(Instant::now())?);
            for report in &reports {
                lcm.publish(&ch.report, report)?;
            }
            if inbox.overflowed() > 0 {
                anyhow::bail!("log: {} messages lost to a full queue", inbox.overflowed());
            }
            if shutdown {
                return Ok(());
            }
        }
        Ok(())
    })();
    proc::report_errors(&lcm, &hb, result)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(seq: i64, status: i8, theta: f64) -> robot_state_t {
        robot_state_t {
            seq,
            command_seq: seq - 1,
            iteration: 1,
            episode: 0,
            num_joints: 2,
            joint_position: vec![0.0, theta],
            joint_velocity: vec![0.0, 0.0],
            joint_torque_measured: vec![0.0, 0.0],
            status,
            ..Default::default()
        }
    }
    fn command(seq: i64, u: f64) -> robot_command_t {
        robot_command_t {
            seq,
            iteration: 1,
            episode: 0,
            num_joints: 1,
            joint_torque: vec![u],
            compute_us: 1000,
            ..Default::default()
        }
    }

    /// A logger of the cart-pole config writing into a directory of its own.
    fn open_log() -> (Logger, tempfile::TempDir) {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-shooting.toml");
        let cfg = crate::config::load(&path, &[]).unwrap().config;
        let dir = tempfile::tempdir().unwrap();
        (Logger::open(&cfg, dir.path()).unwrap(), dir)
    }

    #[test]
    fn pairs_counts_gaps_and_duplicates() {
        let (mut log, dir) = open_log();
        log.on_episode(&episode_control_t {
            iteration: 1,
            episode: 0,
            steps: 5,
            ..Default::default()
        });
        let run = robot_state_t::STATUS_RUNNING;
        assert!(log.on_state(&state(0, run, 0.1)).unwrap().is_none());
        log.on_command(command(0, 1.0));
        log.on_command(command(0, 1.0)); // re-sent: a duplicate
        assert!(log.on_state(&state(1, run, 0.1)).unwrap().is_none());
        assert!(log.on_state(&state(1, run, 0.1)).unwrap().is_none()); // duplicate state
        log.on_command(command(1, 2.0));
        // seq 2 and its command are lost: a gap; seq 3 cannot pair.
        log.on_command(command(3, 3.0));
        assert!(log.on_state(&state(3, run, 0.1)).unwrap().is_none());
        log.on_command(command(3, 3.0));
        let report = log
            .on_state(&state(4, robot_state_t::STATUS_DONE, 0.2))
            .unwrap()
            .expect("report at DONE");
        assert_eq!(report.rows_written, 2, "(0,1) and (3,4)");
        assert_eq!(report.gaps, 1);
        assert_eq!(report.duplicates, 3);
        assert!((report.state_cost - (0.01 + 0.04)).abs() < 1e-12);
        assert!((report.input_cost - (1.0 + 9.0)).abs() < 1e-12);
        assert!(!report.success, "4 steps of 5");
        let rows = crate::dataset::read_rows(&dir.path().join("dataset.csv"), 4, 1).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].step, 3);
        assert_eq!(rows[1].u, vec![3.0]);
    }

    /// With `[model] substate_samples`, each period's samples go to substates.csv beside
    /// its transition, under its step; a period without samples writes none, a malformed
    /// message is dropped and counted, and samples of periods never written are forgotten
    /// when their episode ends.
    #[test]
    fn writes_each_periods_samples_beside_its_transition() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-shooting.toml");
        let cfg = crate::config::load(&path, &["model.substate_samples=2".into()])
            .unwrap()
            .config;
        let dir = tempfile::tempdir().unwrap();
        let mut log = Logger::open(&cfg, dir.path()).unwrap();
        let subs = |seq: i64, v: f64| robot_substates_t {
            seq,
            iteration: 1,
            episode: 0,
            num_samples: 2,
            fraction: vec![1.0 / 3.0, 2.0 / 3.0],
            state_dim: 4,
            state: vec![vec![v, 0.0, 0.0, 0.0], vec![v + 0.5, 0.0, 0.0, 0.0]],
            ..Default::default()
        };
        let run = robot_state_t::STATUS_RUNNING;
        log.on_state(&state(0, run, 0.1)).unwrap();
        log.on_command(command(0, 1.0));
        log.on_substates(subs(1, 10.0));
        log.on_state(&state(1, run, 0.1)).unwrap();
        log.on_command(command(1, 2.0));
        // Period 2's samples never come; period 3's are malformed (a third state short).
        log.on_state(&state(2, run, 0.1)).unwrap();
        log.on_command(command(2, 3.0));
        let mut bad = subs(3, 30.0);
        bad.state[1].pop();
        log.on_substates(bad);
        log.on_state(&state(3, run, 0.1)).unwrap();
        log.on_command(command(3, 4.0));
        log.on_substates(subs(4, 40.0));
        // Samples of a period whose transition is never written: forgotten at the end.
        log.on_substates(subs(9, 90.0));
        let report = log
            .on_state(&state(4, robot_state_t::STATUS_DONE, 0.2))
            .unwrap()
            .expect("report at DONE");
        assert_eq!(report.rows_written, 4);
        assert_eq!(report.dropped, 1, "the malformed samples");
        assert!(log.samples.is_empty(), "{:?}", log.samples.keys());
        let got = crate::dataset::read_substates(&dir.path().join("substates.csv"), 4).unwrap();
        let keys: Vec<_> = got.keys().copied().collect();
        assert_eq!(keys, vec![(1, 0, 0), (1, 0, 3)], "periods 0→1 and 3→4");
        assert_eq!(got[&(1, 0, 3)][0], (1.0 / 3.0, vec![40.0, 0.0, 0.0, 0.0]));
        assert_eq!(got[&(1, 0, 3)][1], (2.0 / 3.0, vec![40.5, 0.0, 0.0, 0.0]));
    }

    /// The plant repeats an episode's last state until the next episode: each repeat
    /// brings that episode's report again (a lost report cannot stall the run), and
    /// writes nothing; a repeated running state brings nothing.
    #[test]
    fn a_repeated_last_state_sends_the_report_again() {
        let (mut log, dir) = open_log();
        let run = robot_state_t::STATUS_RUNNING;
        log.on_state(&state(0, run, 0.1)).unwrap();
        log.on_command(command(0, 1.0));
        let first = log
            .on_state(&state(1, robot_state_t::STATUS_DONE, 0.2))
            .unwrap()
            .expect("report at DONE");
        let again = log
            .on_state(&state(1, robot_state_t::STATUS_DONE, 0.2))
            .unwrap();
        assert_eq!(again.as_ref(), Some(&first));
        assert!(log.on_state(&state(1, run, 0.2)).unwrap().is_none());
        // Another episode's last state is not this report's.
        let mut other = state(1, robot_state_t::STATUS_DONE, 0.2);
        other.episode = 3;
        assert!(log.on_state(&other).unwrap().is_none());
        let rows = crate::dataset::read_rows(&dir.path().join("dataset.csv"), 4, 1).unwrap();
        assert_eq!(rows.len(), 1, "the repeats wrote nothing");
    }

    /// Without `[model] substate_samples` there is no substates.csv and samples are
    /// ignored.
    #[test]
    fn ignores_samples_when_not_configured() {
        let (mut log, dir) = open_log();
        log.on_substates(robot_substates_t {
            seq: 1,
            iteration: 1,
            num_samples: 1,
            fraction: vec![0.5],
            state_dim: 4,
            state: vec![vec![0.0; 4]],
            ..Default::default()
        });
        assert!(log.samples.is_empty());
        assert_eq!(log.dropped, 0);
        assert!(!dir.path().join("substates.csv").exists());
    }

    /// The command of step k reaching the log after the state of step k+1: that state
    /// waits for it, and the row is written, in order, with no gap; a command that never
    /// comes is a gap once the state has waited COMMAND_WAIT.
    #[test]
    fn a_command_late_for_the_next_state_still_pairs() {
        let (mut log, dir) = open_log();
        let run = robot_state_t::STATUS_RUNNING;
        let t0 = Instant::now();
        assert!(log
            .state_arrived(state(0, run, 0.1), t0)
            .unwrap()
            .is_empty());
        // State 1 before command 0, state 2 before command 1 as well.
        assert!(log
            .state_arrived(state(1, run, 0.1), t0)
            .unwrap()
            .is_empty());
        assert!(log
            .state_arrived(state(2, run, 0.2), t0)
            .unwrap()
            .is_empty());
        assert!(log.command_arrived(command(0, 1.0), t0).unwrap().is_empty());
        assert!(log.command_arrived(command(1, 2.0), t0).unwrap().is_empty());
        // Command 2 never comes: state 3 waits, then is a gap.
        assert!(log
            .state_arrived(state(3, run, 0.3), t0)
            .unwrap()
            .is_empty());
        assert!(log.release(t0 + COMMAND_WAIT / 2).unwrap().is_empty());
        assert!(log.release(t0 + COMMAND_WAIT).unwrap().is_empty());
        log.on_command(command(3, 4.0));
        let later = t0 + COMMAND_WAIT * 2;
        let reports = log
            .state_arrived(state(4, robot_state_t::STATUS_DONE, 0.4), later)
            .unwrap();
        assert_eq!(reports.len(), 1, "report at DONE");
        assert_eq!(reports[0].gaps, 1, "command 2 only");
        assert_eq!(
            reports[0].rows_written, 3,
            "(0,1), (1,2), (3,4): only (2,3) is lost"
        );
        let rows = crate::dataset::read_rows(&dir.path().join("dataset.csv"), 4, 1).unwrap();
        let steps: Vec<i64> = rows.iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![0, 1, 3]);
        assert_eq!(rows[0].u, vec![1.0]);
        assert_eq!(rows[1].u, vec![2.0]);
        assert_eq!(rows[2].u, vec![4.0]);
    }
}
