//! `mbmpc run`: Algorithm 1 of the thesis as a scripted multi-process run. Starts `sim`,
//! `log` and `control` as child processes, collects the initial data, then alternates a
//! `train` child and MPC episodes, and writes the run directory (config.toml,
//! dataset.csv, models/, episodes.csv, iterations.csv, logs/).
//!
//! Children are killed when the runner exits for any reason (drop guards, SIGINT/SIGTERM
//! handling, and PR_SET_PDEATHSIG for a runner that is SIGKILLed). A child that dies or
//! falls silent stops the run with its name and log.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use crate::config::{self, Config, PolicyKind};
use crate::dataset;
use crate::lcm::transport::{Inbox, Lcm};
use crate::msg::{
    episode_control_t, episode_report_t, model_update_t, process_status_t, robot_command_t,
};
use crate::proc;
use crate::seeds::episode_seed;

/// Options of `mbmpc run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run directory; default `runs/<task>-<planner>-<seed>`.
    pub out: Option<PathBuf>,
    /// `key=value` overrides.
    pub sets: Vec<String>,
    /// No per-iteration lines.
    pub quiet: bool,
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
        self.child.as_mut().and_then(|c| c.try_wait().ok().flatten())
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
/// with the runner (PR_SET_PDEATHSIG).
pub fn spawn_role(name: &str, args: &[String], log: &Path, lcm_url: &str) -> Result<ChildGuard> {
    let exe = std::env::current_exe().context("locating the mbmpc executable")?;
    let out = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone()?;
    let mut cmd = Command::new(exe);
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

/// Per-iteration summary (one row of iterations.csv).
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

/// The runner's view of the children and the bus.
struct Session {
    lcm: Lcm,
    config: Config,
    dir: PathBuf,
    children: Vec<ChildGuard>,
    reports: Inbox<episode_report_t>,
    statuses: Inbox<process_status_t>,
    model_statuses: Inbox<model_update_t>,
    commands: Inbox<robot_command_t>,
    last_seen: HashMap<String, Instant>,
    compute_us: Vec<i64>,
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
            if s.state == process_status_t::STATE_ERROR {
                let log = self.dir.join("logs").join(format!("{}.log", s.process));
                bail!("{} stopped: {} (log {})", s.process, s.message, log.display());
            }
            self.last_seen.insert(s.process.clone(), Instant::now());
        }
        while let Some(c) = self.commands.pop() {
            if c.policy == PolicyKind::Mpc.code() {
                self.compute_us.push(c.compute_us);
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
                if seen.elapsed() > Duration::from_secs(15) {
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
            if missing.is_empty() {
                return Ok(());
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
    fn episode(&mut self, iteration: i32, episode: i32, policy: PolicyKind, steps: usize) -> Result<episode_report_t> {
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
                bail!(
                    "iteration {iteration} episode {episode}: no episode report within {} s (logs in {})",
                    timeout.as_secs(),
                    self.dir.join("logs").display()
                );
            }
        }
    }

    /// Trains the iteration's model in a child and waits until the controller loaded it.
    fn train(&mut self, iteration: i32) -> Result<(f64, f64, i64, f64)> {
        let model = self.dir.join("models").join(format!("model-{iteration:03}.json"));
        let cfg = self.dir.join("config.toml");
        let args = vec![
            "train".to_string(),
            cfg.display().to_string(),
            "--data".into(),
            self.dir.join("dataset.csv").display().to_string(),
            "--out".into(),
            model.display().to_string(),
            "--iteration".into(),
            iteration.to_string(),
        ];
        let url = self.config.lcm.url.clone().unwrap_or_default();
        let started = Instant::now();
        let mut child = spawn_role("train", &args, &self.dir.join("logs/train.log"), &url)?;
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
                bail!("train did not finish within {} s (log {})", timeout.as_secs(), child.log.display());
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        let want = std::fs::canonicalize(&model).unwrap_or(model.clone());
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
                return Ok((s.train_loss, s.val_loss, s.samples, seconds));
            }
            if Instant::now() > deadline {
                bail!("the controller did not confirm model {} within 60 s (log {})", want.display(), self.dir.join("logs/control.log").display());
            }
        }
    }
}

