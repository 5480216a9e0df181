//! `mbmpc log`: pairs state k, command k and state k+1 into one transition row of
//! `DIR/dataset.csv`. Checks seq numbers (a gap or a duplicate is counted, never written
//! silently); at the end of each episode it flushes and fsyncs, then publishes
//! `episode_report_t` with the episode's evaluation costs and success.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result};

use crate::config::Config;
use crate::control::state_vector;
use crate::dataset::{self, DatasetWriter, Row};
use crate::msg::{episode_control_t, episode_report_t, robot_command_t, robot_state_t};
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
}

impl Logger {
    pub fn open(config: &Config, out_dir: &Path) -> Result<Logger> {
        std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
        let header = dataset::header(&config.state_names(), &config.action_names());
        let writer = DatasetWriter::open(&out_dir.join("dataset.csv"), &header)?;
        Ok(Logger {
            config: config.clone(),
            writer,
            current: None,
            steps_of: BTreeMap::new(),
            dropped: 0,
        })
    }

    pub fn on_episode(&mut self, ctl: &episode_control_t) {
        if ctl.action == episode_control_t::ACTION_RESET {
            self.steps_of.insert((ctl.iteration, ctl.episode), ctl.steps as i64);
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
                return Ok(None);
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
            match ep.commands.remove(&(st.seq - 1)) {
                Some(cmd) if cmd.joint_torque.len() == self.config.action_dim() => {
                    let row = Row {
                        iteration: ep.iteration,
                        episode: ep.episode,
                        step: st.seq - 1,
                        x: prev,
                        u: cmd.joint_torque.clone(),
                        x_next: x.clone(),
                    };
                    self.writer.append(&row)?;
                    ep.rows += 1;
                    ep.state_cost += self.config.task.eval_cost(&x);
                    ep.input_cost += cmd.joint_torque.iter().map(|v| v * v).sum::<f64>();
                }
                _ => ep.gaps += 1,
            }
        }
        // Commands older than this state can no longer pair with anything.
        let seq = st.seq;
        ep.commands.retain(|&s, _| s >= seq);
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
            faults: last.map_or(0, |s| s.faults) + i32::from(last.is_some_and(|s| s.status == robot_state_t::STATUS_FAULT)),
            deadline_misses: last.map_or(0, |s| s.deadline_misses),
            gaps: ep.gaps,
            duplicates: ep.duplicates,
            dropped: std::mem::take(&mut self.dropped),
        };
        Ok(Some(report))
    }
}

pub fn run(config: &Config, out_dir: &Path) -> Result<()> {
    let mut logger = Logger::open(config, out_dir)?;
    let mut lcm = proc::open_lcm(config)?;
    let ch = config.lcm.channels();
    let episodes = lcm.subscribe::<episode_control_t>(&ch.episode)?;
    let states = lcm.subscribe_with_capacity::<robot_state_t>(&ch.state, 1000)?;
    let commands = lcm.subscribe_with_capacity::<robot_command_t>(&ch.command, 1000)?;
    let mut hb = Heartbeat::start(&lcm, &ch, "log");
    let mut seen_dropped = 0u64;
    let result = (|| -> Result<()> {
        loop {
            if proc::stopping() {
                return Ok(());
            }
            lcm.handle_timeout(Duration::from_millis(20))?;
            lcm.drain()?;
            hb.tick(&lcm);
            let dropped = states.dropped() + commands.dropped() + episodes.dropped();
            logger.dropped += (dropped - seen_dropped) as i32;
            seen_dropped = dropped;
            let mut shutdown = false;
            while let Some(ctl) = episodes.pop() {
                if ctl.action == episode_control_t::ACTION_SHUTDOWN {
                    shutdown = true;
                }
                logger.on_episode(&ctl);
            }
            // Commands first: command k is always sent before state k+1.
            while let Some(cmd) = commands.pop() {
                logger.on_command(cmd);
            }
            while let Some(st) = states.pop() {
                if let Some(report) = logger.on_state(&st)? {
                    lcm.publish(&ch.report, &report)?;
                }
                while let Some(cmd) = commands.pop() {
                    logger.on_command(cmd);
                }
            }
            if shutdown {
                return Ok(());
            }
        }
    })();
    proc::report_errors(&lcm, &hb, result)
}
