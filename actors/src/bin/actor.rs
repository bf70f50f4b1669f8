//! The `actor` binary: inspect and drive psqd environments (and, in a run, act for the learner).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use psqd_actors::env::{env_spec, make_env};
use psqd_actors::rollout::{Start, rollout};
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
    /// Run one episode with actions read as JSON arrays, one per line; print each step as JSON.
    Rollout {
        /// point-nav or planar-arm.
        #[arg(long)]
        env: String,
        /// Seed of the start distribution (ignored with --start).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Initial state, comma-separated: the point position or the joint angles.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        start: Option<Vec<f32>>,
        /// File of actions, or - for standard input.
        #[arg(long)]
        actions: String,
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
            seed,
            start,
            actions,
        } => {
            let mut env = make_env(&env)?;
            let start = start.map_or(Start::Seed(seed), Start::State);
            let stdout = io::stdout().lock();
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
    }
    Ok(())
}
