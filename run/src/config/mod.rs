//! The run configuration: one TOML file, every default written once (in the `Default` impls),
//! unknown keys rejected (`deny_unknown_fields` on every section), every value validated with
//! a message naming its key. The coordinator, the learner and the actors all read this one
//! type: the coordinator validates the file and hands the resolved TOML to its children, which
//! parse it with [`RunConfig::from_toml`] again.
//!
//! `deploy/point-nav.toml` is the commented reference of every key; it equals the embedded
//! default (a test keeps the two in step). `--set key=value` overrides any key by its dotted
//! path before validation. Each section lives in its own file and checks itself.

pub mod baselines;
pub mod budgets;
pub mod env_server;
pub mod eval;
pub mod learner;
pub mod limits;
pub mod network;
mod overrides;
pub mod processes;
pub mod subtasks;

pub use baselines::BaselinesConfig;
pub use budgets::BudgetConfig;
pub use env_server::{EnvProtocol, EnvServerConfig, ServedSpec};
pub use eval::EvalConfig;
pub use learner::{LearnerConfig, SamplerConfig, SamplerKind, SubtaskSettings, ValueEstimator};
pub use limits::{DEFAULT_INGEST_BYTES, DEFAULT_MAX_ACTORS, LimitsConfig, MIN_INGEST_BYTES};
pub use network::{DEFAULT_LISTEN, TlsConfig, TransportKind, advertised};
pub use processes::{ActorConfig, SupervisionConfig};
pub use subtasks::{RewardRef, SubtaskConfig};

use crate::Phase;
use crate::envs::{ENV_NAMES, env_spec};
use crate::task::Task;
use overrides::apply_override;
use psqd_core::EnvSpec;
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

pub(crate) fn invalid(key: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        message: message.into(),
    }
}

/// The file as written: every key optional, defaults from `Default`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfigFile {
    /// `point-nav` or `planar-arm`; with `[env_server]`, the name the run gives its served
    /// environment.
    pub env: String,
    /// An environment served by another process; empty: `env` is a built-in one.
    #[serde(skip_serializing_if = "is_builtin")]
    pub env_server: EnvServerConfig,
    /// Seed of the whole run (actors, learner, evaluation derive theirs from it).
    pub seed: u64,
    /// Make the run a function of its config and its seed: actors and learner follow a fixed
    /// schedule of rounds (`psqd_run::schedule`) instead of running free, so the same config,
    /// seed and actor count give byte-identical evaluations and checkpoints on one machine.
    pub deterministic: bool,
    /// Actor processes on this host.
    pub actors: usize,
    /// `shm` (iceoryx2, one host) or `grpc`.
    pub transport: TransportKind,
    /// Where the coordinator's gRPC API listens.
    pub listen: SocketAddr,
    /// Where the learner's gRPC data service listens (transport = grpc); port 0 = any free one.
    pub learner_listen: SocketAddr,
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
    pub metrics_listen: SocketAddr,
    /// Subtasks in priority order.
    pub subtasks: Vec<SubtaskConfig>,
    pub budgets: BudgetConfig,
    pub eval: EvalConfig,
    pub actor: ActorConfig,
    pub supervision: SupervisionConfig,
    pub limits: LimitsConfig,
    /// Learner hyper-parameters; its `eps` comes from `subtasks[].epsilon`.
    pub learner: LearnerConfig,
    /// The baselines the run is compared with (`coordinator baselines`).
    #[serde(skip_serializing_if = "BaselinesConfig::is_default")]
    pub baselines: BaselinesConfig,
}

