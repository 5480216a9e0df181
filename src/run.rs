//! `mbmpc run`: Algorithm 1 of the thesis as a scripted multi-process run. Starts `sim`,
//! `log` and `control` as child processes, collects the initial data, then alternates a
//! `train` child and MPC episodes, and writes the run directory (config.toml,
//! dataset.csv, models/, episodes.csv, iterations.csv, logs/).
//!
//! Children are killed when the runner exits for any reason (drop guards, SIGINT/SIGTERM
//! handling, and PR_SET_PDEATHSIG for a runner that is SIGKILLed). A child that dies or
//! falls silent stops the run with its name and log.
//!
//! `--resume DIR` continues a killed run after its last fully completed iteration: the
//! rows of the unfinished iteration are cut from dataset.csv and episodes.csv, its model
//! file removed, and the loop goes on from there; since every random stream derives
//! from (seed, iteration, episode), a resumed lock-step run writes the same data as an
//! uninterrupted one. `--record` writes all traffic under the run's prefix to
//! DIR/traffic.lcmlog. At the end the runner writes DIR/report/ (`mbmpc report`).

use std::collections::{HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use crate::config::{self, Config, KeepRecord, PolicyKind, Refit};
use crate::dataset;
use crate::lcm::transport::{Inbox, Lcm, RawMessage};
use crate::lcm::LcmMessage;
use crate::msg::{
    episode_control_t, episode_report_t, model_update_t, process_status_t, robot_command_t,
    robot_state_t,
};
use crate::proc;
use crate::record::EventLogWriter;
use crate::seeds::episode_seed;

/// Options of `mbmpc run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run directory; default `runs/<task>-<planner>-seed<seed>-<UTC time>`.
    pub out: Option<PathBuf>,
    /// `key=value` overrides.
    pub sets: Vec<String>,
    /// No progress bar, no per-iteration lines.
    pub quiet: bool,
    /// Also a line per episode.
    pub verbose: bool,
    /// Record all LCM traffic of the run's prefix to DIR/traffic.lcmlog.
    pub record: bool,
    /// Write DIR/report/ at the end.
    pub report: bool,
    /// The method's name in reports, written to DIR/label.
    pub label: Option<String>,
}

/// A child process that is killed and reaped when dropped.
pub struct ChildGuard {
    pub name: String,
    pub log: PathBuf,
    child: Option<Child>,
}

