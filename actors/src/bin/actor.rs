//! The `actor` binary: inspect and drive psqd environments (and, in a run, act for the learner).

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use psqd_actors::env::{Env, make_env, make_task_env};
use psqd_actors::rollout::{Start, rollout, rollout_policy};
use psqd_actors::run::{ActorArgs, run_actor};
use psqd_actors::trained;
use psqd_core::acting::episode_rng;
use psqd_run::envs::env_spec;
use serde::Serialize;
use std::io::{self, BufReader};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "actor", version, about = "psqd actor: steps an environment")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print an environment's dimensions, subtasks (priority order) and horizon as JSON.
    EnvInfo {
        /// point-nav or planar-arm.
        #[arg(long)]
        env: String,
    },
    /// Run one episode and print each step as JSON: with actions read as JSON arrays, one per
    /// line (--actions), or with a trained arbiter choosing them (--policy).
    Rollout {
        /// point-nav or planar-arm (default with --policy: the policy's environment).
        #[arg(long, required_unless_present_any = ["policy", "config"])]
        env: Option<String>,
        /// Step the environment of this run config instead, built-in or served (a served one
        /// gets a server of its own), e.g. a run's RUN_DIR/config.toml. With --policy given
        /// as a run directory, its config is used.
        #[arg(long, value_name = "FILE", conflicts_with = "env")]
        config: Option<std::path::PathBuf>,
        /// Seed of the start distribution (ignored with --start).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Initial state, comma-separated: the point position or the joint angles.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        start: Option<Vec<f32>>,
        /// File of actions, or - for standard input.
        #[arg(long, required_unless_present = "policy", conflicts_with = "policy")]
        actions: Option<String>,
        /// Act with a trained arbiter: a run directory (its evaluated agents, RUN_DIR/policy/)
        /// or a file written by `coordinator export`. The episode ends as in evaluation.
        #[arg(long, value_name = "PATH")]
        policy: Option<std::path::PathBuf>,
        /// With --policy: the arbiter over the first K subtasks (default: all of the policy's).
        #[arg(long, value_name = "K", requires = "policy")]
        level: Option<usize>,
        /// With --policy: act as evaluation episode E did (its acting random stream); with the
        /// episode's start and the run's eval seed this replays it step for step.
        #[arg(long, value_name = "E", default_value_t = 0, requires = "policy")]
        episode: usize,
        /// With --policy: the evaluation seed the acting stream derives from (default: the
        /// run's eval.seed, kept in the policy).
        #[arg(long, value_name = "S", requires = "policy")]
        eval_seed: Option<u64>,
    },
    /// Join a run: register with the coordinator, then act and stream transitions until told to stop.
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
        /// The file of the run's actor token (`RUN_DIR/token`, or a mounted secret; not readable
        /// by every user). Tokens are read from files only, never from the command line or the
        /// environment.
        #[arg(long, value_name = "FILE")]
        token_file: Option<std::path::PathBuf>,
        /// The file of this process's spawn ticket: the coordinator writes one for each actor
        /// it starts, and the slot it starts it for takes no other process.
        #[arg(long, value_name = "FILE")]
        ticket_file: Option<std::path::PathBuf>,
        /// The run's CA (PEM), when its servers serve TLS: the coordinator and the learner are
        /// verified with it.
        #[arg(long, env = "PSQD_TLS_CA", value_name = "FILE")]
        ca: Option<std::path::PathBuf>,
        /// Without --ca, reach a coordinator or learner beyond loopback in clear text anyway:
        /// the token crosses the network unencrypted. Refused otherwise.
        #[arg(long)]
        insecure: bool,
        /// Rejoin under this actor id.
        #[arg(long)]
        actor_id: Option<u32>,
        /// Reach the learner here instead of at the address the coordinator names (e.g. an
        /// actor outside the cluster, through a name or port of its own); the server's
        /// certificate must name this host.
        #[arg(long, value_name = "HOST:PORT")]
        learner: Option<String>,
        /// Seconds without an answer from the coordinator before giving up (meanwhile the
        /// actor keeps retrying; so does its stream to the learner).
        #[arg(long, default_value_t = 15)]
        coordinator_timeout_s: u64,
    },
}

