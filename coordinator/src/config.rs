//! The run configuration: one TOML file, every default written once (in the `Default` impls),
//! unknown keys rejected, every value validated with a message naming its key.
//!
//! `deploy/point-nav.toml` is the commented reference of every key; it equals the embedded
//! default (a test keeps the two in step). `--set key=value` overrides any key by its dotted
//! path before validation.

use psqd_actors::env::env_spec;
use psqd_core::EnvSpec;
use psqd_learner::config::{LearnerConfig, SubtaskSettings, ValueEstimator};
use psqd_transport::TransportKind;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;

/// A configuration that cannot run, naming the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("config: {0}")]
    Parse(String),
    #[error("config key {key}: {message}")]
    Invalid { key: String, message: String },
    #[error("--set {0:?}: expected key=value (e.g. --set budgets.pretrain_env_steps=20000)")]
    BadOverride(String),
}

fn invalid(key: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        message: message.into(),
    }
}

/// One subtask of the task, in priority order (the first is the most important).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubtaskConfig {
    /// A subtask of the environment (`actor env-info` lists them).
    pub name: String,
    /// Slack ε of this subtask as a constraint; required for all but the last subtask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epsilon: Option<f32>,
    /// Slack of this constraint while the levels below it adapt, in place of `epsilon` (absent:
    /// `epsilon`): the learner filters the retained replay and backs the adapted level's value
    /// up under it, and the actors' arbiter acts under it. The agent is `epsilon`'s: every
    /// evaluation, the exported policies and the report use it. Wider than `epsilon`, it lets
    /// the adapted level learn paths along the constraint's edge that the agent then keeps
    /// further from (`docs/algorithm.md`, "Adapting under a wider slack").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt_epsilon: Option<f32>,
    /// The value estimator of this subtask's TD target, replacing `learner.value_estimator`
    /// for it (`docs/algorithm.md`, "The value estimator").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_estimator: Option<ValueEstimator>,
    /// The reward scale (inverse temperature) of this subtask's TD target, replacing
    /// `learner.reward_scale` for it; its `epsilon` is in the units of the scaled Q.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_scale: Option<f32>,
}

/// TLS of the run's gRPC servers (PEM files). All three or none: with them the coordinator
/// and the learner serve TLS only (loopback too), and every client of the run verifies them
/// against `ca`. Relative paths are from the directory `coordinator up` starts in.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    /// The servers' certificate chain; it must name every host clients dial (and loopback, for
    /// the children and probes on the coordinator's host): `coordinator certs` makes one.
    pub cert: String,
    /// The certificate's private key.
    pub key: String,
    /// The CA clients verify the servers with.
    pub ca: String,
}

impl TlsConfig {
    /// Whether the run serves TLS.
    pub fn enabled(&self) -> bool {
        !self.cert.is_empty()
    }
}

/// When each training phase ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BudgetConfig {
    /// Episodes of uniform random actions each actor plays at the start of pre-training.
    pub warmup_episodes: u64,
    /// The fraction of training episodes (pre-training and online adaptation) that start from a
    /// state drawn uniformly over the whole free state space instead of the task's start
    /// distribution (exploring starts); evaluation always uses the task's starts.
    pub exploring_starts: f64,
    /// The fraction of pre-training episodes after the warm-up that actors play with the
    /// level-`n` arbiter over the nets being pre-trained (the zero-shot agent) instead of one
    /// subtask's Boltzmann policy. The replay then holds the constrained agent's own ways along
    /// the constraints, which offline adaptation has no other source for; 0: none.
    pub pretrain_arbiter_share: f64,
    /// Training episodes end (truncated, not terminal) after this many steps, so that more of
    /// them start, from the task's or the exploring starts; 0: at the environment's horizon.
    /// Evaluation always runs to the horizon.
    pub train_episode_steps: u32,
    /// Environment steps of pre-training, all actors together.
    pub pretrain_env_steps: u64,
    /// Environment steps of online adaptation per priority level.
    pub adapt_env_steps: u64,
    /// Adapt offline: from the retained replay only (filtered), no new interaction.
    pub adapt_offline: bool,
    /// Gradient steps of offline adaptation per priority level.
    pub adapt_gradient_steps: u64,
}

impl Default for BudgetConfig {
    fn default() -> Self {
        Self {
            warmup_episodes: 40,
            exploring_starts: 0.5,
            pretrain_arbiter_share: 0.0,
            train_episode_steps: 0,
            pretrain_env_steps: 30_000,
            adapt_env_steps: 15_000,
            adapt_offline: false,
            adapt_gradient_steps: 15_000,
        }
    }
}

/// How agents are evaluated between phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes from random starts, in addition to the fixed starts (point-nav's ten).
    pub random_starts: usize,
    /// Seed of the random starts and of the policy's sampling.
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            random_starts: 20,
            seed: 12345,
        }
    }
}

/// Actor process settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Transitions per batch sent to the learner.
    pub batch_size: usize,
    /// Period of the actor's heartbeat to the coordinator, in milliseconds.
    pub heartbeat_ms: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            batch_size: 32,
            heartbeat_ms: 200,
        }
    }
}