impl ChildGuard {
    /// Whether the child has exited, with its status.
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child
            .as_mut()
            .and_then(|c| c.try_wait().ok().flatten())
    }

    /// Waits up to `timeout` for the child to exit on its own.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(s) = self.exited() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    /// The child's process id, while it is ours to wait for.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Asks the child to stop (SIGTERM: it finishes its turn, syncs and exits), waits up
    /// to `timeout`, then kills it.
    pub fn terminate(&mut self, timeout: Duration) {
        if let Some(pid) = self.pid() {
            if self.exited().is_none() {
                // SAFETY: kill(2) with a pid of our own unreaped child.
                unsafe {
                    libc::kill(pid as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        if self.wait_timeout(timeout).is_none() {
            self.kill();
        }
    }

    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// The last lines of the child's log, for error messages.
    pub fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let start = lines.len().saturating_sub(15);
        lines[start..].join("\n")
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Starts `mbmpc <args>` as a child whose stdout and stderr go to `log`; the child dies
/// with the runner (PR_SET_PDEATHSIG). The child runs the runner's own executable through
/// /proc/self/exe, so a `cargo build` that replaces the file during a run neither breaks
/// the run nor mixes two builds in it.
pub fn spawn_role(name: &str, args: &[String], log: &Path, lcm_url: &str) -> Result<ChildGuard> {
    let path = std::env::current_exe().context("locating the mbmpc executable")?;
    let own = Path::new("/proc/self/exe");
    let exe = if own.exists() {
        own.to_path_buf()
    } else {
        path.clone()
    };
    let out = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone()?;
    let mut cmd = Command::new(exe);
    cmd.arg0(&path);
    // Children run in the log's folder, so that files MuJoCo writes on its own
    // (MUJOCO_LOG.TXT with its warnings) land beside the logs; every path passed is
    // absolute.
    if let Some(dir) = log.parent() {
        cmd.current_dir(dir);
    }
    cmd.args(args)
        .env("LCM_DEFAULT_URL", lcm_url)
        .stdin(Stdio::null())
        .stdout(Stdio::from(out))
        .stderr(Stdio::from(err));
    // SAFETY: prctl is async-signal-safe; it only sets this child's parent-death signal.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("starting {name} (log {})", log.display()))?;
    Ok(ChildGuard {
        name: name.to_string(),
        log: log.to_path_buf(),
        child: Some(child),
    })
}

/// Per-iteration summary (one row of iterations.csv). With `[experiment] refit =
/// "episode"` the prediction errors, losses and samples are those of the iteration's first
/// model (`model-<it>.json`) and `train_seconds` is the sum over all its refits.
#[derive(Debug, Clone, Default)]
pub struct IterationSummary {
    pub iteration: i32,
    pub episodes: usize,
    pub successes: usize,
    pub state_cost: f64,
    pub input_cost: f64,
    pub compute_ms_mean: f64,
    pub compute_ms_std: f64,
    pub compute_ms_max: f64,
    pub prediction_error: f64,
    pub prediction_error_horizon: f64,
    pub train_loss: f64,
    pub val_loss: f64,
    pub train_samples: i64,
    pub dataset_rows: usize,
    pub train_seconds: f64,
}

pub const ITERATIONS_HEADER: &str = "iteration,episodes,successes,state_cost,input_cost,compute_ms_mean,compute_ms_std,compute_ms_max,prediction_error,prediction_error_horizon,train_loss,val_loss,train_samples,dataset_rows,train_seconds";
pub const EPISODES_HEADER: &str = "iteration,episode,policy,steps,rows,state_cost,input_cost,success,compute_ms_mean,compute_ms_max,faults,deadline_misses,gaps,duplicates,dropped";

impl IterationSummary {
    fn csv_line(&self) -> String {
        format!(
            "{},{},{},{:e},{:e},{:.4},{:.4},{:.4},{:e},{:e},{:e},{:e},{},{},{:.2}",
            self.iteration,
            self.episodes,
            self.successes,
            self.state_cost,
            self.input_cost,
            self.compute_ms_mean,
            self.compute_ms_std,
            self.compute_ms_max,
            self.prediction_error,
            self.prediction_error_horizon,
            self.train_loss,
            self.val_loss,
            self.train_samples,
            self.dataset_rows,
            self.train_seconds
        )
    }
}

/// The result of a whole run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub initial_successes: usize,
    pub initial_episodes: usize,
    pub iterations: Vec<IterationSummary>,
}

fn append_line(path: &Path, header: &str, line: &str) -> Result<()> {
    let new = !path.exists();
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    if new {
        writeln!(f, "{header}")?;
    }
    writeln!(f, "{line}")?;
    f.sync_all()?;
    Ok(())
}

/// The model file trained for `iteration` in run directory `dir`.
fn model_path(dir: &Path, iteration: i32) -> PathBuf {
    episode_model_path(dir, iteration, 0)
}

/// The model for episode `episode` of an iteration: the iteration's model for episode 0,
/// `model-<it>-e<e>.json` for the others (`[experiment] refit = "episode"`).
fn episode_model_path(dir: &Path, iteration: i32, episode: i32) -> PathBuf {
    let name = if episode > 0 {
        format!("model-{iteration:03}-e{episode}.json")
    } else {
        format!("model-{iteration:03}.json")
    };
    dir.join("models").join(name)
}

/// What a name of [`episode_model_path`]'s (or of an ensemble member beside it) says:
/// (iteration, episode, whether it is a member file `….m<i>.json`). `None` for any
/// other name.
pub(crate) fn model_file_key(name: &str) -> Option<(i32, i32, bool)> {
    let stem = name.strip_prefix("model-")?.strip_suffix(".json")?;
    let (stem, member) = match stem.split_once(".m") {
        Some((base, i)) => (base, i.parse::<usize>().is_ok()),
        None => (stem, false),
    };
    let (it, ep) = match stem.split_once("-e") {
        Some((it, ep)) => (it, ep.parse().ok()?),
        None => (stem, 0),
    };
    if it.len() < 3 || !it.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((it.parse().ok()?, ep, member))
}

/// The runner's view of the children and the bus.
pub(crate) struct Session {
    lcm: Lcm,
    config: Config,
    dir: PathBuf,
    children: Vec<ChildGuard>,
    reports: Inbox<episode_report_t>,
    statuses: Inbox<process_status_t>,
    model_statuses: Inbox<model_update_t>,
    commands: Inbox<robot_command_t>,
    /// The plant's states, checked against the config's joints and points.
    states: Inbox<robot_state_t>,
    last_seen: HashMap<String, Instant>,
    pub(crate) compute_us: Vec<i64>,
    pub(crate) progress: Progress,
    /// Commands seen in the current episode (live progress).
    episode_commands: usize,
    recorder: Option<Recorder>,
    /// Process ids of this run's children (the trainers' too): a status from any other
    /// pid is another experiment's process on this run's channels.
    own_pids: HashSet<i32>,
    /// Set when another experiment was heard: the run then stops its own children
    /// without the shutdown message, which the other experiment's would take too.
    foreign: bool,
    /// With `plant.external` the plant is not a child but a process of the user's, known
    /// only by its heartbeats as process [`PLANT_ROLE`], from the pid first heard.
    plant_pid: Option<i32>,
    /// The model file the controller has confirmed last.
    current_model: Option<PathBuf>,
}

/// The plant's role name in `process_status_t`, whoever drives the plant.
const PLANT_ROLE: &str = "sim";

/// How long a process may stay silent before the run calls it hung.
const HUNG_AFTER: Duration = Duration::from_secs(15);

/// `--record`: every message under the run's prefix, written as an LCM event log.
struct Recorder {
    inbox: Inbox<RawMessage>,
    writer: EventLogWriter,
}

impl Recorder {
    fn save(&mut self) -> Result<()> {
        while let Some(m) = self.inbox.pop() {
            self.writer.write(m.recv_utime, &m.channel, &m.data)?;
        }
        if self.inbox.overflowed() > 0 {
            bail!(
                "recording: {} messages lost to a full queue",
                self.inbox.overflowed()
            );
        }
        Ok(())
    }
}

impl Session {
    /// Handles bus traffic for up to `dt`, and checks that every child is alive.
    fn pump(&mut self, dt: Duration) -> Result<()> {
        if proc::stopping() {
            bail!("interrupted");
        }
        self.lcm.handle_timeout(dt)?;
        self.lcm.drain()?;
        while let Some(s) = self.statuses.pop() {
            let plant = self.config.plant.external
                && s.process == PLANT_ROLE
                && self.plant_pid.is_none_or(|p| p == s.pid);
            if !plant && !self.own_pids.contains(&s.pid) {
                self.foreign = true;
                bail!(
                    "{}",
                    in_use_message(&self.config, &format!("{} (pid {})", s.process, s.pid))
                );
            }
            if plant {
                self.plant_pid = Some(s.pid);
                match s.state {
                    process_status_t::STATE_EXITING => bail!(
                        "the external plant (process {PLANT_ROLE}, pid {}) exited in the middle \
                         of the run; start it again and continue with mbmpc run --resume {}",
                        s.pid,
                        self.dir.display()
                    ),
                    process_status_t::STATE_ERROR => bail!(
                        "the external plant (process {PLANT_ROLE}, pid {}) stopped: {}; \
                         continue with mbmpc run --resume {} once it is back",
                        s.pid,
                        s.message,
                        self.dir.display()
                    ),
                    _ => {}
                }
            }
            if s.state == process_status_t::STATE_ERROR {
                let log = self.dir.join("logs").join(format!("{}.log", s.process));
                bail!(
                    "{} stopped: {} (log {})",
                    s.process,
                    s.message,
                    log.display()
                );
            }
            self.last_seen.insert(s.process.clone(), Instant::now());
        }
        while let Some(st) = self.states.pop() {
            let (joints, points) = (&self.config.plant.joints, &self.config.plant.points);
            if let Err(why) = crate::control::check_shape(&st, joints.len(), points.len()) {
                bail!(
                    "the plant's states do not fit the config: {why} (iteration {} episode {} \
                     seq {}). plant.joints names {} {joints:?} and plant.points {} \
                     {points:?}: a plant publishes exactly those, in that order (docs/robot.md)",
                    st.iteration,
                    st.episode,
                    st.seq,
                    joints.len(),
                    points.len()
                );
            }
        }
        while let Some(c) = self.commands.pop() {
            if c.policy == PolicyKind::Mpc.code() {
                self.compute_us.push(c.compute_us);
            }
            self.episode_commands += 1;
        }
        self.progress.live(self.episode_commands);
        if let Some(r) = self.recorder.as_mut() {
            r.save()?;
        }
        if self.config.plant.external {
            if let Some(seen) = self.last_seen.get(PLANT_ROLE) {
                if seen.elapsed() > HUNG_AFTER {
                    bail!(
                        "the external plant (process {PLANT_ROLE}, pid {}) is hung: no \
                         heartbeat for {:.0} s; continue with mbmpc run --resume {} once it \
                         is back",
                        self.plant_pid.unwrap_or(0),
                        seen.elapsed().as_secs_f64(),
                        self.dir.display()
                    );
                }
            }
        }
        for child in &mut self.children {
            if let Some(status) = child.exited() {
                bail!(
                    "{} exited unexpectedly ({status}); its log {}:\n{}",
                    child.name,
                    child.log.display(),
                    child.log_tail()
                );
            }
            if let Some(seen) = self.last_seen.get(&child.name) {
                if seen.elapsed() > HUNG_AFTER {
                    bail!(
                        "{} is hung: no heartbeat for {:.0} s (log {})",
                        child.name,
                        seen.elapsed().as_secs_f64(),
                        child.log.display()
                    );
                }
            }
        }
        Ok(())
    }

    /// Waits `lcm.ready_timeout_s` for every process ([`Session::wait_ready`]).
    pub(crate) fn ready(&mut self) -> Result<()> {
        self.wait_ready(Duration::from_secs_f64(self.config.lcm.ready_timeout_s))
    }

    fn wait_ready(&mut self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            self.pump(Duration::from_millis(20))?;
            let missing: Vec<&str> = self
                .children
                .iter()
                .filter(|c| !self.last_seen.contains_key(&c.name))
                .map(|c| c.name.as_str())
                .collect();
            let no_plant = self.config.plant.external && !self.last_seen.contains_key(PLANT_ROLE);
            if missing.is_empty() && !no_plant {
                return Ok(());
            }
            if Instant::now() > deadline && no_plant {
                bail!(
                    "no plant on this run's channels after {} s (lcm.url {}, lcm.prefix \"{}\"): \
                     with plant.external = true the run does not start one. Start the robot's \
                     bridge, or mbmpc sim {}, on those channels first (docs/robot.md)",
                    timeout.as_secs_f64(),
                    self.config
                        .lcm
                        .url
                        .as_deref()
                        .unwrap_or(crate::lcm::transport::DEFAULT_URL),
                    self.config.lcm.prefix,
                    self.dir.join("config.toml").display()
                );
            }
            if Instant::now() > deadline {
                bail!(
                    "{} did not report ready within {} s (logs in {})",
                    missing.join(", "),
                    timeout.as_secs(),
                    self.dir.join("logs").display()
                );
            }
        }
    }

    /// Runs one episode and returns the logger's report.
    pub(crate) fn episode(
        &mut self,
        iteration: i32,
        episode: i32,
        policy: PolicyKind,
        steps: usize,
    ) -> Result<episode_report_t> {
        let ch = self.config.lcm.channels();
        let msg = episode_control_t {
            utime: proc::now_us(),
            iteration,
            episode,
            action: episode_control_t::ACTION_RESET,
            policy: policy.code(),
            seed: episode_seed(self.config.experiment.seed, iteration, episode) as i64,
            steps: steps as i32,
        };
        self.lcm.publish(&ch.episode, &msg)?;
        self.episode_commands = 0;
        let timeout = Duration::from_secs_f64(self.config.lcm.episode_timeout_s);
        let deadline = Instant::now() + timeout;
        loop {
            self.pump(Duration::from_millis(20))?;
            while let Some(r) = self.reports.pop() {
                if r.iteration == iteration && r.episode == episode {
                    let line = format!(
                        "{},{},{:?},{},{},{:e},{:e},{},{:.4},{:.4},{},{},{},{},{}",
                        r.iteration,
                        r.episode,
                        policy,
                        r.steps,
                        r.rows_written,
                        r.state_cost,
                        r.input_cost,
                        u8::from(r.success),
                        r.compute_ms_mean,
                        r.compute_ms_max,
                        r.faults,
                        r.deadline_misses,
                        r.gaps,
                        r.duplicates,
                        r.dropped
                    )
                    .to_lowercase();
                    append_line(&self.dir.join("episodes.csv"), EPISODES_HEADER, &line)?;
                    return Ok(r);
                }
            }
            if Instant::now() > deadline {
                let malformed = match self.states.dropped() {
                    0 => String::new(),
                    n => format!(
                        "; {n} messages on {} were not robot_state_t ({}): a plant built from \
                         other lcmtypes?",
                        ch.state,
                        self.states
                            .last_decode_error()
                            .map_or_else(String::new, |e| e.to_string())
                    ),
                };
                bail!(
                    "iteration {iteration} episode {episode}: no episode report within {} s{malformed} (logs in {})",
                    timeout.as_secs(),
                    self.dir.join("logs").display()
                );
            }
        }
    }

    /// Trains the iteration's model in a child and waits until the controller loaded it.
    fn train(&mut self, iteration: i32, episode: i32) -> Result<(f64, f64, i64, f64)> {
        let model = episode_model_path(&self.dir, iteration, episode);
        let cfg = self.dir.join("config.toml");
        let mut args = vec![
            "train".to_string(),
            cfg.display().to_string(),
            "--data".into(),
            self.dir.join("dataset.csv").display().to_string(),
            "--out".into(),
            model.display().to_string(),
            "--iteration".into(),
            iteration.to_string(),
            "--episode".into(),
            episode.to_string(),
        ];
        // Warm start from the model before this one (the first trains from scratch): the
        // previous iteration's, or with refits per episode the previous episode's.
        let previous = match self.config.experiment.refit {
            Refit::Iteration => model_path(&self.dir, iteration - 1),
            Refit::Episode if episode > 0 => episode_model_path(&self.dir, iteration, episode - 1),
            Refit::Episode => {
                let last = self.config.experiment.episodes as i32 - 1;
                episode_model_path(&self.dir, iteration - 1, last)
            }
            // The model in use, or after a resume the run's newest.
            Refit::Failure => match &self.current_model {
                Some(p) => p.clone(),
                None => crate::play::newest_model(&self.dir)
                    .map(|(p, _)| p)
                    .unwrap_or_default(),
            },
        };
        if self.config.model.warm_start && previous.is_file() {
            args.push("--init".into());
            args.push(previous.display().to_string());
        }
        let url = self.config.lcm.url.clone().unwrap_or_default();
        let started = Instant::now();
        let mut child = spawn_role("train", &args, &self.dir.join("logs/train.log"), &url)?;
        self.own_pids.extend(child.pid().map(|p| p as i32));
        let timeout = Duration::from_secs_f64(self.config.lcm.train_timeout_s);
        loop {
            self.pump(Duration::from_millis(20))?;
            if let Some(status) = child.exited() {
                if !status.success() {
                    bail!(
                        "train exited with {status} (log {}):\n{}",
                        child.log.display(),
                        child.log_tail()
                    );
                }
                break;
            }
            if started.elapsed() > timeout {
                bail!(
                    "train did not finish within {} s (log {})",
                    timeout.as_secs(),
                    child.log.display()
                );
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        let s = self.confirm_model(&model)?;
        self.current_model = Some(model);
        Ok((s.train_loss, s.val_loss, s.samples, seconds))
    }

    /// Waits until the controller says it loaded the model file `model` (MODEL_STATUS
    /// accepted); its rejection is an error.
    fn confirm_model(&mut self, model: &Path) -> Result<model_update_t> {
        let want = std::fs::canonicalize(model).unwrap_or(model.to_path_buf());
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            self.pump(Duration::from_millis(20))?;
            while let Some(s) = self.model_statuses.pop() {
                if Path::new(&s.model_path) != want {
                    continue;
                }
                if s.status == model_update_t::STATUS_REJECTED {
                    bail!("the controller rejected {}: {}", s.model_path, s.message);
                }
                return Ok(s);
            }
            if Instant::now() > deadline {
                bail!(
                    "the controller did not confirm model {} within 60 s (log {})",
                    want.display(),
                    self.dir.join("logs/control.log").display()
                );
            }
        }
    }

    /// Hands the controller an existing model file (as the trainer does a new one) and
    /// waits until it has loaded it.
    pub(crate) fn use_model(&mut self, model: &Path, iteration: i32) -> Result<()> {
        let abs =
            std::fs::canonicalize(model).with_context(|| format!("model {}", model.display()))?;
        let msg = model_update_t {
            utime: proc::now_us(),
            iteration,
            model_path: abs.display().to_string(),
            content_hash: crate::model::file_sha256(&abs)?,
            samples: 0,
            train_loss: f64::NAN,
            val_loss: f64::NAN,
            status: model_update_t::STATUS_NEW,
            message: String::new(),
        };
        self.lcm.publish(&self.config.lcm.channels().model, &msg)?;
        self.confirm_model(&abs)?;
        self.current_model = Some(abs);
        Ok(())
    }
}

/// Where a run starts: from scratch, or after its last completed iteration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResumePoint {
    /// The initial data set is complete (all initial episodes in episodes.csv).
    pub initial_done: bool,
    /// Successes among the initial episodes already run.
    pub initial_successes: usize,
    /// The last iteration whose row is in iterations.csv (0: none).
    pub last_iteration: i32,
    /// Whether each MPC episode kept succeeded, in order (iterations 1..=`last_iteration`).
    pub mpc_successes: Vec<bool>,
}

impl ResumePoint {
    /// A new run.
    pub const FRESH: ResumePoint = ResumePoint {
        initial_done: false,
        initial_successes: 0,
        last_iteration: 0,
        mpc_successes: Vec::new(),
    };
}

/// Resolves the config, prepares the run directory and runs Algorithm 1.
pub fn run(config_path: &Path, opts: &RunOptions) -> Result<RunSummary> {
    let loaded = config::load(config_path, &opts.sets)?;
    let mut cfg = loaded.config;
    default_url(&mut cfg);
    cfg.validate()
        .map_err(|(k, w)| anyhow!("config {}: key `{k}`: {w}", config_path.display()))?;
    let dir = opts.out.clone().unwrap_or_else(|| {
        let kind = cfg.planner.kind_name();
        PathBuf::from("runs").join(format!(
            "{}-{}-seed{}-{}",
            cfg.task.name,
            kind,
            cfg.experiment.seed,
            utc_stamp()
        ))
    });
    if dir.join("iterations.csv").exists() || dir.join("dataset.csv").exists() {
        bail!(
            "{} already holds a run: choose another --out, remove it, or continue it with --resume",
            dir.display()
        );
    }
    check_channels_free(&cfg)?;
    std::fs::create_dir_all(dir.join("models"))?;
    std::fs::create_dir_all(dir.join("logs"))?;
    let dir = std::fs::canonicalize(&dir)?;
    config::write_resolved(&cfg, &dir.join("config.toml"))?;
    if let Some(label) = &opts.label {
        std::fs::write(dir.join("label"), format!("{label}\n"))?;
    }
    record_host(&dir);
    execute(cfg, dir, ResumePoint::FRESH, opts)
}

/// Sets `lcm.url`, when the config has none, to `LCM_DEFAULT_URL` or LCM's default, so
/// that every child and the run's own config.toml name the same one.
pub(crate) fn default_url(cfg: &mut Config) {
    if cfg.lcm.url.is_none() {
        cfg.lcm.url = Some(
            std::env::var("LCM_DEFAULT_URL")
                .unwrap_or_else(|_| crate::lcm::transport::DEFAULT_URL.to_string()),
        );
    }
}

/// Continues the run in `dir` after its last fully completed iteration (see
/// [`prepare_resume`]). `opts.sets` are applied to the run's config.toml (meant for
/// `lcm.*`: other changes make the run a different experiment).
pub fn resume(dir: &Path, opts: &RunOptions) -> Result<RunSummary> {
    let dir = std::fs::canonicalize(dir)
        .with_context(|| format!("resuming {}: no such run directory", dir.display()))?;
    let cfg_path = dir.join("config.toml");
    if !cfg_path.exists() {
        bail!(
            "resuming {}: no config.toml: not a run directory",
            dir.display()
        );
    }
    let mut cfg = config::load(&cfg_path, &opts.sets)?.config;
    default_url(&mut cfg);
    check_channels_free(&cfg)?;
    if !opts.sets.is_empty() {
        config::write_resolved(&cfg, &cfg_path)?;
    }
    std::fs::create_dir_all(dir.join("models"))?;
    std::fs::create_dir_all(dir.join("logs"))?;
    let point = prepare_resume(&dir, &cfg)?;
    if !opts.quiet {
        println!(
            "resuming {}: {}",
            dir.display(),
            if point.last_iteration > 0 {
                format!("after iteration {}", point.last_iteration)
            } else if point.initial_done {
                "after the initial data".to_string()
            } else {
                "from the start (the initial data was incomplete)".to_string()
            }
        );
    }
    record_host(&dir);
    execute(cfg, dir, point, opts)
}

/// Appends this machine to `dir/host.toml` ([`crate::host`]); a problem with that file is
/// printed, not fatal: it describes the run and holds none of its data.
pub(crate) fn record_host(dir: &Path) {
    match crate::host::record(dir, crate::host::this_host()) {
        Ok(None) => {}
        Ok(Some(warning)) => eprintln!("mbmpc run: warning: {warning}"),
        Err(e) => eprintln!(
            "mbmpc run: warning: {}: {e}",
            dir.join("host.toml").display()
        ),
    }
}

/// Cuts a run directory back to its last fully completed iteration: iterations.csv to
/// its consecutive complete rows 1..=k, dataset.csv, substates.csv and episodes.csv to the rows of
/// iterations <= k (iteration 0, the initial data, only when all its episodes are
/// there), models/ to model-001..k, and removes half-written files. Returns where the
/// loop continues.
pub fn prepare_resume(dir: &Path, cfg: &Config) -> Result<ResumePoint> {
    let iterations = dir.join("iterations.csv");
    let mut last = 0;
    if iterations.exists() {
        let text = std::fs::read(&iterations)?;
        let mut keep = 0usize;
        let mut pos = 0usize;
        for (k, line) in text.split_inclusive(|&b| b == b'\n').enumerate() {
            let complete = line.ends_with(b"\n");
            if k == 0 {
                if !complete {
                    break;
                }
                pos += line.len();
                keep = pos;
                continue;
            }
            let it = first_field(line);
            if !complete || it != Some(last + 1) || last >= cfg.experiment.iterations as i32 {
                break;
            }
            last += 1;
            pos += line.len();
            keep = pos;
        }
        truncate_file(&iterations, keep as u64)?;
    }
    let episodes = dir.join("episodes.csv");
    let dataset = dir.join("dataset.csv");
    // Initial data: complete only if every initial episode was reported.
    cut_after_iteration(&episodes, last)?;
    let mut initial_done = last > 0;
    let mut initial_successes = 0;
    let mut mpc_successes = Vec::new();
    if episodes.exists() {
        let text = std::fs::read_to_string(&episodes)?;
        mpc_successes = text
            .lines()
            .skip(1)
            .filter(|l| first_field(l.as_bytes()).is_some_and(|it| it > 0))
            .map(|l| l.split(',').nth(7) == Some("1"))
            .collect();
        let initial: Vec<&str> = text
            .lines()
            .skip(1)
            .filter(|l| first_field(l.as_bytes()) == Some(0))
            .collect();
        initial_done |= initial.len() >= cfg.initial.episodes;
        initial_successes = initial
            .iter()
            .filter(|l| l.split(',').nth(7) == Some("1"))
            .count();
    }
    let keep_through = if initial_done { last } else { -1 };
    cut_after_iteration(&episodes, keep_through)?;
    cut_after_iteration(&dataset, keep_through)?;
    cut_after_iteration(&dir.join("substates.csv"), keep_through)?;
    if !initial_done {
        initial_successes = 0;
    }
    let models = dir.join("models");
    if models.exists() {
        for entry in std::fs::read_dir(&models)? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            // model-007.json, its members model-007.m2.json, and the per-episode
            // models model-007-e3.json (and their members).
            let stale =
                name.starts_with('.') || model_file_key(&name).is_some_and(|(it, ..)| it > last);
            if stale {
                std::fs::remove_file(entry.path())?;
            }
        }
    }
    let _ = std::fs::remove_dir_all(dir.join("report"));
    Ok(ResumePoint {
        initial_done,
        initial_successes,
        last_iteration: last,
        mpc_successes,
    })
}

/// The first comma-separated field of a CSV line as an integer.
fn first_field(line: &[u8]) -> Option<i32> {
    let end = line.iter().position(|&b| b == b',').unwrap_or(line.len());
    std::str::from_utf8(&line[..end]).ok()?.trim().parse().ok()
}

/// Keeps the header and the rows up to the first one that is incomplete or belongs to
/// an iteration after `last` (-1: keep only the header).
fn cut_after_iteration(path: &Path, last: i32) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read(path)?;
    let mut keep = 0usize;
    for (k, line) in text.split_inclusive(|&b| b == b'\n').enumerate() {
        if !line.ends_with(b"\n") {
            break;
        }
        if k > 0 && first_field(line).is_none_or(|it| it > last) {
            break;
        }
        keep += line.len();
    }
    truncate_file(path, keep as u64)
}