/// Resolves the config, prepares the run directory and runs Algorithm 1.
pub fn run(config_path: &Path, opts: &RunOptions) -> Result<RunSummary> {
    let loaded = config::load(config_path, &opts.sets)?;
    let mut cfg = loaded.config;
    let url = cfg
        .lcm
        .url
        .clone()
        .or_else(|| std::env::var("LCM_DEFAULT_URL").ok())
        .unwrap_or_else(|| crate::lcm::transport::DEFAULT_URL.to_string());
    cfg.lcm.url = Some(url.clone());
    cfg.validate().map_err(|(k, w)| anyhow!("config {}: key `{k}`: {w}", config_path.display()))?;
    let dir = opts.out.clone().unwrap_or_else(|| {
        let kind = cfg.planner.kind_name();
        PathBuf::from("runs").join(format!("{}-{}-seed{}", cfg.task.name, kind, cfg.experiment.seed))
    });
    if dir.join("iterations.csv").exists() || dir.join("dataset.csv").exists() {
        bail!("{} already holds a run: choose another --out or remove it", dir.display());
    }
    std::fs::create_dir_all(dir.join("models"))?;
    std::fs::create_dir_all(dir.join("logs"))?;
    let dir = std::fs::canonicalize(&dir)?;
    let cfg_path = dir.join("config.toml");
    config::write_resolved(&cfg, &cfg_path)?;
    proc::install_signal_handlers();

    let mut lcm = Lcm::new(Some(&url))?;
    let ch = cfg.lcm.channels();
    let reports = lcm.subscribe::<episode_report_t>(&ch.report)?;
    let statuses = lcm.subscribe_with_capacity::<process_status_t>(&ch.process, 200)?;
    let model_statuses = lcm.subscribe::<model_update_t>(&ch.model_status)?;
    let commands = lcm.subscribe_with_capacity::<robot_command_t>(&ch.command, 1000)?;
    let cfg_arg = cfg_path.display().to_string();
    let mut children = Vec::new();
    for role in ["sim", "log", "control"] {
        let mut args = vec![role.to_string(), cfg_arg.clone()];
        if role == "log" {
            args.push("--out".into());
            args.push(dir.display().to_string());
        }
        children.push(spawn_role(role, &args, &dir.join("logs").join(format!("{role}.log")), &url)?);
    }
    let mut s = Session {
        lcm,
        config: cfg.clone(),
        dir: dir.clone(),
        children,
        reports,
        statuses,
        model_statuses,
        commands,
        last_seen: HashMap::new(),
        compute_us: Vec::new(),
    };
    let result = run_loop(&mut s, opts);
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
    let (initial_successes, iterations) = result?;
    Ok(RunSummary {
        dir,
        initial_successes,
        initial_episodes: cfg.initial.episodes,
        iterations,
    })
}

fn run_loop(s: &mut Session, opts: &RunOptions) -> Result<(usize, Vec<IterationSummary>)> {
    s.wait_ready(Duration::from_secs(30))?;
    let cfg = s.config.clone();
    let started = Instant::now();
    let mut initial_successes = 0;
    for e in 0..cfg.initial.episodes {
        let r = s.episode(0, e as i32, cfg.initial.policy, cfg.initial.steps)?;
        initial_successes += usize::from(r.success);
    }
    if !opts.quiet {
        println!(
            "initial data: {} {:?} episodes of {} steps, {} successes ({:.1} s)",
            cfg.initial.episodes,
            cfg.initial.policy,
            cfg.initial.steps,
            initial_successes,
            started.elapsed().as_secs_f64()
        );
        println!("{:>4} {:>9} {:>11} {:>11} {:>17} {:>11} {:>11} {:>8}", "iter", "successes", "state_cost", "input_cost", "compute_ms(mean±σ)", "pred_err", "val_loss", "rows");
    }
    let mut out = Vec::new();
    let n = cfg.state_dim();
    let m = cfg.action_dim();
    for it in 1..=cfg.experiment.iterations as i32 {
        let (train_loss, val_loss, train_samples, train_seconds) = s.train(it)?;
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
            let r = s.episode(it, e as i32, PolicyKind::Mpc, cfg.task.steps)?;
            sum.episodes += 1;
            sum.successes += usize::from(r.success);
            sum.state_cost += r.state_cost;
            sum.input_cost += r.input_cost;
            sum.compute_ms_max = sum.compute_ms_max.max(r.compute_ms_max);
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
        let model_path = s.dir.join("models").join(format!("model-{it:03}.json"));
        let model = crate::model::file::load(&model_path)?;
        let (e1, eh) = crate::evaluate::prediction_errors(&model, &rows, it, cfg.planner.horizon());
        sum.prediction_error = e1;
        sum.prediction_error_horizon = eh;
        append_line(&s.dir.join("iterations.csv"), ITERATIONS_HEADER, &sum.csv_line())?;
        if !opts.quiet {
            println!(
                "{:>4} {:>6}/{:<2} {:>11.3e} {:>11.3e} {:>9.3}±{:<7.3} {:>11.3e} {:>11.3e} {:>8}",
                it,
                sum.successes,
                sum.episodes,
                sum.state_cost,
                sum.input_cost,
                sum.compute_ms_mean,
                sum.compute_ms_std,
                sum.prediction_error,
                sum.val_loss,
                sum.dataset_rows
            );
        }
        out.push(sum);
    }
    if !opts.quiet {
        println!("run finished in {:.1} s: {}", started.elapsed().as_secs_f64(), s.dir.display());
    }
    Ok((initial_successes, out))
}

fn mean_std(v: &[i64]) -> (f64, f64) {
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
