//! The experiment configuration: one TOML file, inline `--set a.b=c` overrides, relative
//! paths resolved against the file, and the resolved config written back out so that
//! every process of a run reads exactly the same settings.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::cost::CostConfig;
use crate::model::train::TrainConfig;
use crate::planner::PlannerConfig;
use crate::sim::plant::PlantConfig;
use crate::task::TaskConfig;

/// Why a configuration could not be used. Every variant names the file (or the
/// override) and, where it can, the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path}: override `{set}`: {why}")]
    Override {
        path: PathBuf,
        set: String,
        why: String,
    },
    #[error("config {path}: key `{key}`: {why}")]
    Invalid {
        path: PathBuf,
        key: String,
        why: String,
    },
    #[error("cannot write config {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The whole experiment: the task, the plant that realises it, the cost the planner
/// minimises, the planner, the learned model, the learning loop and the transport.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The task: episode length, action bounds, termination, success, evaluation cost.
    pub task: TaskConfig,
    /// The MuJoCo plant: MJCF file, the joints/actuators/sites that make state and action.
    pub plant: PlantConfig,
    /// The cost the planner minimises over its horizon (thesis eqs. 4.10, 4.16, 4.17).
    pub cost: CostConfig,
    /// The MPC optimizer (`kind = "random_shooting" | "cem" | "gradient"`).
    pub planner: PlannerConfig,
    /// The dynamics model and its training (thesis 3.3).
    pub model: TrainConfig,
    /// How the initial data set is collected (Algorithm 1, line 1).
    pub initial: InitialConfig,
    /// The learning loop: iterations, episodes, exploration, seed.
    pub experiment: ExperimentConfig,
    /// LCM transport and the step protocol.
    #[serde(default)]
    pub lcm: LcmConfig,
}

/// The policy an episode runs, as carried by `episode_control_t.policy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// Uniform random actions within the task's bounds (thesis 3.2's initial policy).
    Random,
    /// Joint-space PD toward the task's target plus noise (thesis 4.4.1, eq. 4.15).
    Pd,
    /// MPC over the current model, with epsilon-greedy exploration.
    Mpc,
}

impl PolicyKind {
    /// The `robot_command_t.POLICY_*` code of this policy.
    pub fn code(self) -> i8 {
        match self {
            PolicyKind::Random => 0,
            PolicyKind::Pd => 1,
            PolicyKind::Mpc => 2,
        }
    }
    /// The policy for a `POLICY_*` code.
    pub fn from_code(code: i8) -> Option<PolicyKind> {
        match code {
            0 => Some(PolicyKind::Random),
            1 => Some(PolicyKind::Pd),
            2 => Some(PolicyKind::Mpc),
            _ => None,
        }
    }
}

/// Initial data collection.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialConfig {
    /// Policy of the initial episodes: `random` (cart-pole) or `pd` (insertion).
    pub policy: PolicyKind,
    /// Number of initial episodes (cart-pole: 50; insertion: 15).
    pub episodes: usize,
    /// Steps per initial episode (cart-pole: 50; insertion: 100).
    pub steps: usize,
}