fn truncate_file(path: &Path, len: u64) -> Result<()> {
    let f = OpenOptions::new()
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    if f.metadata()?.len() != len {
        f.set_len(len)
            .with_context(|| format!("truncating {}", path.display()))?;
        f.sync_all()?;
    }
    Ok(())
}

/// A file name in `dir` not taken yet: `stem.ext`, else `stem.1.ext`, `stem.2.ext`, ...
fn free_name(dir: &Path, stem: &str, ext: &str) -> PathBuf {
    let first = dir.join(format!("{stem}.{ext}"));
    if !first.exists() {
        return first;
    }
    (1..)
        .map(|k| dir.join(format!("{stem}.{k}.{ext}")))
        .find(|p| !p.exists())
        .unwrap_or(first)
}

/// How long a run listens on its channels before it starts: more than the heartbeat
/// period, so that every live mbmpc process there is heard.
const LISTEN_BEFORE_START: Duration = Duration::from_millis(1300);

/// The error for channels another experiment uses; `heard` names what was heard there.
fn in_use_message(cfg: &Config, heard: &str) -> String {
    format!(
        "another experiment is on this run's channels (lcm.url {}, lcm.prefix \"{}\"): heard {heard}. \
         Runs side by side need a port or a prefix of their own, e.g. --set lcm.prefix={}B_ \
         or --set \"lcm.url=udpm://239.255.76.67:<port>?ttl=0\"",
        cfg.lcm.url.as_deref().unwrap_or(crate::lcm::transport::DEFAULT_URL),
        cfg.lcm.prefix,
        cfg.lcm.prefix,
    )
}