fn is_builtin(server: &EnvServerConfig) -> bool {
    !server.is_served() && server == &EnvServerConfig::default()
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
            env_server: EnvServerConfig::default(),
            seed: 0,
            deterministic: false,
            actors: 2,
            transport: TransportKind::Shm,
            listen: DEFAULT_LISTEN.parse().expect("a literal address"),
            learner_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            learner_advertise: String::new(),
            insecure: false,
            tls: TlsConfig::default(),
            actor_token_file: String::new(),
            metrics_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            subtasks: vec![
                // The top constraint backs up the hard value with a slack below the learned
                // net's error at the U's corners; the goals learn at a lower temperature, so
                // that the entropy of a small allowed set does not outweigh their rewards;
                // `top_reach`'s slack is half a step's reward, since a whole step admits
                // standing still (docs/algorithm.md, docs/notes "The top priority from every
                // start").
                SubtaskConfig {
                    name: "obstacle".into(),
                    epsilon: Some(0.5),
                    adapt_epsilon: None,
                    value_estimator: Some(ValueEstimator::Max),
                    reward_scale: None,
                    ..Default::default()
                },
                SubtaskConfig {
                    name: "top_reach".into(),
                    epsilon: Some(1.5),
                    adapt_epsilon: None,
                    value_estimator: None,
                    reward_scale: Some(3.0),
                    ..Default::default()
                },
                SubtaskConfig {
                    name: "side_reach".into(),
                    epsilon: None,
                    adapt_epsilon: None,
                    value_estimator: None,
                    reward_scale: Some(3.0),
                    ..Default::default()
                },
            ],
            budgets: BudgetConfig::default(),
            eval: EvalConfig::default(),
            actor: ActorConfig::default(),
            supervision: SupervisionConfig::default(),
            limits: LimitsConfig::default(),
            learner,
            baselines: BaselinesConfig::default(),
        }
    }
}

/// A validated configuration, with what follows from it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    pub file: RunConfigFile,
    /// The run's spec: the environment's dims with the subtasks in the run's priority order.
    pub spec: EnvSpec,
    /// The subtasks' reward components, violations and goals.
    pub task: Task,
}

impl RunConfig {
    /// Parses TOML text, applies `--set` overrides, validates.
    pub fn from_toml(text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        Self::validate(Self::parse(text, overrides)?)
    }

    /// The file as written, with the overrides applied, before validation: `coordinator up`
    /// fills in a served environment's spec (`env_server.spec`) from its server between this
    /// and [`Self::validate`].
    pub fn parse(text: &str, overrides: &[String]) -> Result<RunConfigFile, ConfigError> {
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
        Self::parse_file(value)
    }

