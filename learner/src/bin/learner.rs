//! The `learner` process: `run` joins a coordinator's run (spawned by `coordinator up`, or
//! started by hand with `--coordinator HOST:PORT`); the other commands print and check a
//! `[learner]` config and train from a replay snapshot (pre-training or offline adaptation)
//! into a weights file, without a run.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use psqd_core::{EnvSpec, Rng};
use psqd_learner::{Learner, LearnerConfig, ReplayBuffer};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "learner",
    about = "psqd learner: soft Q-learning and PSQD adaptation"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Join a run: register with the coordinator, ingest transitions, train, publish weights,
    /// checkpoint when asked, until told to stop.
    Run {
        /// The coordinator's gRPC address.
        #[arg(long, default_value = psqd_run::config::DEFAULT_LISTEN)]
        coordinator: String,
        /// The run to join (default: the coordinator's current run).
        #[arg(long)]
        run_id: Option<String>,
        /// Not taken: a token on the command line is visible to every user of the host.
        #[arg(long, hide = true)]
        token: Option<String>,
        /// Not taken, as --token.
        #[arg(long, hide = true)]
        actor_token: Option<String>,
        /// The file of the learner's token for the coordinator (the run's control token,
        /// `RUN_DIR/control.token`). Tokens are read from files only.
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        /// The file of the token the gRPC data service takes transitions with (the actors',
        /// `RUN_DIR/token`; default: the --token-file token).
        #[arg(long, value_name = "FILE")]
        actor_token_file: Option<PathBuf>,
        /// Where checkpoints are written.
        #[arg(long, default_value = "psqd-checkpoints")]
        checkpoint_dir: PathBuf,
        /// Where the gRPC data service listens (transport = grpc; default: the run's learner_listen).
        #[arg(long)]
        listen: Option<std::net::SocketAddr>,
        /// Seconds without an answer from the coordinator before giving up.
        #[arg(long, default_value_t = 15)]
        coordinator_timeout_s: u64,
        /// The run's CA (PEM) when its servers serve TLS: the coordinator is verified with it.
        #[arg(long, env = "PSQD_TLS_CA", value_name = "FILE")]
        ca: Option<PathBuf>,
        /// Without --ca, reach a coordinator beyond loopback in clear text anyway: the token
        /// crosses the network unencrypted. Refused otherwise.
        #[arg(long)]
        insecure: bool,
    },
    /// Print the default learner config as TOML (`--preset planar-arm` for the arm).
    DefaultConfig {
        #[arg(long, default_value = "point-nav")]
        preset: String,
    },
    /// Parse and validate a learner config file.
    CheckConfig {
        #[arg(long)]
        config: PathBuf,
    },
    /// Train from a replay snapshot and write a weights snapshot.
    TrainOffline {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        replay: PathBuf,
        /// Subtask names in priority order (as many as the replay's reward columns).
        #[arg(long, value_delimiter = ',')]
        subtasks: Vec<String>,
        /// Gradient steps per trained subtask.
        #[arg(long, default_value_t = 1000)]
        steps: u64,
        /// Start from these weights (required for adaptation).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Adapt this level (2..=n) offline, after filtering the data; omit to pre-train all.
        #[arg(long)]
        level: Option<usize>,
        #[arg(long)]
        out: PathBuf,
    },
}

fn load_config(path: Option<&PathBuf>) -> Result<LearnerConfig> {
    match path {
        None => Ok(LearnerConfig::default()),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            LearnerConfig::from_toml(&text).with_context(|| format!("in {}", p.display()))
        }
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    psqd_core::nn::Kernels::from_env().map_err(anyhow::Error::msg)?;
    match cli.cmd {
        Cmd::Run {
            coordinator,
            run_id,
            token,
            actor_token,
            token_file,
            actor_token_file,
            checkpoint_dir,
            listen,
            coordinator_timeout_s,
            ca,
            insecure,
        } => {
            psqd_core::secret::refuse_token_outside_files(
                token.is_some() || actor_token.is_some(),
                &["PSQD_TOKEN", "PSQD_ACTOR_TOKEN"],
            )?;
            let token = psqd_core::secret::token_from(token_file.as_deref())?;
            let actor_token = psqd_core::secret::token_from(actor_token_file.as_deref())?;
            psqd_learner::process::run_learner(psqd_learner::process::LearnerArgs {
                coordinator,
                run_id,
                token,
                actor_token,
                checkpoint_dir,
                listen,
                coordinator_timeout: std::time::Duration::from_secs(coordinator_timeout_s),
                ca,
                insecure,
            })?;
        }
        Cmd::DefaultConfig { preset } => {
            let cfg = match preset.as_str() {
                "point-nav" => LearnerConfig::default(),
                "planar-arm" => LearnerConfig::planar_arm(),
                other => bail!("unknown preset {other:?} (point-nav, planar-arm)"),
            };
            print!(
                "{}",
                toml::to_string(&cfg).context("serialising the config")?
            );
        }
        Cmd::CheckConfig { config } => {
            load_config(Some(&config))?;
            println!("{}: ok", config.display());
        }
        Cmd::TrainOffline {
            config,
            replay,
            subtasks,
            steps,
            weights,
            level,
            out,
        } => {
            let cfg = load_config(config.as_ref())?;
            let buffer = ReplayBuffer::load(&replay)
                .with_context(|| format!("loading replay {}", replay.display()))?;
            let (obs_dim, action_dim, n_sub) = buffer.dims();
            if subtasks.len() != n_sub {
                bail!(
                    "--subtasks names {} subtasks but the replay has {n_sub} reward columns",
                    subtasks.len()
                );
            }
            let spec = EnvSpec {
                name: "replay".into(),
                obs_dim,
                action_dim,
                subtasks,
                horizon: 0,
            };
            let mut learner = Learner::new(cfg.clone(), spec).context("building the learner")?;
            if let Some(w) = &weights {
                let bytes = std::fs::read(w).with_context(|| format!("reading {}", w.display()))?;
                let snap = psqd_core::weights::WeightsSnapshot::decode(&bytes)
                    .with_context(|| format!("decoding {}", w.display()))?;
                learner.load_snapshot(&snap)?;
            }
            let data = match level {
                Some(k) => {
                    if weights.is_none() {
                        bail!("--level needs --weights with the pre-trained nets");
                    }
                    learner.begin_adaptation(k)?;
                    let kept = learner.filter_to_constraints(
                        &buffer,
                        k,
                        &mut Rng::derive(cfg.seed, 99),
                    )?;
                    tracing::info!(kept = kept.len(), of = buffer.len(), "offline filtering");
                    kept
                }
                None => buffer,
            };
            let chunk = 1000.min(steps.max(1));
            let mut done = 0;
            while done < steps {
                let n = chunk.min(steps - done);
                for r in learner.train(&data, n) {
                    let r = r?;
                    tracing::info!(
                        subtask = r.subtask,
                        steps = r.total_steps,
                        q_loss = r.mean_q_loss,
                        "trained"
                    );
                }
                done += n;
            }
            let snap = learner.snapshot(
                learner
                    .trainers()
                    .iter()
                    .map(|t| t.steps())
                    .max()
                    .unwrap_or(0),
            );
            std::fs::write(&out, snap.encode())
                .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} (version {})", out.display(), snap.version);
        }
    }
    Ok(())
}