/// The learning loop of Algorithm 1.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Learning iterations (train, then `episodes` MPC episodes). Cart-pole: 10.
    pub iterations: usize,
    /// MPC episodes per iteration. Thesis: 5.
    pub episodes: usize,
    /// Run seed; every random stream (initial states, exploration, sampling, training)
    /// derives from it, the iteration and the episode. Default 0.
    #[serde(default)]
    pub seed: u64,
    /// Probability of a random action instead of the planner's at each MPC step
    /// (epsilon-greedy, Algorithm 1 line 9). Default 0.
    #[serde(default)]
    pub epsilon: f64,
    /// Range of the exploration action as a fraction of the action bounds
    /// (the "limited range" of Algorithm 1 line 10). Default 0.5.
    #[serde(default = "default_explore_range")]
    pub explore_range: f64,
    /// When the model is refitted: after every iteration's episodes (the thesis'
    /// Algorithm 1, the default) or after every episode. Default `iteration`.
    #[serde(default)]
    pub refit: Refit,
    /// With `refit = "failure"`: a model whose episode failed stays in use if it
    /// succeeded in at least this many of its last `episodes` episodes (the failed one
    /// included), so one failure of a good model does not replace it. Absent: every
    /// failure refits. The other schedules do not use it (so that `--set
    /// experiment.refit=iteration` gives the thesis' schedule on any config).
    #[serde(default)]
    pub keep_after_failure: Option<usize>,
    /// With `refit = "failure"`: a model whose episode failed also stays in use if it
    /// succeeded in at least `successes` of its last `of` episodes (the failed one
    /// included; a model used in fewer than `of` episodes has no record yet), so a
    /// model proven over many episodes is not replaced at its second failure within
    /// `experiment.episodes`. Absent: no such rule.
    #[serde(default)]
    pub keep_record: Option<KeepRecord>,
    /// Exploration when the plant is stuck (`[experiment.stall]`); off when absent.
    #[serde(default)]
    pub stall: Option<StallExplore>,
    /// Gain scales g of the PD prior, a choice of ours beyond the thesis: at every MPC
    /// step, for each g, the initial policy's PD action without its noise, g · (Kp (q_r −
    /// q) − Kd q̇) (`[task.pd]`), clamped to the bounds and held over the horizon, is
    /// scored through the model beside the planner's own sequences. CEM starts from the
    /// cheapest of them when it is cheaper than its warm start, and acts on it when it is
    /// still cheaper than CEM's result; random shooting ranks them with its draws. The
    /// gradient planner does not take them. Default empty: off.
    #[serde(default)]
    pub pd_candidates: Vec<f64>,
}

fn default_explore_range() -> f64 {
    0.5
}

/// `[experiment] keep_record`: the long record that keeps a model after a failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeepRecord {
    /// Successes needed, at least 1 and at most `of`.
    pub successes: usize,
    /// Episodes looked back, at least 1.
    pub of: usize,
}

/// Stall exploration, a choice of ours beyond the thesis' epsilon-greedy: at an MPC step
/// where a watched point has moved less than `distance` over the last `steps` steps and
/// the task's success test does not yet hold, the step explores with probability
/// `epsilon` (instead of `[experiment] epsilon`) over `range` × the action bounds
/// (instead of `explore_range`). A planner whose model is wrong in contact can push the
/// same way for the rest of an episode; the random pushes try what it does not predict,
/// and the data then holds their effect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StallExplore {
    /// Probability of a random action at a stalled step, in [0, 1].
    pub epsilon: f64,
    /// The random action's range as a fraction of the action bounds, in [0, 1].
    pub range: f64,
    /// Steps looked back, at least 1.
    pub steps: usize,
    /// Movement below which the point counts as stalled, in state units (m), > 0.
    pub distance: f64,
    /// State indices of the watched point. Default: the first point of a `points_near`
    /// success test.
    #[serde(default)]
    pub indices: Vec<usize>,
}

impl StallExplore {
    /// The watched indices: `indices`, else the success test's first point.
    pub fn watched(&self, task: &TaskConfig) -> Vec<usize> {
        if !self.indices.is_empty() {
            return self.indices.clone();
        }
        match &task.success {
            crate::task::Success::PointsNear { indices, .. } => {
                indices.iter().take(3).copied().collect()
            }
            crate::task::Success::Survive => Vec::new(),
        }
    }
}

/// When `mbmpc run` refits the model ([`ExperimentConfig::refit`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Refit {
    /// Once per iteration, before its episodes (thesis Algorithm 1): every episode of an
    /// iteration plans over the same model, trained on the `model.window_iterations`
    /// most recent iterations.
    #[default]
    Iteration,
    /// Before every episode: the same data, each model trained on the episodes run so
    /// far within a window of `model.window_iterations` iterations' worth of episodes
    /// that slides by one episode (the initial data counting as one iteration), warm
    /// started from the model before it. At an iteration's first episode the window is
    /// the per-iteration one. Models: `models/model-<it>.json` for the first episode,
    /// `models/model-<it>-e<e>.json` for episode e.
    Episode,
    /// As `Episode`, but only after an MPC episode that failed (and at the start of a
    /// run): a model under which the task succeeded stays in use, with the data still
    /// aggregated, until an episode fails (or, with `experiment.keep_after_failure`, until
    /// it fails too often). Each refit is warm-started from the model in use and trained
    /// on the per-episode window. A resume that needs no refit takes up the model in use
    /// again.
    Failure,
}