#[derive(Serialize)]
struct EnvInfo<'a> {
    obs_dim: usize,
    action_dim: usize,
    subtasks: &'a [String],
    horizon: u32,
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    psqd_core::nn::Kernels::from_env().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::EnvInfo { env } => {
            let spec = env_spec(&env)?;
            let info = EnvInfo {
                obs_dim: spec.obs_dim,
                action_dim: spec.action_dim,
                subtasks: &spec.subtasks,
                horizon: spec.horizon,
            };
            println!("{}", serde_json::to_string(&info)?);
        }
        Command::Rollout {
            env,
            config,
            seed,
            start,
            actions,
            policy,
            level,
            episode,
            eval_seed,
        } => {
            let start = start.map_or(Start::Seed(seed), Start::State);
            let stdout = io::stdout().lock();
            if let Some(path) = policy {
                let trained = trained::load(&path, level)?;
                if let Some(e) = env.as_deref().filter(|e| *e != trained.env) {
                    bail!("--env {e}: the policy acts in {}", trained.env);
                }
                let run_config = config
                    .clone()
                    .or_else(|| Some(path.join("config.toml")).filter(|c| c.is_file()));
                let mut env = match run_config {
                    Some(c) => env_of_config(&c)?,
                    None => make_env(&trained.env)?,
                };
                let mut arbiter = trained::arbiter(&trained)?;
                let mut rng = episode_rng(
                    eval_seed.unwrap_or(trained.eval_seed),
                    trained.level(),
                    episode,
                );
                rollout_policy(
                    env.as_mut(),
                    &start,
                    &mut arbiter,
                    &trained.recipe.subtasks[0],
                    &mut rng,
                    stdout,
                )?;
                return Ok(());
            }
            let Some(actions) = actions else {
                bail!("--actions is needed without --policy");
            };
            let mut env = match (env, &config) {
                (_, Some(c)) => env_of_config(c)?,
                (Some(env), None) => make_env(&env)?,
                (None, None) => bail!("--env or --config is needed without --policy"),
            };
            let summary = if actions == "-" {
                rollout(env.as_mut(), &start, io::stdin().lock(), stdout)?
            } else {
                let file = std::fs::File::open(&actions)
                    .with_context(|| format!("cannot open the actions file {actions:?}"))?;
                rollout(env.as_mut(), &start, BufReader::new(file), stdout)?
            };
            if summary.ended_early {
                eprintln!(
                    "episode ended after {} steps; remaining action lines were not used",
                    summary.steps
                );
            }
        }
        Command::Run {
            coordinator,
            run_id,
            token,
            token_file,
            ticket_file,
            ca,
            insecure,
            actor_id,
            learner,
            coordinator_timeout_s,
        } => {
            psqd_core::secret::refuse_token_outside_files(token.is_some(), &["PSQD_TOKEN"])?;
            let token = psqd_core::secret::token_from(token_file.as_deref())?;
            let ticket = ticket_file
                .map(|path| psqd_core::secret::token_from(Some(&path)))
                .transpose()?;
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| "info".into()),
                )
                .with_writer(io::stderr)
                .with_ansi(std::io::IsTerminal::is_terminal(&io::stderr()))
                .init();
            run_actor(ActorArgs {
                coordinator,
                run_id,
                token,
                ticket,
                ca,
                insecure,
                actor_id,
                learner,
                coordinator_timeout: std::time::Duration::from_secs(coordinator_timeout_s),
            })?;
        }
    }
    Ok(())
}

/// The environment of the run config at `path`, built-in or served, judged by its task.
fn env_of_config(path: &std::path::Path) -> anyhow::Result<Box<dyn Env>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the run config {}", path.display()))?;
    let cfg = psqd_run::RunConfig::from_toml(&text, &[])
        .with_context(|| format!("parsing {}", path.display()))?;
    Ok(make_task_env(&cfg)?)
}