/// Fails, before anything of the run is touched, when another experiment is using the
/// run's channels (the same `lcm.url` and `lcm.prefix`). Two runs there answer each
/// other's states, log each other's transitions and take each other's shutdown. Listens
/// for [`LISTEN_BEFORE_START`]; a run that starts at the same moment is caught later, by
/// the foreign pids of its heartbeats ([`Session::pump`]).
pub(crate) fn check_channels_free(cfg: &Config) -> Result<()> {
    let url = cfg.lcm.url.clone().unwrap_or_default();
    let mut lcm = Lcm::new(Some(&url))?;
    let ch = cfg.lcm.channels();
    let traffic = lcm.subscribe_raw_pattern(&ch.pattern(), 1000)?;
    let deadline = Instant::now() + LISTEN_BEFORE_START;
    while Instant::now() < deadline {
        lcm.handle_timeout(Duration::from_millis(50))?;
        lcm.drain()?;
        while let Some(m) = traffic.pop() {
            let status = (m.channel == ch.process)
                .then(|| process_status_t::decode(&m.data).ok())
                .flatten();
            // An external plant is on these channels before the run: its heartbeats,
            // and states it may still re-send from an episode it was in.
            let plant = cfg.plant.external
                && (m.channel == ch.state
                    || status.as_ref().is_some_and(|st| st.process == PLANT_ROLE));
            if plant {
                continue;
            }
            let heard = match status {
                Some(st) => format!("{} (pid {}) on {}", st.process, st.pid, m.channel),
                None => format!("a message on {}", m.channel),
            };
            bail!("{}", in_use_message(cfg, &heard));
        }
    }
    Ok(())
}