/// How children are supervised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisionConfig {
    /// Restarts of one child before the run fails.
    pub max_restarts: u32,
    /// First restart delay; doubles with each restart of the same child.
    pub backoff_ms: u64,
    /// A child silent, or whose loop counter has not moved, for this long is killed and
    /// restarted (an actor only while the learner is healthy: it waits on the learner).
    pub heartbeat_timeout_ms: u64,
    /// Seconds between the learner's periodic mid-phase checkpoints (0 = only at phase ends).
    pub checkpoint_every_s: u64,
    /// A child that ran this long before dying had recovered: its restart budget starts over.
    pub stable_after_s: u64,
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        Self {
            max_restarts: 5,
            backoff_ms: 250,
            heartbeat_timeout_ms: 10_000,
            checkpoint_every_s: 30,
            stable_after_s: 60,
        }
    }
}

/// Bounds on the values the learner accepts, beyond finiteness: a record outside them is
/// refused whole (a finite reward of 3e38 overflows the loss as surely as a NaN), counted in the
/// status with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Largest |value| of an observation component.
    pub max_abs_obs: f32,
    /// Half-width of the action box the recorded actions must lie in: the environments' box is
    /// [−1, 1]^d, and the grid sampler's jitter may reach a little beyond it.
    pub max_abs_action: f32,
    /// Largest |reward| of any subtask.
    pub max_abs_reward: f32,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_abs_obs: 1e4,
            max_abs_action: 2.0,
            max_abs_reward: 1e4,
        }
    }
}

impl LimitsConfig {
    /// The same bounds as the wire check takes them.
    pub fn values(&self) -> psqd_core::wire::ValueLimits {
        psqd_core::wire::ValueLimits {
            max_abs_obs: self.max_abs_obs,
            max_abs_action: self.max_abs_action,
            max_abs_reward: self.max_abs_reward,
        }
    }
}

/// The file as written: every key optional, defaults from `Default`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfigFile {
    /// `point-nav` or `planar-arm`.
    pub env: String,
    /// Seed of the whole run (actors, learner, evaluation derive theirs from it).
    pub seed: u64,
    /// Actor processes on this host.
    pub actors: usize,
    /// `shm` (iceoryx2, one host) or `grpc`.
    pub transport: String,
    /// Where the coordinator's gRPC API listens.
    pub listen: String,
    /// Where the learner's gRPC data service listens (transport = grpc); port 0 = any free one.
    pub learner_listen: String,
    /// The address actors are told to reach the learner at, `HOST` or `HOST:PORT` (no port: the
    /// port it bound); empty: the bound address. Needed when `learner_listen` is a wildcard
    /// (`0.0.0.0`, `[::]`), which reaches nobody.
    pub learner_advertise: String,
    /// Lets the coordinator's or the learner's gRPC bind an address beyond loopback without TLS
    /// (`[tls]`): tokens and data would cross the network in clear text. Off: such a `listen` or
    /// `learner_listen` is refused unless the run has TLS.
    pub insecure: bool,
    /// TLS of the coordinator's and the learner's gRPC servers.
    pub tls: TlsConfig,
    /// A file holding the actors' token (hex digits, as `coordinator token` writes), e.g. a
    /// mounted secret, so actors elsewhere can be given it before the run starts; empty: the
    /// run draws one (and keeps it across resumes). Either way it is in `RUN_DIR/token`.
    pub actor_token_file: String,
    /// Where the Prometheus text endpoint (`GET /metrics`) listens; port 0 = any free one.
    pub metrics_listen: String,
    /// Subtasks in priority order.
    pub subtasks: Vec<SubtaskConfig>,
    pub budgets: BudgetConfig,
    pub eval: EvalConfig,
    pub actor: ActorConfig,
    pub supervision: SupervisionConfig,
    pub limits: LimitsConfig,
    /// Learner hyper-parameters; its `eps` comes from `subtasks[].epsilon`.
    pub learner: LearnerConfig,
}

impl Default for RunConfigFile {
    fn default() -> Self {
        let mut learner = LearnerConfig::default();
        // Tuned for a ≤ 10 min default run on 2 cores (the paper used a 20×20 grid):
        // a 10×10 grid.
        learner.sampler.grid.side = 10;
        learner.sampler.grid.jitter_std = 0.1;
        Self {
            env: "point-nav".into(),
            seed: 0,
            actors: 2,
            transport: "shm".into(),
            listen: "127.0.0.1:50051".into(),
            learner_listen: "127.0.0.1:0".into(),
            learner_advertise: String::new(),
            insecure: false,
            tls: TlsConfig::default(),
            actor_token_file: String::new(),
            metrics_listen: "127.0.0.1:0".into(),
            subtasks: vec![
                // The top constraint backs up the hard value with a slack below the learned
                // net's error at the U's corners; the goals learn at a lower temperature, so
                // that the entropy of a small allowed set does not outweigh their rewards;
                // `top_reach`'s slack is half a step's reward, since a whole step admits
                // standing still (docs/algorithm.md, RESULTS.md "The top priority from every
                // start").
                SubtaskConfig {
                    name: "obstacle".into(),
                    epsilon: Some(0.5),
                    adapt_epsilon: None,
                    value_estimator: Some(ValueEstimator::Max),
                    reward_scale: None,
                },
                SubtaskConfig {
                    name: "top_reach".into(),
                    epsilon: Some(1.5),
                    adapt_epsilon: None,
                    value_estimator: None,
                    reward_scale: Some(3.0),
                },
                SubtaskConfig {
                    name: "side_reach".into(),
                    epsilon: None,
                    adapt_epsilon: None,
                    value_estimator: None,
                    reward_scale: Some(3.0),
                },
            ],
            budgets: BudgetConfig::default(),
            eval: EvalConfig::default(),
            actor: ActorConfig::default(),
            supervision: SupervisionConfig::default(),
            limits: LimitsConfig::default(),
            learner,
        }
    }
}