/// How the plant advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StepMode {
    /// The plant publishes state k and waits for the command answering k: deterministic,
    /// as fast as the CPU allows. The default for experiments.
    #[default]
    Lockstep,
    /// The plant steps on the wall clock and applies the latest command (zero-order
    /// hold); a late command is not applied (zero torque, counted as a fault).
    Realtime,
}

/// LCM transport and step protocol settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LcmConfig {
    /// LCM URL. Default: `LCM_DEFAULT_URL` if set, else `udpm://239.255.76.67:7667?ttl=0`.
    /// The runner writes the effective URL into the resolved config.
    #[serde(default)]
    pub url: Option<String>,
    /// Prefix of every channel name, so experiments side by side never mix. Default `MBMPC_`.
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// Step protocol. Default `lockstep`.
    #[serde(default)]
    pub mode: StepMode,
    /// Lock-step: the plant re-publishes a state after this long without its command, ms.
    /// Default 200.
    #[serde(default = "default_resend_ms")]
    pub resend_ms: u64,
    /// Lock-step: the plant gives up on an episode (status fault) after this long
    /// without a command, ms. Real-time: a command older than this is not applied.
    /// Default 5000 (lock-step) — set about one control period for real time.
    #[serde(default = "default_command_timeout_ms")]
    pub command_timeout_ms: u64,
    /// The runner's timeout for one episode, s. Default 120.
    #[serde(default = "default_episode_timeout_s")]
    pub episode_timeout_s: f64,
    /// The runner's timeout for one training run, s. Default 900.
    #[serde(default = "default_train_timeout_s")]
    pub train_timeout_s: f64,
    /// The runner's wait for every process to report ready, the external plant's too
    /// (`plant.external`), s. Default 30.
    #[serde(default = "default_ready_timeout_s")]
    pub ready_timeout_s: f64,
}

fn default_prefix() -> String {
    "MBMPC_".into()
}
fn default_resend_ms() -> u64 {
    200
}
fn default_command_timeout_ms() -> u64 {
    5000
}
fn default_episode_timeout_s() -> f64 {
    120.0
}
fn default_train_timeout_s() -> f64 {
    900.0
}
fn default_ready_timeout_s() -> f64 {
    30.0
}

impl Default for LcmConfig {
    fn default() -> Self {
        LcmConfig {
            url: None,
            prefix: default_prefix(),
            mode: StepMode::default(),
            resend_ms: default_resend_ms(),
            command_timeout_ms: default_command_timeout_ms(),
            episode_timeout_s: default_episode_timeout_s(),
            train_timeout_s: default_train_timeout_s(),
            ready_timeout_s: default_ready_timeout_s(),
        }
    }
}

/// The channel names of one run, all under the configured prefix.
#[derive(Debug, Clone)]
pub struct Channels {
    pub state: String,
    /// The plant's samples inside each control period (`[model] substate_samples`).
    pub substates: String,
    pub command: String,
    pub episode: String,
    pub report: String,
    pub model: String,
    pub model_status: String,
    pub process: String,
}

impl Channels {
    /// Every channel of the run.
    pub fn all(&self) -> [&str; 8] {
        [
            &self.state,
            &self.substates,
            &self.command,
            &self.episode,
            &self.report,
            &self.model,
            &self.model_status,
            &self.process,
        ]
    }

    /// An LCM subscription pattern (a POSIX extended regular expression, anchored by
    /// liblcm) matching exactly these channels. `<prefix>.*` would also match the
    /// channels of a longer prefix (`MBMPC_` would take `MBMPC_S1_STATE`).
    pub fn pattern(&self) -> String {
        let names: Vec<String> = self
            .all()
            .iter()
            .map(|c| crate::lcm::transport::escape_channel(c))
            .collect();
        format!("({})", names.join("|"))
    }
}