/// Starts the children and runs the loop from `point`; writes the report at the end.
fn execute(cfg: Config, dir: PathBuf, point: ResumePoint, opts: &RunOptions) -> Result<RunSummary> {
    let progress = Progress::new(&cfg, opts, &point);
    let (initial_successes, iterations) =
        with_session(&cfg, &dir, opts, progress, |s| run_loop(s, opts, &point))?;
    if opts.report {
        match crate::report::report(std::slice::from_ref(&dir), None) {
            Ok(r) if !opts.quiet => println!("report: {}", r.dir.display()),
            Ok(_) => {}
            // The run's data is complete; a report can be made again with `mbmpc report`.
            Err(e) => eprintln!("mbmpc run: warning: no report: {e}"),
        }
    }
    Ok(RunSummary {
        dir,
        initial_successes,
        initial_episodes: cfg.initial.episodes,
        iterations,
    })
}

/// Starts the children of a run in `dir` (whose config.toml they read), runs `body`
/// over them, then stops them (the shutdown message, or SIGTERM when another
/// experiment was heard) and saves the recording.
pub(crate) fn with_session<T>(
    cfg: &Config,
    dir: &Path,
    opts: &RunOptions,
    progress: Progress,
    body: impl FnOnce(&mut Session) -> Result<T>,
) -> Result<T> {
    let url = cfg.lcm.url.clone().unwrap_or_default();
    let cfg_path = dir.join("config.toml");
    proc::install_signal_handlers();

    // The run's own socket sees all of the run's traffic too (its reports among it).
    let mut lcm = Lcm::new(Some(&proc::lcm_url(cfg)))?;
    let ch = cfg.lcm.channels();
    let recorder = if opts.record {
        let path = free_name(dir, "traffic", "lcmlog");
        let inbox = lcm.subscribe_raw_pattern(&ch.pattern(), 200_000)?;
        Some(Recorder {
            inbox,
            writer: EventLogWriter::create(&path)?,
        })
    } else {
        None
    };
    let reports = lcm.subscribe::<episode_report_t>(&ch.report)?;
    let statuses = lcm.subscribe_with_capacity::<process_status_t>(&ch.process, 200)?;
    let model_statuses = lcm.subscribe::<model_update_t>(&ch.model_status)?;
    let commands = lcm.subscribe_with_capacity::<robot_command_t>(&ch.command, 1000)?;
    let states = lcm.subscribe_with_capacity::<robot_state_t>(&ch.state, 1000)?;
    let cfg_arg = cfg_path.display().to_string();
    let mut children = Vec::new();
    let roles: &[&str] = if cfg.plant.external {
        if !opts.quiet {
            println!(
                "plant: external, process {PLANT_ROLE} on lcm.url {url}, lcm.prefix \"{}\"",
                cfg.lcm.prefix
            );
        }
        &["log", "control"]
    } else {
        &[PLANT_ROLE, "log", "control"]
    };
    for &role in roles {
        let mut args = vec![role.to_string(), cfg_arg.clone()];
        if role == "log" {
            args.push("--out".into());
            args.push(dir.display().to_string());
        }
        children.push(spawn_role(
            role,
            &args,
            &dir.join("logs").join(format!("{role}.log")),
            &url,
        )?);
    }
    let own_pids = children
        .iter()
        .filter_map(ChildGuard::pid)
        .map(|p| p as i32)
        .collect();
    let mut s = Session {
        lcm,
        config: cfg.clone(),
        dir: dir.to_path_buf(),
        children,
        reports,
        statuses,
        model_statuses,
        commands,
        states,
        last_seen: HashMap::new(),
        compute_us: Vec::new(),
        progress,
        episode_commands: 0,
        recorder,
        own_pids,
        foreign: false,
        plant_pid: None,
        current_model: None,
    };
    let result = body(&mut s);
    s.progress.finish();
    if s.foreign {
        // The shutdown message would stop the other experiment's processes too.
        for c in &mut s.children {
            c.terminate(Duration::from_secs(3));
        }
    } else {
        // Ask the children to exit, then make sure they did.
        let bye = episode_control_t {
            utime: proc::now_us(),
            action: episode_control_t::ACTION_SHUTDOWN,
            ..Default::default()
        };
        let _ = s.lcm.publish(&ch.episode, &bye);
        for c in &mut s.children {
            if c.wait_timeout(Duration::from_secs(3)).is_none() {
                c.kill();
            }
        }
    }
    if let Some(r) = s.recorder.as_mut() {
        let _ = s.lcm.drain();
        let saved = r.save().and_then(|()| Ok(r.writer.flush()?));
        if result.is_ok() {
            saved?;
        }
        if !opts.quiet {
            println!("recorded {} LCM events", r.writer.events());
        }
    }
    result
}