    fn parse_file(value: toml::Table) -> Result<RunConfigFile, ConfigError> {
        toml::Value::Table(value)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse(e.to_string()))
    }

    /// The resolved configuration of the run in `run_dir` (its `config.toml`).
    pub fn load(run_dir: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        let path = crate::RunDir::new(run_dir).config();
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

    /// Checks every value and derives the run's spec; each section checks its own keys.
    pub fn validate(file: RunConfigFile) -> Result<Self, ConfigError> {
        let (env, signals) = if file.env_server.is_served() {
            file.env_server.validate(file.insecure)?;
            let served = file.env_server.spec.as_ref().expect("validated");
            if file.env.is_empty() || ENV_NAMES.contains(&file.env.as_str()) {
                return Err(invalid(
                    "env",
                    format!(
                        "{:?} names a built-in environment (or none); a served one needs a name \
                         of its own, e.g. {:?}",
                        file.env,
                        served.name.to_lowercase()
                    ),
                ));
            }
            let spec = EnvSpec {
                name: file.env.clone(),
                obs_dim: served.obs_dim,
                action_dim: served.action_dim,
                subtasks: served.rewards.clone(),
                horizon: served.horizon,
            };
            (spec, served.signals.clone())
        } else {
            (
                env_spec(&file.env).map_err(|e| invalid("env", e.to_string()))?,
                Vec::new(),
            )
        };
        Self::validate_for_env(file, env, &signals)
    }

    /// [`validate`](Self::validate) against the environment `env` (its dimensions and reward
    /// components) with the signals `signals`, instead of the one `file` names.
    pub(crate) fn validate_for_env(
        mut file: RunConfigFile,
        env: EnvSpec,
        signals: &[String],
    ) -> Result<Self, ConfigError> {
        let task = subtasks::validate(&file.subtasks, &env, signals)?;
        let settings: Vec<SubtaskSettings> =
            file.subtasks.iter().map(SubtaskConfig::settings).collect();
        file.learner.set_subtasks(&settings);
        let spec = EnvSpec {
            subtasks: file.subtasks.iter().map(|s| s.name.clone()).collect(),
            ..env
        };
        limits::validate_dims(&spec)?;
        file.learner.validate_for(&spec).map_err(|e| {
            let key = match e {
                learner::ConfigError::GridDims { .. } => "learner.sampler.kind",
                _ => "learner",
            };
            invalid(key, e.to_string())
        })?;
        network::validate(&file)?;
        file.limits.validate()?;
        limits::validate_actors(file.actors, file.transport, file.limits.max_actors)?;
        if file.deterministic && file.actors == 0 {
            return Err(invalid(
                "deterministic",
                "a deterministic run follows a schedule of its own actors: it needs actors ≥ 1",
            ));
        }
        file.budgets.validate()?;
        file.actor.validate()?;
        file.supervision.validate(&file.actor)?;
        file.baselines.validate(file.subtasks.len())?;
        Ok(Self { file, spec, task })
    }

    /// Evaluation's fixed starts: a built-in environment's, or those its server declared.
    pub fn fixed_starts(&self) -> Vec<Vec<f32>> {
        match &self.file.env_server.spec {
            Some(served) if self.file.env_server.is_served() => served.fixed_starts.clone(),
            _ => crate::envs::fixed_starts(&self.file.env).unwrap_or_default(),
        }
    }

    /// The environment's reward components, in its vector's order: a built-in environment's, or
    /// those its server declared. The run's subtasks learn from some of them.
    pub fn env_rewards(&self) -> Vec<String> {
        match &self.file.env_server.spec {
            Some(served) if self.file.env_server.is_served() => served.rewards.clone(),
            _ => crate::envs::env_spec(&self.file.env)
                .map(|s| s.subtasks)
                .unwrap_or_default(),
        }
    }

    /// Environment instances each actor steps at once: the server's `num_envs` for a served
    /// environment, one for a built-in one.
    pub fn envs_per_actor(&self) -> u32 {
        if self.file.env_server.is_served() {
            self.file.env_server.num_envs
        } else {
            1
        }
    }

    /// The fixed schedule its actors and learner follow, when the run is deterministic.
    pub fn schedule(&self) -> Option<crate::schedule::Schedule> {
        self.file.deterministic.then(|| {
            crate::schedule::Schedule::new(
                self.file.actors as u32,
                self.envs_per_actor(),
                self.file.actor.batch_size,
            )
        })
    }

    /// Transitions a training phase takes in (0: none, offline or not training). The learner
    /// is told it with the phase; a deterministic run's actors compute their shares from it.
    pub fn env_step_budget(&self, phase: Phase) -> u64 {
        let b = &self.file.budgets;
        match phase {
            Phase::Pretrain => b.pretrain_env_steps,
            Phase::Adapt(_) if !b.adapt_offline => b.adapt_env_steps,
            _ => 0,
        }
    }

    /// Gradient steps a training phase spends when it trains without taking anything in
    /// (offline adaptation); 0 for the others, which spend what their transitions buy.
    pub fn update_budget(&self, phase: Phase) -> u64 {
        let b = &self.file.budgets;
        match phase {
            Phase::Adapt(_) if b.adapt_offline => b.adapt_gradient_steps,
            _ => 0,
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::Reward;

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
        // The metrics endpoint follows the same rule.
        let e = err(&["metrics_listen=\"0.0.0.0:9464\""]);
        assert!(e.contains("metrics_listen") && e.contains("no TLS"), "{e}");
        RunConfig::default_with(&[
            "metrics_listen=\"0.0.0.0:9464\"".into(),
            "insecure=true".into(),
        ])
        .unwrap();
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
        assert_eq!(c.task.rewards, [0, 1, 2].map(Reward::component));
        assert_eq!(c.file.learner.eps, [0.5, 1.5]);
        assert_eq!(c.file.transport, TransportKind::Shm);
        assert_eq!(c.file.listen, "127.0.0.1:50051".parse().unwrap());
    }

    #[test]
    fn deploy_examples_parse_and_point_nav_equals_the_default() {
        let point_nav =
            RunConfig::from_toml(include_str!("../../../deploy/point-nav.toml"), &[]).unwrap();
        assert_eq!(
            point_nav,
            RunConfig::default_with(&[]).unwrap(),
            "deploy/point-nav.toml drifted from Default"
        );
        let arm =
            RunConfig::from_toml(include_str!("../../../deploy/planar-arm.toml"), &[]).unwrap();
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
        assert_eq!(c.task.rewards, [0, 2].map(Reward::component));
        assert_eq!(c.file.learner.eps, [0.5]);
    }

    /// A subtask may learn from a weighted sum of components; it round-trips through the
    /// resolved config, and a bad one is refused naming the key.
    #[test]
    fn a_subtask_learns_from_a_weighted_sum_of_components() {
        let text = r#"
            [[subtasks]]
            name = "weighted"
            reward = { obstacle = 4.0, top_reach = 1.0, side_reach = 0.5 }
            [baselines]
            weights = [2.0]
            "#;
        let c = RunConfig::from_toml(text, &[]).unwrap();
        // The map is by name, so its terms come in the names' order.
        assert_eq!(
            c.task.rewards,
            [Reward::weighted(vec![(0, 4.0), (2, 0.5), (1, 1.0)]).unwrap()]
        );
        assert_eq!(c.file.baselines.weights, [2.0]);
        assert_eq!(RunConfig::from_toml(&c.to_toml(), &[]).unwrap(), c);
        let err = |reward: &str| {
            let t = format!("[[subtasks]]\nname = \"w\"\nreward = {reward}");
            RunConfig::from_toml(&t, &[]).unwrap_err().to_string()
        };
        let e = err("{ obstacle = 1.0, walls = 2.0 }");
        assert!(
            e.contains("subtasks[0].reward.walls") && e.contains("\"walls\""),
            "{e}"
        );
        let e = err("{ obstacle = 0.0 }");
        assert!(e.contains("subtasks[0].reward") && e.contains("≠ 0"), "{e}");
        let e = err("{}");
        assert!(e.contains("at least one"), "{e}");
        // The default serialises without a [baselines] table; weights of the wrong length
        // are refused.
        assert!(
            !RunConfig::default_with(&[])
                .unwrap()
                .to_toml()
                .contains("baselines")
        );
        let e = RunConfig::default_with(&["baselines.weights=[1.0, 2.0]".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("baselines.weights") && e.contains("2 weights for 3 subtasks"),
            "{e}"
        );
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
        assert_eq!(c.file.transport, TransportKind::Grpc);
        assert_eq!(c.file.learner.sampler.grid.side, 12);
        assert!(matches!(
            RunConfig::default_with(&["nokey".into()]),
            Err(ConfigError::BadOverride(_))
        ));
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
        let arm =
            RunConfig::from_toml(include_str!("../../../deploy/planar-arm.toml"), &[]).unwrap();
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

    /// The environment's action dimension picks what runs: the grid in 1-d and 2-d, refused
    /// from 3-d on with the key and the sampler to use instead; ASVGD in any dimension the
    /// transition record holds, and past that (or past its observations or subtasks) the run is
    /// refused with the limit named.
    #[test]
    fn the_action_dimension_decides_the_sampler_and_the_wire_bounds_the_dimensions() {
        let env = |obs_dim, action_dim| EnvSpec {
            name: "synthetic".into(),
            obs_dim,
            action_dim,
            subtasks: vec!["obstacle".into(), "top_reach".into(), "side_reach".into()],
            horizon: 100,
        };
        let grid = RunConfigFile::default();
        let mut asvgd = RunConfigFile::default();
        asvgd.learner.sampler.kind = SamplerKind::Asvgd;
        let check = |file: &RunConfigFile, obs_dim, action_dim| {
            RunConfig::validate_for_env(file.clone(), env(obs_dim, action_dim), &[])
                .map(|c| c.spec.action_dim)
                .map_err(|e| e.to_string())
        };
        assert_eq!(check(&grid, 2, 1), Ok(1));
        assert_eq!(check(&grid, 2, 2), Ok(2));
        assert_eq!(
            check(&grid, 2, 3).unwrap_err(),
            "config key learner.sampler.kind: \"grid\" with 3-d actions: the grid runs with 1-d \
             and 2-d actions only (side or side × side candidates per state; side^3 = 1000 here); \
             use \"asvgd\", which runs in any action dimension"
        );
        for d in 1..=4 {
            assert_eq!(check(&asvgd, 6, d), Ok(d));
        }
        assert_eq!(
            check(&asvgd, 2, 5).unwrap_err(),
            "config key env: synthetic's actions have 5 dimensions, but a transition record \
             holds 1 to 4 (psqd_core::wire::MAX_ACTION_DIM, the shared-memory record's fixed \
             size; gRPC checks the same bound)"
        );
        // The wire's bound comes first: a 5-d grid run hears of the record, not of the grid.
        assert!(check(&grid, 2, 5).unwrap_err().contains("MAX_ACTION_DIM"));
        let e = check(&asvgd, 9, 2).unwrap_err();
        assert!(
            e.starts_with("config key env: synthetic's observations have 9 values")
                && e.contains("1 to 8 (psqd_core::wire::MAX_OBS_DIM"),
            "{e}"
        );
        assert!(check(&asvgd, 2, 0).unwrap_err().contains("0 dimensions"));
        // The built-in runs: point-nav's 2-d actions on the grid, the arm's 3-d ones on ASVGD.
        let arm =
            RunConfig::from_toml(include_str!("../../../deploy/planar-arm.toml"), &[]).unwrap();
        assert_eq!(
            (arm.spec.action_dim, arm.file.learner.sampler.kind),
            (3, SamplerKind::Asvgd)
        );
        let e = RunConfig::from_toml(
            include_str!("../../../deploy/planar-arm.toml"),
            &["learner.sampler.kind=\"grid\"".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("config key learner.sampler.kind:"), "{e}");
        let nav = RunConfig::default_with(&[]).unwrap();
        assert_eq!(
            (nav.spec.action_dim, nav.file.learner.sampler.kind),
            (2, SamplerKind::Grid)
        );
        // Point-nav has five subtasks, one more than a record holds.
        let all_five = [
            "obstacle",
            "top_reach",
            "side_reach",
            "left_reach",
            "summed",
        ]
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let eps = if i < 4 { "epsilon = 1.0\n" } else { "" };
            format!("[[subtasks]]\nname = \"{name}\"\n{eps}")
        })
        .collect::<String>();
        let e = RunConfig::from_toml(&all_five, &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("config key subtasks: 5 subtasks, but a transition record holds 1 to 4")
                && e.contains("MAX_SUBTASKS"),
            "{e}"
        );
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
        // The same through `--set`, where no file text shows the key.
        for (set, key) in [
            ("transport=udp", "transport"),
            ("listen=localhost", "listen"),
            ("metrics_listen=\"127.0.0.1\"", "metrics_listen"),
        ] {
            let err = RunConfig::default_with(&[set.into()])
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{set} → {err}");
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
        let c =
            RunConfig::from_toml(include_str!("../../../deploy/point-nav-4.toml"), &[]).unwrap();
        assert_eq!(
            c.spec.subtasks,
            ["obstacle", "top_reach", "side_reach", "left_reach"]
        );
        assert_eq!(c.task.rewards, [0, 1, 2, 3].map(Reward::component));
        assert_eq!(c.file.learner.eps, [0.5, 3.0, 1.0]);
        let default = RunConfig::default_with(&[]).unwrap();
        assert_eq!(c.file.budgets, default.file.budgets);
        assert_eq!(c.file.learner.sampler, default.file.learner.sampler);
    }

    #[test]
    fn one_subtask_is_a_plain_soft_q_learning_run_and_none_is_an_error() {
        let c = RunConfig::from_toml("[[subtasks]]\nname = \"summed\"", &[]).unwrap();
        assert_eq!(
            (c.n(), c.task.rewards.clone()),
            (1, vec![Reward::component(4)])
        );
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

    /// The shipped configs of built-in tasks are valid, and each names its subtasks in the
    /// order it says.
    #[test]
    fn the_shipped_configs_of_built_in_tasks_validate() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for (file, order) in [
            (
                "deploy/point-nav-4.toml",
                "obstacle top_reach side_reach left_reach",
            ),
            (
                "examples/point-nav-incompatible.toml",
                "obstacle side_reach left_reach top_reach",
            ),
            (
                "examples/point-nav-side-first.toml",
                "obstacle side_reach top_reach",
            ),
            (
                "examples/point-nav-goal-first.toml",
                "top_reach obstacle side_reach",
            ),
        ] {
            let text = std::fs::read_to_string(root.join(file)).unwrap();
            let cfg = RunConfig::from_toml(&text, &[]).unwrap_or_else(|e| panic!("{file}: {e}"));
            assert_eq!(cfg.spec.subtasks.join(" "), order, "{file}");
        }
    }

    #[test]
    fn the_configuration_reference_lists_exactly_the_keys_of_the_default() {
        let doc = include_str!("../../../docs/configuration.md");
        let default: toml::Value = toml::from_str(include_str!("../../../deploy/point-nav.toml"))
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
            s.reward = Some(RewardRef::Name(s.name.clone()));
        }
        full.baselines.weights = vec![1.0; full.subtasks.len()];
        // Conditions are inline tables, documented as one key each.
        want.extend([
            "subtasks[].violation".to_owned(),
            "subtasks[].goal".to_owned(),
        ]);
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