impl LcmConfig {
    pub fn channels(&self) -> Channels {
        let p = &self.prefix;
        Channels {
            state: format!("{p}STATE"),
            substates: format!("{p}SUBSTATES"),
            command: format!("{p}COMMAND"),
            episode: format!("{p}EPISODE"),
            report: format!("{p}EPISODE_REPORT"),
            model: format!("{p}MODEL"),
            model_status: format!("{p}MODEL_STATUS"),
            process: format!("{p}PROCESS_STATUS"),
        }
    }
}

/// A loaded configuration and where it came from.
#[derive(Debug, Clone)]
pub struct Loaded {
    pub config: Config,
    pub path: PathBuf,
}

/// Reads `path`, applies `overrides` (`a.b=c`, the value parsed as TOML, else taken as a
/// string), resolves relative paths against the file's folder and checks the result.
pub fn load(path: &Path, overrides: &[String]) -> Result<Loaded, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let mut value: toml::Value = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    for set in overrides {
        apply_override(&mut value, set).map_err(|why| ConfigError::Override {
            path: path.to_path_buf(),
            set: set.clone(),
            why,
        })?;
    }
    let mut config: Config =
        Config::deserialize(value).map_err(|e: toml::de::Error| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let base = path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    let base = std::fs::canonicalize(&base).unwrap_or(base);
    if !config.plant.model.as_os_str().is_empty() {
        config.plant.model = resolve_path(&base, &config.plant.model);
    }
    config
        .validate()
        .map_err(|(key, why)| ConfigError::Invalid {
            path: path.to_path_buf(),
            key,
            why,
        })?;
    Ok(Loaded {
        config,
        path: path.to_path_buf(),
    })
}

fn resolve_path(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        let joined = base.join(p);
        std::fs::canonicalize(&joined).unwrap_or(joined)
    }
}