fn run_loop(
    s: &mut Session,
    opts: &RunOptions,
    point: &ResumePoint,
) -> Result<(usize, Vec<IterationSummary>)> {
    s.ready()?;
    let cfg = s.config.clone();
    let started = Instant::now();
    let mut initial_successes = point.initial_successes;
    if !point.initial_done {
        for e in 0..cfg.initial.episodes {
            s.progress.episode_start(0, e, cfg.initial.steps);
            let r = s.episode(0, e as i32, cfg.initial.policy, cfg.initial.steps)?;
            initial_successes += usize::from(r.success);
            s.progress.episode_end(&r, cfg.initial.steps);
        }
        s.progress.lines_update("initial data done");
        if !opts.quiet {
            s.progress.println(&format!(
                "initial data: {} {:?} episodes of {} steps, {} successes ({:.1} s)",
                cfg.initial.episodes,
                cfg.initial.policy,
                cfg.initial.steps,
                initial_successes,
                started.elapsed().as_secs_f64()
            ));
        }
    }
    if !opts.quiet {
        s.progress.println(&format!(
            "{:>4} {:>9} {:>11} {:>11} {:>17} {:>8} {:>11} {:>11} {:>8}",
            "iter",
            "successes",
            "state_cost",
            "input_cost",
            "compute_ms(mean±σ)",
            "max_ms",
            "pred_err",
            "val_loss",
            "rows"
        ));
    }
    let mut out = Vec::new();
    let n = cfg.state_dim();
    let m = cfg.action_dim();
    let on_failure = cfg.experiment.refit == Refit::Failure;
    // With refits after failures only: whether the next episode needs a refit. A session
    // starts without a model, so it trains first, unless it resumes where the run would
    // have kept the model in use (the rule replayed over the episodes kept): then it
    // takes that model up again, the newest left by prepare_resume.
    let mut rule = FailureRule::new(cfg.experiment.keep_after_failure, cfg.experiment.episodes)
        .with_record(cfg.experiment.keep_record);
    rule.replay(&point.mpc_successes);
    if on_failure && point.last_iteration > 0 && !rule.refit {
        let (model, _) = crate::play::newest_model(&s.dir)?;
        s.use_model(&model, point.last_iteration)?;
    }
    for it in point.last_iteration + 1..=cfg.experiment.iterations as i32 {
        let (train_loss, val_loss, train_samples, train_seconds) = if on_failure && !rule.refit {
            (f64::NAN, f64::NAN, 0, 0.0)
        } else {
            s.progress.training(it);
            rule.trained();
            s.train(it, 0)?
        };
        let first_model = s
            .current_model
            .clone()
            .unwrap_or_else(|| model_path(&s.dir, it));
        s.compute_us.clear();
        let mut sum = IterationSummary {
            iteration: it,
            train_loss,
            val_loss,
            train_samples,
            train_seconds,
            ..Default::default()
        };
        for e in 0..cfg.experiment.episodes {
            if e > 0 && (cfg.experiment.refit == Refit::Episode || on_failure && rule.refit) {
                s.progress.training(it);
                rule.trained();
                let (.., seconds) = s.train(it, e as i32)?;
                sum.train_seconds += seconds;
            }
            s.progress.episode_start(it, e, cfg.task.steps);
            let r = s.episode(it, e as i32, PolicyKind::Mpc, cfg.task.steps)?;
            rule.episode(r.success);
            sum.episodes += 1;
            sum.successes += usize::from(r.success);
            sum.state_cost += r.state_cost;
            sum.input_cost += r.input_cost;
            sum.compute_ms_max = sum.compute_ms_max.max(r.compute_ms_max);
            s.progress.episode_end(&r, cfg.task.steps);
        }
        // Collect the commands of the last episode's final step too.
        s.pump(Duration::from_millis(5))?;
        let k = sum.episodes.max(1) as f64;
        sum.state_cost /= k;
        sum.input_cost /= k;
        let (mean, std) = mean_std(&s.compute_us);
        sum.compute_ms_mean = mean / 1000.0;
        sum.compute_ms_std = std / 1000.0;
        let rows = dataset::read_rows(&s.dir.join("dataset.csv"), n, m)?;
        sum.dataset_rows = rows.len();
        // The prediction errors of the model the planner used: an ensemble's mean.
        let model = crate::model::file::load_ensemble(&first_model, cfg.model.ensemble)?;
        let (e1, eh) = crate::evaluate::prediction_errors(&model, &rows, it, cfg.planner.horizon());
        sum.prediction_error = e1;
        sum.prediction_error_horizon = eh;
        append_line(
            &s.dir.join("iterations.csv"),
            ITERATIONS_HEADER,
            &sum.csv_line(),
        )?;
        s.progress.lines_update(&format!(
            "iteration {it} done: {}/{} successes",
            sum.successes, sum.episodes
        ));
        if !opts.quiet {
            s.progress.println(&format!(
                "{:>4} {:>6}/{:<2} {:>11.3e} {:>11.3e} {:>9.3}±{:<7.3} {:>8.3} {:>11.3e} {:>11.3e} {:>8}",
                it,
                sum.successes,
                sum.episodes,
                sum.state_cost,
                sum.input_cost,
                sum.compute_ms_mean,
                sum.compute_ms_std,
                sum.compute_ms_max,
                sum.prediction_error,
                sum.val_loss,
                sum.dataset_rows
            ));
        }
        out.push(sum);
    }
    if !opts.quiet {
        s.progress.println(&format!(
            "run finished in {:.1} s: {}",
            started.elapsed().as_secs_f64(),
            s.dir.display()
        ));
    }
    Ok((initial_successes, out))
}