/// A validated configuration, with what follows from it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    pub file: RunConfigFile,
    /// The run's spec: the environment's dims with the subtasks in the run's priority order.
    pub spec: EnvSpec,
    /// For each run subtask, its index in the environment's reward vector.
    pub reward_index: Vec<usize>,
    pub transport: TransportKind,
    pub listen: SocketAddr,
    pub learner_listen: SocketAddr,
    pub metrics_listen: SocketAddr,
}

impl RunConfig {
    /// Parses TOML text, applies `--set` overrides, validates.
    pub fn from_toml(text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let mut value: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        for o in overrides {
            apply_override(&mut value, o)?;
        }
        if value.get("learner").and_then(|l| l.get("eps")).is_some() {
            return Err(invalid(
                "learner.eps",
                "set each constraint's slack as subtasks[].epsilon instead",
            ));
        }
        for (per_subtask, instead) in [
            ("subtask_value_estimators", "subtasks[].value_estimator"),
            ("subtask_reward_scales", "subtasks[].reward_scale"),
        ] {
            if value
                .get("learner")
                .and_then(|l| l.get(per_subtask))
                .is_some()
            {
                return Err(invalid(
                    format!("learner.{per_subtask}"),
                    format!("set it per subtask as {instead} instead"),
                ));
            }
        }
        let file: RunConfigFile = toml::Value::Table(value)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse(e.to_string()))?;
        Self::validate(file)
    }

    /// The resolved configuration of the run in `run_dir` (its `config.toml`).
    pub fn load(run_dir: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        let path = run_dir.join("config.toml");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{} is not a run directory (reading {})",
                run_dir.display(),
                path.display()
            )
        })?;
        Self::from_toml(&text, &[]).with_context(|| format!("parsing {}", path.display()))
    }

    /// The embedded default, with overrides.
    pub fn default_with(overrides: &[String]) -> Result<Self, ConfigError> {
        Self::from_toml("", overrides)
    }

    /// The resolved configuration as TOML (written to the run directory and sent to children).
    pub fn to_toml(&self) -> String {
        let mut value = toml::Table::try_from(&self.file).expect("a run config always serialises");
        // ε lives in `subtasks[].epsilon`; the learner's copy is derived on load.
        if let Some(learner) = value.get_mut("learner").and_then(toml::Value::as_table_mut) {
            learner.remove("eps");
            learner.remove("subtask_value_estimators");
            learner.remove("subtask_reward_scales");
        }
        toml::to_string(&value).expect("a toml table always serialises")
    }

    /// Checks every value and derives the run's spec.
    pub fn validate(mut file: RunConfigFile) -> Result<Self, ConfigError> {
        let env = env_spec(&file.env).map_err(|e| invalid("env", e.to_string()))?;
        // One subtask is a plain soft Q-learning run (the baselines train such runs).
        if file.subtasks.is_empty() {
            return Err(invalid(
                "subtasks",
                "need at least 1 subtask (in priority order), got none",
            ));
        }
        let mut reward_index = Vec::new();
        for (i, s) in file.subtasks.iter().enumerate() {
            let key = format!("subtasks[{i}].name");
            let idx = env.subtask_index(&s.name).ok_or_else(|| {
                invalid(
                    &key,
                    format!(
                        "{:?} is not a subtask of {} (it has {:?})",
                        s.name, env.name, env.subtasks
                    ),
                )
            })?;
            if reward_index.contains(&idx) {
                return Err(invalid(key, format!("{:?} is listed twice", s.name)));
            }
            reward_index.push(idx);
            let last = i + 1 == file.subtasks.len();
            match (s.epsilon, last) {
                (None, false) => {
                    return Err(invalid(
                        format!("subtasks[{i}].epsilon"),
                        "required for every subtask but the last",
                    ));
                }
                (Some(_), true) => {
                    return Err(invalid(
                        format!("subtasks[{i}].epsilon"),
                        "the last subtask is not a constraint; remove its epsilon",
                    ));
                }
                (Some(e), false) if !(e.is_finite() && e >= 0.0) => {
                    return Err(invalid(
                        format!("subtasks[{i}].epsilon"),
                        format!("{e} must be finite and ≥ 0"),
                    ));
                }
                _ => {}
            }
            if let Some(e) = s.adapt_epsilon {
                let key = format!("subtasks[{i}].adapt_epsilon");
                if s.epsilon.is_none() {
                    return Err(invalid(
                        key,
                        "only a constraint (a subtask with an epsilon) adapts under a slack",
                    ));
                }
                if !(e.is_finite() && e >= 0.0) {
                    return Err(invalid(key, format!("{e} must be finite and ≥ 0")));
                }
            }
            if let Some(c) = s.reward_scale
                && !(c.is_finite() && c > 0.0)
            {
                return Err(invalid(
                    format!("subtasks[{i}].reward_scale"),
                    format!("{c} must be finite and > 0"),
                ));
            }
        }
        let settings: Vec<SubtaskSettings> = file
            .subtasks
            .iter()
            .map(|s| SubtaskSettings {
                epsilon: s.epsilon,
                adapt_epsilon: s.adapt_epsilon,
                value_estimator: s.value_estimator,
                reward_scale: s.reward_scale,
            })
            .collect();
        file.learner.set_subtasks(&settings);
        let spec = EnvSpec {
            subtasks: file.subtasks.iter().map(|s| s.name.clone()).collect(),
            ..env
        };
        file.learner
            .validate_for(&spec)
            .map_err(|e| invalid("learner", e.to_string()))?;
        let transport: TransportKind = file.transport.parse().map_err(|_| {
            invalid(
                "transport",
                format!("{:?} is neither \"shm\" nor \"grpc\"", file.transport),
            )
        })?;
        let listen: SocketAddr = file
            .listen
            .parse()
            .map_err(|e| invalid("listen", format!("{:?}: {e}", file.listen)))?;
        let learner_listen: SocketAddr = file
            .learner_listen
            .parse()
            .map_err(|e| invalid("learner_listen", format!("{:?}: {e}", file.learner_listen)))?;
        let tls = &file.tls;
        let tls_set = [&tls.cert, &tls.key, &tls.ca]
            .iter()
            .filter(|p| !p.is_empty())
            .count();
        if tls_set != 0 && tls_set != 3 {
            return Err(invalid(
                "tls",
                "set all of tls.cert, tls.key and tls.ca (PEM files; `coordinator certs` makes \
                 them), or none",
            ));
        }
        let beyond_loopback = |key: &'static str, addr: SocketAddr| {
            if addr.ip().is_loopback() || file.insecure || tls.enabled() {
                return Ok(());
            }
            Err(invalid(
                key,
                format!(
                    "{addr} is not a loopback address, and the run has no TLS: its tokens and \
                     data would cross the network in clear text. Set [tls] cert, key and ca \
                     (`coordinator certs` makes them), or bind loopback and tunnel the port, or \
                     set insecure = true to accept clear text"
                ),
            ))
        };
        beyond_loopback("listen", listen)?;
        if transport == TransportKind::Grpc {
            beyond_loopback("learner_listen", learner_listen)?;
            if learner_listen.ip().is_unspecified() && file.learner_advertise.is_empty() {
                return Err(invalid(
                    "learner_listen",
                    format!(
                        "{learner_listen} binds every interface but reaches nobody as an \
                         address: set learner_advertise to the host (or host:port) actors \
                         reach the learner at"
                    ),
                ));
            }
        }
        if !file.learner_advertise.is_empty() {
            psqd_transport::control::advertised(&file.learner_advertise, 1)
                .map_err(|e| invalid("learner_advertise", e))?;
        }
        let metrics_listen: SocketAddr = file
            .metrics_listen
            .parse()
            .map_err(|e| invalid("metrics_listen", format!("{:?}: {e}", file.metrics_listen)))?;
        if file.actors > 16 {
            return Err(invalid(
                "actors",
                format!("{} is not in 0..=16", file.actors),
            ));
        }
        if file.actors == 0 && transport != TransportKind::Grpc {
            return Err(invalid(
                "actors",
                "0 (only actors joining from other hosts) needs transport = \"grpc\": over shm \
                 actors run on the learner's host",
            ));
        }
        let b = &file.budgets;
        if !(0.0..=1.0).contains(&b.exploring_starts) {
            return Err(invalid(
                "budgets.exploring_starts",
                format!("{} is not in [0, 1]", b.exploring_starts),
            ));
        }
        if !(0.0..=1.0).contains(&b.pretrain_arbiter_share) {
            return Err(invalid(
                "budgets.pretrain_arbiter_share",
                format!("{} is not in [0, 1]", b.pretrain_arbiter_share),
            ));
        }
        if b.pretrain_env_steps == 0 {
            return Err(invalid("budgets.pretrain_env_steps", "must be > 0"));
        }
        if !b.adapt_offline && b.adapt_env_steps == 0 {
            return Err(invalid(
                "budgets.adapt_env_steps",
                "must be > 0 for online adaptation",
            ));
        }
        if b.adapt_offline && b.adapt_gradient_steps == 0 {
            return Err(invalid(
                "budgets.adapt_gradient_steps",
                "must be > 0 for offline adaptation",
            ));
        }
        if !(1..=1024).contains(&file.actor.batch_size) {
            return Err(invalid(
                "actor.batch_size",
                format!("{} is not in 1..=1024", file.actor.batch_size),
            ));
        }
        if !(10..=10_000).contains(&file.actor.heartbeat_ms) {
            return Err(invalid(
                "actor.heartbeat_ms",
                format!("{} is not in 10..=10000", file.actor.heartbeat_ms),
            ));
        }
        file.limits.values().validate().map_err(|e| match e {
            psqd_core::wire::WireError::BadLimit { key, value } => {
                invalid(key, format!("{value} must be positive and finite"))
            }
            other => invalid("limits", other.to_string()),
        })?;
        if file.supervision.heartbeat_timeout_ms < 4 * file.actor.heartbeat_ms {
            return Err(invalid(
                "supervision.heartbeat_timeout_ms",
                "must be at least 4 × actor.heartbeat_ms",
            ));
        }
        Ok(Self {
            file,
            spec,
            reward_index,
            transport,
            listen,
            learner_listen,
            metrics_listen,
        })
    }

    /// Number of subtasks `n`.
    pub fn n(&self) -> usize {
        self.spec.n_subtasks()
    }

    /// The agent's slack of each constraint, in priority order: their `epsilon`, which every
    /// evaluation and exported policy uses. The learner's `eps` holds the adaptation slack.
    pub fn agent_eps(&self) -> Vec<f32> {
        self.file
            .subtasks
            .iter()
            .filter_map(|s| s.epsilon)
            .collect()
    }
}