/// Sets `a.b.c = value` in a TOML tree. The key must exist already unless its parent
/// table exists (so that optional keys can be set); unknown keys are caught when the
/// tree is deserialised.
fn apply_override(root: &mut toml::Value, set: &str) -> Result<(), String> {
    let (key, raw) = set
        .split_once('=')
        .ok_or_else(|| "expected key=value".to_string())?;
    let key = key.trim();
    if key.is_empty() {
        return Err("empty key".into());
    }
    let raw = raw.trim();
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    let mut node = root;
    for (i, part) in parts.iter().enumerate() {
        let table = node
            .as_table_mut()
            .ok_or_else(|| format!("`{}` is not a table", parts[..i].join(".")))?;
        if i + 1 == parts.len() {
            table.insert((*part).to_string(), value);
            return Ok(());
        }
        node = table
            .entry((*part).to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    Ok(())
}

impl Config {
    /// State dimension: joint positions and velocities, tracked points' positions and
    /// velocities.
    pub fn state_dim(&self) -> usize {
        self.plant.joints.len() * 2 + self.plant.points.len() * 6
    }
    /// Action dimension: one per actuator.
    pub fn action_dim(&self) -> usize {
        self.plant.actuators.len()
    }

    /// Names of the state vector's entries, in order (`q_<joint>`, `qd_<joint>`,
    /// `p_<site>_x`..., `pd_<site>_x`...).
    pub fn state_names(&self) -> Vec<String> {
        let mut names = Vec::with_capacity(self.state_dim());
        for j in &self.plant.joints {
            names.push(format!("q_{j}"));
        }
        for j in &self.plant.joints {
            names.push(format!("qd_{j}"));
        }
        for prefix in ["p", "pd"] {
            for s in &self.plant.points {
                for a in ["x", "y", "z"] {
                    names.push(format!("{prefix}_{s}_{a}"));
                }
            }
        }
        names
    }
    /// Names of the action's entries (`u_<actuator>`).
    pub fn action_names(&self) -> Vec<String> {
        self.plant
            .actuators
            .iter()
            .map(|a| format!("u_{a}"))
            .collect()
    }

    /// Cross-section checks; the error names the key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let m = self.action_dim();
        let n = self.state_dim();
        if m == 0 {
            return Err(("plant.actuators".into(), "at least one actuator".into()));
        }
        if self.plant.model.as_os_str().is_empty() && !self.plant.external {
            return Err((
                "plant.model".into(),
                "required: the plant's MJCF file (only a plant that is another process, \
                 plant.external = true, may go without)"
                    .into(),
            ));
        }
        self.task.validate(n, m)?;
        crate::cost::Cost::new(&self.cost, n, m)
            .map_err(|e| ("cost".to_string(), e.to_string()))?;
        if !(0.0..=1.0).contains(&self.experiment.epsilon) {
            return Err(("experiment.epsilon".into(), "must be in [0, 1]".into()));
        }
        if !(0.0..=1.0).contains(&self.experiment.explore_range) {
            return Err((
                "experiment.explore_range".into(),
                "must be in [0, 1]".into(),
            ));
        }
        // Checked where it is used: the other schedules take it and ignore it.
        if let (Some(k), Refit::Failure) =
            (self.experiment.keep_after_failure, self.experiment.refit)
        {
            let key = "experiment.keep_after_failure".to_string();
            if k == 0 || k >= self.experiment.episodes {
                return Err((
                    key,
                    format!(
                        "must be in 1..={} (of the last experiment.episodes = {} episodes, one failed)",
                        self.experiment.episodes.saturating_sub(1),
                        self.experiment.episodes
                    ),
                ));
            }
        }
        if let (Some(r), Refit::Failure) = (self.experiment.keep_record, self.experiment.refit) {
            if r.of == 0 {
                return Err((
                    "experiment.keep_record.of".into(),
                    "must be at least 1".into(),
                ));
            }
            if r.successes == 0 || r.successes > r.of {
                return Err((
                    "experiment.keep_record.successes".into(),
                    format!(
                        "must be in 1..={} (of the last keep_record.of episodes)",
                        r.of
                    ),
                ));
            }
        }
        if !self.experiment.pd_candidates.is_empty() {
            let key = "experiment.pd_candidates".to_string();
            if self.task.pd.is_none() {
                return Err((key, "needs a [task.pd] table (the PD it scales)".into()));
            }
            if matches!(self.planner, PlannerConfig::Gradient { .. }) {
                return Err((
                    key,
                    "the gradient planner takes no candidates (random_shooting or cem)".into(),
                ));
            }
            if let Some(g) = self
                .experiment
                .pd_candidates
                .iter()
                .find(|g| !(g.is_finite() && **g > 0.0))
            {
                return Err((key, format!("{g}: every gain scale must be finite and > 0")));
            }
        }
        if let Some(st) = &self.experiment.stall {
            let key = |k: &str| format!("experiment.stall.{k}");
            if !(0.0..=1.0).contains(&st.epsilon) {
                return Err((key("epsilon"), "must be in [0, 1]".into()));
            }
            if !(0.0..=1.0).contains(&st.range) {
                return Err((key("range"), "must be in [0, 1]".into()));
            }
            if st.steps == 0 {
                return Err((key("steps"), "must be at least 1".into()));
            }
            if !(st.distance.is_finite() && st.distance > 0.0) {
                return Err((key("distance"), "must be finite and > 0".into()));
            }
            let watched = st.watched(&self.task);
            if watched.is_empty() {
                return Err((
                    key("indices"),
                    "needed: the task's success test has no point to watch".into(),
                ));
            }
            if let Some(i) = watched.iter().find(|&&i| i >= n) {
                return Err((
                    key("indices"),
                    format!("index {i} is outside the {n}-value state"),
                ));
            }
        }
        if !(1..=16).contains(&self.model.ensemble) {
            return Err((
                "model.ensemble".into(),
                "must be between 1 and 16 members".into(),
            ));
        }
        if !(self.model.ensemble_spread.is_finite() && self.model.ensemble_spread >= 0.0) {
            return Err((
                "model.ensemble_spread".into(),
                "must be finite and at least 0".into(),
            ));
        }
        if self.model.substate_samples > 64 {
            return Err((
                "model.substate_samples".into(),
                "must be at most 64 (and fewer than the physics substeps of a control period)"
                    .into(),
            ));
        }
        if self.model.distance_features.len() > 16 {
            return Err((
                "model.distance_features".into(),
                "must have at most 16 features".into(),
            ));
        }
        if self
            .model
            .feature_members
            .is_some_and(|k| k > self.model.ensemble)
        {
            return Err((
                "model.feature_members".into(),
                "must be at most model.ensemble".into(),
            ));
        }
        if let Err(e) =
            crate::model::features::check(&self.model.distance_features, self.state_dim())
        {
            return Err(("model.distance_features".into(), e));
        }
        if !(1..=10).contains(&self.model.failed_episode_copies) {
            return Err((
                "model.failed_episode_copies".into(),
                "must be between 1 and 10".into(),
            ));
        }
        if self.initial.policy == PolicyKind::Mpc {
            return Err((
                "initial.policy".into(),
                "the initial data cannot come from MPC (there is no model yet)".into(),
            ));
        }
        if self.initial.policy == PolicyKind::Pd && self.task.pd.is_none() {
            return Err((
                "task.pd".into(),
                "initial.policy = \"pd\" needs [task.pd]".into(),
            ));
        }
        if self.initial.steps == 0 || self.task.steps == 0 {
            return Err((
                "task.steps".into(),
                "episodes need at least one step".into(),
            ));
        }
        for (key, v) in [
            ("lcm.episode_timeout_s", self.lcm.episode_timeout_s),
            ("lcm.train_timeout_s", self.lcm.train_timeout_s),
            ("lcm.ready_timeout_s", self.lcm.ready_timeout_s),
        ] {
            // Also bounds what Duration::from_secs_f64 takes without panicking.
            if !(v.is_finite() && v > 0.0 && v <= 1e9) {
                return Err((key.into(), format!("{v} s: must be > 0 and finite")));
            }
        }
        if let Some(url) = &self.lcm.url {
            crate::lcm::transport::validate_url(url)
                .map_err(|e| ("lcm.url".to_string(), e.to_string()))?;
        }
        Ok(())
    }

    /// The config as TOML text (the run directory's `config.toml`).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise: {e}\n"))
    }
}