/// When `refit = "failure"` refits: at the start, and after an MPC episode that failed,
/// unless the model in use succeeded in at least `keep` of its last `span` episodes
/// (`experiment.keep_after_failure` of `experiment.episodes`; without `keep`, after
/// every failure), or has a record of at least `record.successes` in its last
/// `record.of` episodes (`experiment.keep_record`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FailureRule {
    keep: Option<usize>,
    span: usize,
    record: Option<KeepRecord>,
    /// The outcomes of the model in use, oldest first.
    under: Vec<bool>,
    /// Whether the next episode needs a refit.
    pub refit: bool,
}

impl FailureRule {
    /// The rule at a run's start (no model yet: refit).
    pub fn new(keep: Option<usize>, span: usize) -> FailureRule {
        FailureRule {
            keep,
            span: span.max(1),
            record: None,
            under: Vec::new(),
            refit: true,
        }
    }

    /// The same rule, with `experiment.keep_record`'s long record as a second reason to
    /// keep a model.
    pub fn with_record(mut self, record: Option<KeepRecord>) -> FailureRule {
        self.record = record;
        self
    }

    /// The successes of the model in use in its last `n` episodes (all of them when it
    /// has had fewer).
    fn successes_in_last(&self, n: usize) -> usize {
        let tail = &self.under[self.under.len().saturating_sub(n)..];
        tail.iter().filter(|&&s| s).count()
    }

    /// A new model is in use.
    pub fn trained(&mut self) {
        self.under.clear();
        self.refit = false;
    }

    /// An MPC episode under the model in use ended.
    pub fn episode(&mut self, success: bool) {
        self.under.push(success);
        // The short rule counts whatever episodes the model has had; the record needs
        // `of` of them.
        let kept = self
            .keep
            .is_some_and(|k| self.successes_in_last(self.span) >= k)
            || self.record.is_some_and(|r| {
                self.under.len() >= r.of && self.successes_in_last(r.of) >= r.successes
            });
        self.refit = !success && !kept;
    }

    /// The rule after a run's MPC episodes (`successes`, in order), each preceded by the
    /// refit the rule asked for.
    pub fn replay(&mut self, successes: &[bool]) {
        for &s in successes {
            if self.refit {
                self.trained();
            }
            self.episode(s);
        }
    }
}

/// The current UTC time as `YYYYmmdd-HHMMSS`.
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// How `mbmpc run` shows progress: an indicatif bar on a terminal (stderr), plain
/// `progress:` lines on stderr otherwise (CI logs), nothing with --quiet. The bar
/// counts control steps (the planned steps of every episode of the run), so its rate
/// is steps per second and its ETA covers the episodes still to run (training time
/// shows up as a lower rate).
/// What went wrong on the bus or at the plant in an episode, for a warning line: the
/// plant's faults (commands not applied) and deadline misses, and the logger's gaps,
/// duplicates and dropped messages; `None` when nothing did.
fn episode_troubles(r: &episode_report_t) -> Option<String> {
    let parts: Vec<String> = [
        (
            i64::from(r.faults),
            "commands not applied (late, stale or malformed: zero torque instead)",
        ),
        (i64::from(r.deadline_misses), "deadline missed at the plant"),
        (i64::from(r.gaps), "steps missing from the data (gaps)"),
        (i64::from(r.duplicates), "duplicate messages"),
        (i64::from(r.dropped), "malformed messages dropped"),
    ]
    .into_iter()
    .filter(|&(n, _)| n > 0)
    .map(|(n, what)| format!("{what}: {n}"))
    .collect();
    (!parts.is_empty()).then(|| parts.join(", "))
}

pub(crate) struct Progress {
    mode: ProgressMode,
    verbose: bool,
    iterations: usize,
    episodes: usize,
    initial_episodes: usize,
    total: u64,
    done: u64,
    /// Steps done when this process started (a resumed run).
    done_at_start: u64,
    started: Instant,
    /// The planned steps of the current episode.
    current_steps: u64,
    stage: String,
}

enum ProgressMode {
    Off,
    Lines,
    Bar(indicatif::ProgressBar),
}