/// Sets `a.b.c = value` in a TOML table; the value is parsed as TOML (numbers, booleans,
/// arrays, quoted strings) and taken as a bare string otherwise. Below an array of tables, the
/// next part picks an element by index or by its `name` (`subtasks.0.epsilon=0.5`,
/// `subtasks.obstacle.epsilon=0.5`); an array the table does not have yet starts from the
/// embedded default's, so the other subtasks keep their defaults.
fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), ConfigError> {
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| ConfigError::BadOverride(spec.to_owned()))?;
    let key = key.trim();
    if key.is_empty() || key.split('.').any(str::is_empty) {
        return Err(ConfigError::BadOverride(spec.to_owned()));
    }
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    let defaults =
        toml::Table::try_from(RunConfigFile::default()).expect("the default config serialises");
    let parts: Vec<&str> = key.split('.').collect();
    let (last, path) = parts.split_last().expect("split yields at least one part");
    let mut default_cur = Some(&defaults);
    let mut cur = table;
    let mut i = 0;
    while i < path.len() {
        let p = path[i];
        let default_here = default_cur.and_then(|t| t.get(p));
        let is_array = cur.get(p).map_or_else(
            || default_here.is_some_and(toml::Value::is_array),
            toml::Value::is_array,
        );
        if !is_array {
            if cur.get(p).is_none() && default_here.is_some_and(|d| !d.is_table()) {
                return Err(invalid(key, format!("{p} is a value, not a table")));
            }
            default_cur = default_here.and_then(toml::Value::as_table);
            cur = cur
                .entry(p)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| invalid(key, format!("{p} is not a table")))?;
            i += 1;
            continue;
        }
        let array = cur
            .entry(p)
            .or_insert_with(|| default_here.cloned().expect("checked: the default has it"))
            .as_array_mut()
            .expect("checked: an array");
        let Some(&pick) = path.get(i + 1) else {
            return Err(invalid(
                key,
                format!("name an entry of {p} by index or name, e.g. {p}.0.{last}"),
            ));
        };
        let names: Vec<String> = array
            .iter()
            .filter_map(|e| {
                e.get("name")
                    .and_then(toml::Value::as_str)
                    .map(str::to_owned)
            })
            .collect();
        let n = match pick.parse::<usize>() {
            Ok(n) if n < array.len() => n,
            Ok(n) => {
                return Err(invalid(
                    key,
                    format!("{p} has {} entries; {n} is out of range", array.len()),
                ));
            }
            Err(_) => names.iter().position(|x| x == pick).ok_or_else(|| {
                invalid(
                    key,
                    format!("{p} has no entry named {pick:?} (it has {names:?})"),
                )
            })?,
        };
        default_cur = None;
        cur = array[n]
            .as_table_mut()
            .ok_or_else(|| invalid(key, format!("{p}.{pick} is not a table")))?;
        i += 2;
    }
    cur.insert((*last).to_owned(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Beyond loopback without TLS needs `insecure = true`; a wildcard learner address needs an
    /// advertised one.
    #[test]
    fn binding_beyond_loopback_needs_insecure_and_a_wildcard_learner_an_advertised_address() {
        let err = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            RunConfig::default_with(&sets).unwrap_err().to_string()
        };
        let e = err(&["listen=\"0.0.0.0:50051\""]);
        assert!(e.contains("listen") && e.contains("insecure = true"), "{e}");
        let e = err(&["transport=\"grpc\"", "learner_listen=\"10.1.2.3:0\""]);
        assert!(e.contains("learner_listen") && e.contains("no TLS"), "{e}");
        // Over shared memory the learner binds nothing, so its address is not checked.
        RunConfig::default_with(&["learner_listen=\"10.1.2.3:0\"".into()]).unwrap();
        let e = err(&[
            "transport=\"grpc\"",
            "insecure=true",
            "learner_listen=\"0.0.0.0:0\"",
        ]);
        assert!(e.contains("learner_advertise"), "{e}");
        let ok: Vec<String> = [
            "transport=\"grpc\"",
            "insecure=true",
            "listen=\"0.0.0.0:50051\"",
            "learner_listen=\"0.0.0.0:0\"",
            "learner_advertise=\"learner.internal\"",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        RunConfig::default_with(&ok).unwrap();
        let e = err(&["learner_advertise=\"fd00::5\""]);
        assert!(
            e.contains("learner_advertise") && e.contains("brackets"),
            "{e}"
        );
    }

    /// TLS is all three files or none; with it, addresses beyond loopback need no `insecure`.
    #[test]
    fn tls_takes_all_three_files_and_lets_servers_bind_beyond_loopback() {
        let sets = |s: &[&str]| s.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let tls = [
            "tls.cert=\"c.pem\"",
            "tls.key=\"k.pem\"",
            "tls.ca=\"ca.pem\"",
        ];
        for missing in 0..3 {
            let mut partial: Vec<&str> = tls.to_vec();
            partial.remove(missing);
            let e = RunConfig::default_with(&sets(&partial))
                .unwrap_err()
                .to_string();
            assert!(e.contains("tls") && e.contains("or none"), "{e}");
        }
        let mut beyond = sets(&tls);
        beyond.extend(sets(&[
            "transport=\"grpc\"",
            "listen=\"10.1.2.3:50051\"",
            "learner_listen=\"10.1.2.3:50052\"",
        ]));
        let c = RunConfig::default_with(&beyond).unwrap();
        assert!(c.file.tls.enabled() && !c.file.insecure);
    }

    /// No local actors is a run for actors on other hosts: over gRPC only.
    #[test]
    fn no_local_actors_needs_grpc() {
        let e = RunConfig::default_with(&["actors=0".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("actors") && e.contains("grpc"), "{e}");
        let c = RunConfig::default_with(&["actors=0".into(), "transport=\"grpc\"".into()]).unwrap();
        assert_eq!(c.file.actors, 0);
        let e = RunConfig::default_with(&["actors=17".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("0..=16"), "{e}");
    }

    #[test]
    fn default_is_point_nav_with_three_prioritised_subtasks() {
        let c = RunConfig::default_with(&[]).unwrap();
        assert_eq!(c.spec.subtasks, ["obstacle", "top_reach", "side_reach"]);
        assert_eq!(c.reward_index, [0, 1, 2]);
        assert_eq!(c.file.learner.eps, [0.5, 1.5]);
        assert_eq!(c.transport, TransportKind::Shm);
        assert_eq!(c.listen, "127.0.0.1:50051".parse().unwrap());
    }

    #[test]
    fn deploy_examples_parse_and_point_nav_equals_the_default() {
        let point_nav =
            RunConfig::from_toml(include_str!("../../deploy/point-nav.toml"), &[]).unwrap();
        assert_eq!(
            point_nav,
            RunConfig::default_with(&[]).unwrap(),
            "deploy/point-nav.toml drifted from Default"
        );
        let arm = RunConfig::from_toml(include_str!("../../deploy/planar-arm.toml"), &[]).unwrap();
        assert_eq!(arm.spec.subtasks, ["avoid", "reach"]);
        assert_eq!(arm.spec.action_dim, 3);
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = RunConfig::default_with(&["budgets.pretrain_env_steps=123".into()]).unwrap();
        assert_eq!(RunConfig::from_toml(&c.to_toml(), &[]).unwrap(), c);
    }

    #[test]
    fn priority_order_can_be_permuted_and_maps_rewards() {
        let c = RunConfig::from_toml(
            r#"
            [[subtasks]]
            name = "obstacle"
            epsilon = 0.5
            [[subtasks]]
            name = "side_reach"
            "#,
            &[],
        )
        .unwrap();
        assert_eq!(c.spec.subtasks, ["obstacle", "side_reach"]);
        assert_eq!(c.reward_index, [0, 2]);
        assert_eq!(c.file.learner.eps, [0.5]);
    }

    #[test]
    fn overrides_set_dotted_keys() {
        let c = RunConfig::default_with(&[
            "budgets.pretrain_env_steps=777".into(),
            "transport=grpc".into(),
            "learner.sampler.grid.side = 12".into(),
        ])
        .unwrap();
        assert_eq!(c.file.budgets.pretrain_env_steps, 777);
        assert_eq!(c.transport, TransportKind::Grpc);
        assert_eq!(c.file.learner.sampler.grid.side, 12);
        assert!(matches!(
            RunConfig::default_with(&["nokey".into()]),
            Err(ConfigError::BadOverride(_))
        ));
    }

    /// `top_reach`'s slack excludes standing still below its line. With the hard value, a
    /// state `n` steps below `y = 7` is worth `V(n) = −c(1 − γⁿ)/(1 − γ)`; the best step is worth
    /// `V(n)` and standing still `−c + γV(n)`, so standing still gives up `c·γⁿ`. Right of the U
    /// (`x ≥ 7`, where `side_reach` is satisfied and pulls nowhere) the line is straight up, `n =
    /// ⌈7 − y⌉` steps for `y ∈ [−10, 7)`. A slack of one step (`ε = c`) admits standing still
    /// there at every height; the default's does not at any.
    #[test]
    fn the_default_top_reach_slack_excludes_standing_still_below_the_line() {
        use psqd_actors::env::point_nav::{BOUND, REACH};
        let c = RunConfig::default_with(&[]).unwrap();
        let l = &c.file.learner;
        let top = c
            .spec
            .subtasks
            .iter()
            .position(|s| s == "top_reach")
            .unwrap();
        let (scale, eps, gamma) = (l.reward_scale_of(top), l.eps[top], l.gamma);
        let mut y = -BOUND;
        while y < REACH {
            let n = (REACH - y).ceil() as i32;
            let given_up = scale * gamma.powi(n);
            assert!(
                given_up > eps,
                "at y = {y}, {n} steps below the line, standing still gives up {given_up}, within ε = {eps}"
            );
            y += 0.25;
        }
        // Above the line, a step back under it gives up a whole step, `c`.
        assert!(
            scale > eps,
            "a step back under the line (−{scale}) is within ε = {eps}"
        );
    }

    /// The default's per-subtask settings reach the learner: the hard value and ε = 0.5 for
    /// `obstacle`, reward scale 3 for the goals, and ε = 1.5 in scaled units (half a step) for
    /// `top_reach`.
    #[test]
    fn the_default_subtask_settings_reach_the_learner() {
        let c = RunConfig::default_with(&[]).unwrap();
        let l = &c.file.learner;
        assert_eq!(l.eps, [0.5, 1.5]);
        assert_eq!(l.value_estimator_of(0), ValueEstimator::Max);
        assert_eq!(l.value_estimator_of(1), ValueEstimator::Grid);
        assert_eq!(
            (0..3).map(|i| l.reward_scale_of(i)).collect::<Vec<_>>(),
            [1.0, 3.0, 3.0]
        );
        assert!(l.bound_values);
    }

    #[test]
    fn overrides_index_the_subtasks() {
        let c = RunConfig::default_with(&[
            "subtasks.0.epsilon=0.25".into(),
            "subtasks.1.value_estimator=sampled".into(),
        ])
        .unwrap();
        assert_eq!(c.spec.subtasks, ["obstacle", "top_reach", "side_reach"]);
        assert_eq!(c.file.learner.eps, [0.25, 1.5]);
        let estimators: Vec<_> = (0..3)
            .map(|i| c.file.learner.value_estimator_of(i))
            .collect();
        let default = RunConfig::default_with(&[]).unwrap();
        let obstacle = default.file.learner.value_estimator_of(0);
        assert_eq!(
            estimators,
            [
                obstacle,
                ValueEstimator::Sampled,
                default.file.learner.value_estimator
            ]
        );
        // The same on a file that lists its own subtasks.
        let text =
            "[[subtasks]]\nname = \"obstacle\"\nepsilon = 1.0\n[[subtasks]]\nname = \"side_reach\"";
        let c = RunConfig::from_toml(text, &["subtasks.0.epsilon=2".into()]).unwrap();
        assert_eq!(c.spec.subtasks, ["obstacle", "side_reach"]);
        assert_eq!(c.file.learner.eps, [2.0]);
        // By name, as well as by index.
        let c = RunConfig::default_with(&["subtasks.top_reach.epsilon=0.25".into()]).unwrap();
        assert_eq!(c.file.learner.eps, [0.5, 0.25]);
        // Out of range, an unknown name, no entry picked, not a table: each names the key.
        for bad in [
            "subtasks.3.epsilon=1",
            "subtasks.fly.epsilon=1",
            "subtasks.epsilon=1",
            "subtasks=1",
            "seed.x=1",
        ] {
            let err = RunConfig::default_with(&[bad.into()])
                .unwrap_err()
                .to_string();
            let key = bad.split('=').next().unwrap();
            assert!(err.contains(key), "{bad} → {err}");
        }
        // The resolved config carries the per-subtask estimator through its TOML.
        let c = RunConfig::default_with(&["subtasks.2.value_estimator=expected".into()]).unwrap();
        assert_eq!(RunConfig::from_toml(&c.to_toml(), &[]).unwrap(), c);
        let err = RunConfig::from_toml("[learner]\nsubtask_value_estimators = []", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("subtasks[].value_estimator"), "{err}");
    }

    /// A subtask's own reward scale reaches its trainer's config, survives the resolved TOML,
    /// leaves the other subtasks at `learner.reward_scale`, and a bad one names its key.
    #[test]
    fn a_subtask_sets_its_own_reward_scale() {
        let c = RunConfig::default_with(&["subtasks.obstacle.reward_scale=4".into()]).unwrap();
        let l = &c.file.learner;
        assert_eq!(l.for_subtask(0).reward_scale, 4.0);
        assert_eq!(l.for_subtask(1).reward_scale, 3.0, "the default's own");
        assert_eq!(RunConfig::from_toml(&c.to_toml(), &[]).unwrap(), c);
        let c = RunConfig::default_with(&["subtasks.top_reach.reward_scale=1.5".into()]).unwrap();
        assert_eq!(
            c.file.learner.for_subtask(0).reward_scale,
            c.file.learner.reward_scale
        );
        assert_eq!(c.file.learner.for_subtask(1).reward_scale, 1.5);
        let arm = RunConfig::from_toml(include_str!("../../deploy/planar-arm.toml"), &[]).unwrap();
        assert!(
            arm.file.learner.subtask_reward_scales.is_empty(),
            "no subtask sets one"
        );
        for bad in ["0", "-1", "nan"] {
            let err = RunConfig::default_with(&[format!("subtasks.1.reward_scale={bad}")])
                .unwrap_err()
                .to_string();
            assert!(err.contains("subtasks[1].reward_scale"), "{bad} → {err}");
        }
        let err = RunConfig::from_toml("[learner]\nsubtask_reward_scales = []", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("subtasks[].reward_scale"), "{err}");
    }

    /// `adapt_epsilon` is the learner's slack for that constraint; the agent keeps `epsilon`,
    /// and a bad or misplaced one names its key.
    #[test]
    fn adapt_epsilon_is_the_learners_slack_and_epsilon_the_agents() {
        let c = RunConfig::default_with(&["subtasks.obstacle.adapt_epsilon=0.75".into()]).unwrap();
        assert_eq!(c.file.learner.eps, [0.75, 1.5]);
        assert_eq!(c.agent_eps(), [0.5, 1.5]);
        // It round-trips through the file the processes read.
        let again = RunConfig::from_toml(&c.to_toml(), &[]).unwrap();
        assert_eq!(again.file.subtasks[0].adapt_epsilon, Some(0.75));
        assert_eq!(again.file.learner.eps, [0.75, 1.5]);
        // Without it the two are the same.
        let plain = RunConfig::default_with(&[]).unwrap();
        assert_eq!(plain.agent_eps(), plain.file.learner.eps);
        for (bad, key) in [
            (
                "subtasks.side_reach.adapt_epsilon=1",
                "subtasks[2].adapt_epsilon",
            ),
            (
                "subtasks.obstacle.adapt_epsilon=-1",
                "subtasks[0].adapt_epsilon",
            ),
            (
                "subtasks.obstacle.adapt_epsilon=nan",
                "subtasks[0].adapt_epsilon",
            ),
        ] {
            let err = RunConfig::default_with(&[bad.into()])
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{bad}: {err}");
        }
    }

    /// Every bad config names the offending key.
    #[test]
    fn errors_name_the_key() {
        let cases: [(&str, &str); 16] = [
            ("actorz = 3", "actorz"),
            (
                "[budgets]\nexploring_starts = 1.5",
                "budgets.exploring_starts",
            ),
            (
                "[budgets]\nexploring_starts = nan",
                "budgets.exploring_starts",
            ),
            (
                "[budgets]\npretrain_arbiter_share = 1.01",
                "budgets.pretrain_arbiter_share",
            ),
            (
                "[budgets]\npretrain_arbiter_share = -0.1",
                "budgets.pretrain_arbiter_share",
            ),
            ("[limits]\nmax_abs_reward = 0.0", "limits.max_abs_reward"),
            ("[limits]\nmax_abs_action = nan", "limits.max_abs_action"),
            ("[budgets]\npretrain_steps = 5", "pretrain_steps"),
            ("[learner]\nq_lrr = 1.0", "q_lrr"),
            ("env = \"cartpole\"", "env"),
            ("actors = 0", "actors"),
            ("transport = \"udp\"", "transport"),
            ("listen = \"localhost\"", "listen"),
            ("[learner]\ngamma = 1.5", "gamma"),
            (
                "[[subtasks]]\nname = \"obstacle\"\nepsilon = 1.0\n[[subtasks]]\nname = \"fly\"",
                "subtasks[1].name",
            ),
            (
                "[[subtasks]]\nname = \"obstacle\"\n[[subtasks]]\nname = \"top_reach\"",
                "subtasks[0].epsilon",
            ),
        ];
        for (text, key) in cases {
            let err = RunConfig::from_toml(text, &[]).unwrap_err().to_string();
            assert!(err.contains(key), "{text:?} → {err}");
        }
        let err = RunConfig::from_toml("[learner]\neps = [1.0]", &[])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("learner.eps") && err.contains("subtasks[].epsilon"),
            "{err}"
        );
    }

    #[test]
    fn the_four_priority_config_adds_left_reach_under_side_reach() {
        let c = RunConfig::from_toml(include_str!("../../deploy/point-nav-4.toml"), &[]).unwrap();
        assert_eq!(
            c.spec.subtasks,
            ["obstacle", "top_reach", "side_reach", "left_reach"]
        );
        assert_eq!(c.reward_index, [0, 1, 2, 3]);
        assert_eq!(c.file.learner.eps, [0.5, 3.0, 1.0]);
        let default = RunConfig::default_with(&[]).unwrap();
        assert_eq!(c.file.budgets, default.file.budgets);
        assert_eq!(c.file.learner.sampler, default.file.learner.sampler);
    }

    #[test]
    fn one_subtask_is_a_plain_soft_q_learning_run_and_none_is_an_error() {
        let c = RunConfig::from_toml("[[subtasks]]\nname = \"summed\"", &[]).unwrap();
        assert_eq!((c.n(), c.reward_index.clone()), (1, vec![4]));
        assert!(c.file.learner.eps.is_empty());
        let err = RunConfig::from_toml("subtasks = []", &[])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("subtasks") && err.contains("at least 1"),
            "{err}"
        );
    }

    /// The dotted keys of a TOML document; an array of tables contributes `name[].key`.
    fn keys(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
        let join = |k: &str| {
            if prefix.is_empty() {
                k.to_owned()
            } else {
                format!("{prefix}.{k}")
            }
        };
        match v {
            toml::Value::Table(t) => t.iter().for_each(|(k, x)| keys(&join(k), x, out)),
            toml::Value::Array(a) if !a.is_empty() && a.iter().all(toml::Value::is_table) => {
                a.iter().for_each(|x| keys(&format!("{prefix}[]"), x, out))
            }
            _ => out.push(prefix.to_owned()),
        }
    }

    #[test]
    fn the_configuration_reference_lists_exactly_the_keys_of_the_default() {
        let doc = include_str!("../../docs/configuration.md");
        let default: toml::Value = toml::from_str(include_str!("../../deploy/point-nav.toml"))
            .expect("the embedded default parses");
        let mut want = Vec::new();
        keys("", &default, &mut want);
        // Optional keys the default leaves unset are listed too: the default with every one set.
        let mut full = RunConfigFile::default();
        for s in &mut full.subtasks {
            s.epsilon.get_or_insert(1.0);
            s.adapt_epsilon = Some(1.0);
            s.value_estimator = Some(ValueEstimator::Grid);
            s.reward_scale = Some(1.0);
        }
        let mut full = toml::Table::try_from(&full).expect("a config serialises");
        if let Some(learner) = full.get_mut("learner").and_then(toml::Value::as_table_mut) {
            learner.remove("eps"); // derived from subtasks[].epsilon, as in `to_toml`
        }
        keys("", &toml::Value::Table(full), &mut want);
        want.sort();
        want.dedup();
        // The first column of every reference table: "| `key` | default | meaning |".
        let mut listed: Vec<String> = doc
            .lines()
            .filter_map(|l| l.strip_prefix("| `"))
            .filter_map(|l| l.split_once('`').map(|(k, _)| k.to_owned()))
            .collect();
        listed.sort();
        assert_eq!(
            listed, want,
            "docs/configuration.md must list every key of deploy/point-nav.toml and every optional key, and no other"
        );
    }
}