/// Writes the resolved config atomically.
pub fn write_resolved(config: &Config, path: &Path) -> Result<(), ConfigError> {
    let text = format!(
        "# Resolved mbmpc configuration: every process of this run read this file.\n{}",
        config.to_toml()
    );
    crate::fsutil::write_atomic(path, text.as_bytes()).map_err(|source| ConfigError::Write {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn override_parses_values_and_strings() {
        let mut v: toml::Value = toml::from_str("[a]\nb = 1\n").unwrap();
        apply_override(&mut v, "a.b=2.5").unwrap();
        apply_override(&mut v, "a.c=hello").unwrap();
        apply_override(&mut v, "a.d=[1, 2]").unwrap();
        assert_eq!(v["a"]["b"].as_float(), Some(2.5));
        assert_eq!(v["a"]["c"].as_str(), Some("hello"));
        assert_eq!(v["a"]["d"].as_array().map(|a| a.len()), Some(2));
        assert!(apply_override(&mut v, "novalue").is_err());
        assert!(apply_override(&mut v, "a.b.c=1").is_err());
    }

    fn invalid_key(path: &Path, sets: &[&str]) -> Option<String> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        match load(path, &sets) {
            Err(ConfigError::Invalid { key, .. }) => Some(key),
            Err(e) => panic!("not a validation error: {e}"),
            Ok(_) => None,
        }
    }

    #[test]
    fn timeouts_must_be_positive_and_finite() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-cem.toml");
        for key in [
            "lcm.episode_timeout_s",
            "lcm.train_timeout_s",
            "lcm.ready_timeout_s",
        ] {
            for bad in ["-1.0", "0.0", "nan", "inf"] {
                let set = format!("{key}={bad}");
                assert_eq!(invalid_key(&cfg, &[&set]).as_deref(), Some(key), "{set}");
            }
            let set = format!("{key}=2.5");
            assert_eq!(invalid_key(&cfg, &[&set]), None, "{set}");
        }
    }

    #[test]
    fn only_an_external_plant_may_go_without_its_model() {
        let dir = tempfile::tempdir().unwrap();
        let src = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-cem.toml"),
        )
        .unwrap();
        let model_line = src
            .lines()
            .find(|l| l.starts_with("model = "))
            .expect("the config names its model");
        let cfg = dir.path().join("no-model.toml");
        std::fs::write(&cfg, src.replace(model_line, "")).unwrap();
        assert_eq!(invalid_key(&cfg, &[]).as_deref(), Some("plant.model"));
        let loaded = load(&cfg, &["plant.external=true".to_string()]).unwrap();
        assert!(loaded.config.plant.external);
        assert!(loaded.config.plant.model.as_os_str().is_empty());
        // The simulator refuses such a config with the key's name, not MuJoCo's error.
        let err = crate::sim::plant::Plant::load(&loaded.config.plant).unwrap_err();
        assert!(err.to_string().contains("model"), "{err}");
    }

    #[test]
    fn keep_after_failure_fits_an_iteration() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-cem.toml");
        let key = Some("experiment.keep_after_failure");
        let on_failure = "experiment.refit=failure";
        // cartpole-cem: 5 episodes per iteration, so 1..=4 of them with the failed one.
        for ok in ["1", "4"] {
            let set = format!("experiment.keep_after_failure={ok}");
            assert_eq!(invalid_key(&cfg, &[on_failure, &set]), None, "{set}");
        }
        for bad in ["0", "5", "9"] {
            let set = format!("experiment.keep_after_failure={bad}");
            assert_eq!(
                invalid_key(&cfg, &[on_failure, &set]).as_deref(),
                key,
                "{set}"
            );
        }
        // The other schedules take the key and do not use it, whatever its value (a
        // config that keeps after failures, run with fewer episodes and another schedule).
        for refit in ["iteration", "episode"] {
            let r = format!("experiment.refit={refit}");
            for set in [
                "experiment.keep_after_failure=3",
                "experiment.keep_after_failure=9",
            ] {
                assert_eq!(invalid_key(&cfg, &[&r, set]), None, "{r} {set}");
            }
        }
    }

    #[test]
    fn keep_record_needs_successes_within_its_episodes() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-cem.toml");
        let on_failure = "experiment.refit=failure";
        let ok = "experiment.keep_record={successes=8, of=10}";
        assert_eq!(invalid_key(&cfg, &[on_failure, ok]), None);
        let loaded = load(&cfg, &[on_failure.to_string(), ok.to_string()]).unwrap();
        assert_eq!(
            loaded.config.experiment.keep_record,
            Some(KeepRecord {
                successes: 8,
                of: 10
            })
        );
        for (bad, key) in [
            ("{successes=0, of=10}", "experiment.keep_record.successes"),
            ("{successes=11, of=10}", "experiment.keep_record.successes"),
            ("{successes=0, of=0}", "experiment.keep_record.of"),
        ] {
            let set = format!("experiment.keep_record={bad}");
            assert_eq!(
                invalid_key(&cfg, &[on_failure, &set]).as_deref(),
                Some(key),
                "{set}"
            );
        }
        // A misspelt field is refused, not ignored.
        let set = "experiment.keep_record={successes=8, off=10}";
        assert!(load(&cfg, &[on_failure.to_string(), set.to_string()]).is_err());
    }

    #[test]
    fn pd_candidates_need_a_pd_and_a_planner_that_scores_them() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let ok = "experiment.pd_candidates=[0.5, 1.0, 2.0]";
        let cem = dir.join("insertion-cem.toml");
        assert_eq!(invalid_key(&cem, &[ok]), None);
        let loaded = load(&cem, &[ok.to_string()]).unwrap();
        assert_eq!(loaded.config.experiment.pd_candidates, [0.5, 1.0, 2.0]);
        assert_eq!(
            invalid_key(&dir.join("insertion-shooting.toml"), &[ok]),
            None
        );
        let key = Some("experiment.pd_candidates");
        // Cart-pole has no [task.pd]; gradient descent scores no candidates.
        assert_eq!(
            invalid_key(&dir.join("cartpole-cem.toml"), &[ok]).as_deref(),
            key
        );
        assert_eq!(
            invalid_key(&dir.join("insertion-gradient.toml"), &[ok]).as_deref(),
            key
        );
        for bad in ["[0.0]", "[1.0, -2.0]", "[nan]"] {
            let set = format!("experiment.pd_candidates={bad}");
            assert_eq!(invalid_key(&cem, &[&set]).as_deref(), key, "{set}");
        }
    }

    #[test]
    fn substate_samples_are_bounded() {
        let cem = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/insertion-cem.toml");
        assert_eq!(invalid_key(&cem, &["model.substate_samples=4"]), None);
        assert_eq!(
            invalid_key(&cem, &["model.substate_samples=65"]).as_deref(),
            Some("model.substate_samples")
        );
    }

    #[test]
    fn distance_features_are_checked_against_the_state() {
        let cem = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/insertion-cem.toml");
        let key = Some("model.distance_features");
        let good = "model.distance_features=[{indices=[14,15],target=[0.4001,0.0]}]";
        assert_eq!(invalid_key(&cem, &[good]), None);
        for bad in [
            "[{indices=[31,32],target=[0.0,0.0]}]",
            "[{indices=[14,15],target=[0.4]}]",
            "[{indices=[],target=[]}]",
            "[{indices=[14,15],target=[0.4,0.0],radius=-0.01}]",
        ] {
            let set = format!("model.distance_features={bad}");
            assert_eq!(invalid_key(&cem, &[&set]).as_deref(), key, "{set}");
        }
        assert_eq!(invalid_key(&cem, &[good, "model.feature_members=3"]), None);
        assert_eq!(
            invalid_key(&cem, &[good, "model.feature_members=6"]).as_deref(),
            Some("model.feature_members")
        );
        let set = "model.distance_features=[{indices=[14],target=[0.4],scale=2.0}]".to_string();
        let err = load(&cem, &[set])
            .expect_err("a misspelt field")
            .to_string();
        assert!(
            err.contains("model.distance_features") && err.contains("scale"),
            "{err}"
        );
    }

    #[test]
    fn every_shipped_config_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut copies = std::collections::BTreeMap::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let loaded = load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let name = path.file_stem().unwrap().to_string_lossy().into_owned();
            let pd = &loaded.config.experiment.pd_candidates;
            // An option, off in every config (docs/insertion.md, twenty-fourth session).
            assert!(pd.is_empty(), "{name}: experiment.pd_candidates {pd:?}");
            let model = &loaded.config.model;
            // The samples inside each control period and the distance features, on 3 of
            // the 5 members, are in the CEM configs of the insertion tasks and in
            // insertion-shooting only (docs/insertion.md, twenty-fifth to thirtieth
            // sessions).
            let (samples, features, members) = match name.as_str() {
                "insertion-cem" | "obstacle-cem" | "insertion-shooting" => (4, 3, Some(3)),
                _ => (0, 0, None),
            };
            assert_eq!(
                model.substate_samples, samples,
                "{name}: model.substate_samples"
            );
            let found = model.distance_features.len();
            assert_eq!(found, features, "{name}: model.distance_features");
            assert_eq!(
                model.feature_members, members,
                "{name}: model.feature_members"
            );
            // Each feature measures from the task's own target: its indices and target
            // values are among the success test's.
            let success = match &loaded.config.task.success {
                crate::task::Success::PointsNear {
                    indices, target, ..
                } => indices.iter().zip(target).collect(),
                _ => std::collections::BTreeMap::new(),
            };
            for feature in &model.distance_features {
                for (i, t) in feature.indices.iter().zip(&feature.target) {
                    let want = success.get(i).copied().copied();
                    let want = want.unwrap_or_else(|| panic!("{name}: feature index {i}"));
                    let off = (want - *t as f64).abs();
                    assert!(off < 1e-6, "{name}: feature index {i}: {t} vs {want}");
                }
            }
            copies.insert(name, model.failed_episode_copies);
        }
        assert_eq!(copies.len(), 10, "{copies:?}");
        // Each config's comment and docs/insertion.md give the measurements behind its value.
        for (name, n) in &copies {
            let expected = match name.as_str() {
                "insertion-cem" | "insertion-shooting" => 5,
                "obstacle-cem" => 3,
                _ => 1,
            };
            assert_eq!(*n, expected, "{name}");
        }
    }
}