impl Progress {
    pub(crate) fn new(cfg: &Config, opts: &RunOptions, point: &ResumePoint) -> Progress {
        use std::io::IsTerminal;
        let init = (cfg.initial.episodes * cfg.initial.steps) as u64;
        let per_it = (cfg.experiment.episodes * cfg.task.steps) as u64;
        let total = init + per_it * cfg.experiment.iterations as u64;
        let done =
            if point.initial_done { init } else { 0 } + per_it * point.last_iteration.max(0) as u64;
        let mode = if opts.quiet {
            ProgressMode::Off
        } else if std::io::stderr().is_terminal() {
            let bar = indicatif::ProgressBar::with_draw_target(
                Some(total),
                indicatif::ProgressDrawTarget::stderr_with_hz(5),
            )
            .with_position(done);
            let style = indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30.cyan/blue} {pos}/{len} steps, {rate}, ETA {eta} · {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .with_key(
                "rate",
                |st: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.0} steps/s", st.per_sec());
                },
            );
            bar.set_style(style);
            bar.reset_eta();
            ProgressMode::Bar(bar)
        } else {
            ProgressMode::Lines
        };
        Progress {
            mode,
            verbose: opts.verbose,
            iterations: cfg.experiment.iterations,
            episodes: cfg.experiment.episodes,
            initial_episodes: cfg.initial.episodes,
            total,
            done,
            done_at_start: done,
            started: Instant::now(),
            current_steps: 0,
            stage: String::new(),
        }
    }

    fn set_message(&mut self, msg: String) {
        if let ProgressMode::Bar(b) = &self.mode {
            b.set_message(msg.clone());
        }
        self.stage = msg;
    }

    fn training(&mut self, it: i32) {
        self.set_message(format!("iteration {it}/{}: training", self.iterations));
    }

    pub(crate) fn episode_start(&mut self, it: i32, e: usize, steps: usize) {
        self.current_steps = steps as u64;
        let msg = if it == 0 {
            format!("initial data: episode {}/{}", e + 1, self.initial_episodes)
        } else {
            format!(
                "iteration {it}/{}: episode {}/{}",
                self.iterations,
                e + 1,
                self.episodes
            )
        };
        self.set_message(msg);
    }

    /// Steps seen so far in the current episode.
    fn live(&self, commands: usize) {
        if let ProgressMode::Bar(b) = &self.mode {
            b.set_position(self.done + (commands as u64).min(self.current_steps));
        }
    }

    pub(crate) fn episode_end(&mut self, r: &episode_report_t, planned: usize) {
        if let Some(what) = episode_troubles(r) {
            self.warn(&format!(
                "mbmpc run: warning: iteration {} episode {}: {what} (episodes.csv)",
                r.iteration, r.episode
            ));
        }
        self.done += planned as u64;
        self.current_steps = 0;
        if let ProgressMode::Bar(b) = &self.mode {
            b.set_position(self.done);
        }
        if self.verbose {
            self.println(&format!(
                "  iteration {} episode {}: {} steps, {}, state cost {:.3e}, input cost {:.3e}, compute {:.2} ms",
                r.iteration,
                r.episode,
                r.steps,
                if r.success { "success" } else { "failure" },
                r.state_cost,
                r.input_cost,
                r.compute_ms_mean
            ));
            let stage = self.stage.clone();
            self.lines_update(&stage);
        }
    }

    /// A plain progress line (only when not on a terminal).
    fn lines_update(&self, what: &str) {
        if let ProgressMode::Lines = self.mode {
            let secs = self.started.elapsed().as_secs_f64();
            let rate = (self.done - self.done_at_start) as f64 / secs.max(1e-9);
            let left = self.total.saturating_sub(self.done) as f64;
            let eta = if rate > 0.0 {
                format!("{:.0} s", left / rate)
            } else {
                "?".into()
            };
            eprintln!(
                "progress: {what}: {}/{} steps ({:.0} %), {:.0} steps/s, elapsed {:.0} s, ETA {eta}",
                self.done,
                self.total,
                100.0 * self.done as f64 / self.total.max(1) as f64,
                rate,
                secs
            );
        }
    }

    /// A line on stdout that does not garble the bar.
    fn println(&self, line: &str) {
        match &self.mode {
            ProgressMode::Bar(b) => b.suspend(|| println!("{line}")),
            _ => println!("{line}"),
        }
    }

    /// A line on stderr, even with `--quiet` (above the bar when there is one).
    fn warn(&self, line: &str) {
        match &self.mode {
            ProgressMode::Bar(b) => b.suspend(|| eprintln!("{line}")),
            _ => eprintln!("{line}"),
        }
    }

    fn finish(&self) {
        if let ProgressMode::Bar(b) = &self.mode {
            b.finish_and_clear();
        }
    }
}

pub(crate) fn mean_std(v: &[i64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<i64>() as f64 / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Opens a file for appending (used by tests that inspect logs).
pub fn open_append(path: &Path) -> std::io::Result<File> {
    OpenOptions::new().create(true).append(true).open(path)
}

#[cfg(test)]
mod tests {
    use super::FailureRule;
    use crate::config::KeepRecord;

    /// The refits the rule asks for before each of `outcomes`' episodes.
    fn refits(keep: Option<usize>, outcomes: &[bool]) -> Vec<bool> {
        refits_with(FailureRule::new(keep, 5), outcomes)
    }

    fn refits_with(mut rule: FailureRule, outcomes: &[bool]) -> Vec<bool> {
        outcomes
            .iter()
            .map(|&s| {
                let refit = rule.refit;
                if refit {
                    rule.trained();
                }
                rule.episode(s);
                refit
            })
            .collect()
    }

    #[test]
    fn without_keep_every_failure_refits() {
        let (s, f) = (true, false);
        assert_eq!(
            refits(None, &[f, s, s, f, f, s]),
            [true, true, false, false, true, true]
        );
    }

    #[test]
    fn a_model_that_mostly_succeeded_survives_one_failure() {
        let (s, f) = (true, false);
        // Four successes, a failure (4 of the last 5: kept), a second failure (3 of 5:
        // refit); the new model fails at once (0 of 1: refit).
        let outcomes = [s, s, s, s, f, f, f, s];
        assert_eq!(
            refits(Some(4), &outcomes),
            [true, false, false, false, false, false, true, true]
        );
        // With 3 of 5 the second failure is kept too, the third is not.
        assert_eq!(
            refits(Some(3), &[s, s, s, s, f, f, f, s]),
            [true, false, false, false, false, false, false, true]
        );
        // Only the model's last five count: a long record does not keep it forever.
        let mut long = vec![s; 20];
        long.extend([f, s, f, s]);
        let r = refits(Some(4), &long);
        assert_eq!(&r[20..], [false, false, false, true]);
    }

    #[test]
    fn a_long_record_keeps_a_model_through_a_second_failure() {
        let (s, f) = (true, false);
        let record = Some(KeepRecord {
            successes: 8,
            of: 10,
        });
        let rule = || FailureRule::new(Some(4), 5).with_record(record);
        // Eight successes, then failure, success, failure: 3 of the last 5 (the short
        // rule would refit) but 8 of the last 10: kept. A third failure makes it 7 of
        // 10 and 2 of 5: refit.
        let mut outcomes = vec![s; 8];
        outcomes.extend([f, s, f, s, f, s]);
        let r = refits_with(rule(), &outcomes);
        assert_eq!(&r[8..], [false, false, false, false, false, true]);
        // Without the record: refit at the second failure, and the new model refits at
        // its first.
        let without = refits(Some(4), &outcomes);
        assert_eq!(&without[8..], [false, false, false, true, false, true]);
        // A model used in fewer than 10 episodes has no record: the short rule alone.
        let short = [s, s, s, s, s, s, f, f, s];
        assert_eq!(refits_with(rule(), &short), refits(Some(4), &short));
        // The record counts the model's own episodes only: after a refit it starts anew.
        let mut again = vec![s; 10];
        again.extend([f, f, f, f]);
        let r = refits_with(rule(), &again);
        // 8 of 10 after two failures: kept; the third (7 of 10): refit; the new model's
        // failure (0 of 1): refit.
        assert_eq!(&r[10..], [false, false, false, true]);
    }

    #[test]
    fn replay_gives_the_rule_of_the_uninterrupted_run() {
        let (s, f) = (true, false);
        let outcomes = [f, s, s, s, s, f, s, f, f, s, s, f];
        let record = Some(KeepRecord {
            successes: 3,
            of: 4,
        });
        for (keep, record) in [
            (None, None),
            (Some(2), None),
            (Some(4), None),
            (Some(4), record),
        ] {
            for cut in 0..=outcomes.len() {
                let mut live = FailureRule::new(keep, 5).with_record(record);
                for &o in &outcomes[..cut] {
                    if live.refit {
                        live.trained();
                    }
                    live.episode(o);
                }
                let mut replayed = FailureRule::new(keep, 5).with_record(record);
                replayed.replay(&outcomes[..cut]);
                assert_eq!(
                    replayed, live,
                    "keep {keep:?}, record {record:?}, after {cut} episodes"
                );
            }
        }
    }
}
