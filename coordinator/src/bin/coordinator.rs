//! The `coordinator` binary: `up` runs a whole PSQD run, `status` asks a running one, `eval`
//! evaluates a run directory's checkpoints again.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use psqd_coordinator::config::RunConfig;
use psqd_coordinator::eval::evaluate;
use psqd_coordinator::phase::Phase;
use psqd_coordinator::up::{Progress, UpArgs, up};
use psqd_coordinator::{report, status};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "coordinator",
    version,
    about = "psqd coordinator: runs PSQD as cooperating processes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run PSQD end to end: learner and actors as processes, phases, evaluation, status API.
    Up {
        /// Run configuration (TOML); default: the embedded point-nav run (deploy/point-nav.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the run writes (default: runs/<env>-<time>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Actor processes.
        #[arg(long)]
        actors: Option<usize>,
        /// shm (iceoryx2) or grpc.
        #[arg(long)]
        transport: Option<String>,
        /// Continue the stopped run in this directory.
        #[arg(long, conflicts_with_all = ["config", "run_dir"])]
        resume: Option<PathBuf>,
        /// Where the status API listens (default 127.0.0.1:50051).
        #[arg(long)]
        listen: Option<String>,
        /// Override a config key, e.g. --set budgets.pretrain_env_steps=20000 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Progress display: auto (a live line on a terminal, log lines otherwise), lines, off.
        #[arg(long, default_value = "auto")]
        progress: String,
    },
    /// Print the status of a running coordinator.
    Status {
        #[arg(long, default_value = "127.0.0.1:50051")]
        addr: String,
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Evaluate the phase-end checkpoints of a run directory and rewrite its report.
    Eval {
        #[arg(long)]
        run_dir: PathBuf,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Up {
            config,
            run_dir,
            actors,
            transport,
            resume,
            listen,
            set,
            progress,
        } => {
            let progress = match progress.as_str() {
                "auto" => Progress::Auto,
                "terminal" => Progress::Terminal,
                "lines" => Progress::Lines,
                "off" => Progress::Off,
                other => bail!("--progress {other:?}: expected auto, terminal, lines or off"),
            };
            let out = up(UpArgs {
                config,
                run_dir,
                actors,
                transport,
                resume,
                listen,
                set,
                progress,
            })?;
            if !out.completed {
                eprintln!("psqd: {} holds the stopped run", out.run_dir.display());
            }
        }
        Command::Status { addr, json } => {
            let s = status::fetch(&addr, Duration::from_secs(5))?;
            if json {
                println!("{}", status::to_json(&s));
            } else {
                print!("{}", status::to_table(&s));
            }
        }
        Command::Eval { run_dir } => {
            let text = std::fs::read_to_string(run_dir.join("config.toml"))
                .with_context(|| format!("{} is not a run directory", run_dir.display()))?;
            let cfg = RunConfig::from_toml(&text, &[])?;
            let n = cfg.n();
            let mut evals = Vec::new();
            // pretrain → the zero-shot agent; adapt[k] → the level-k agent; the last → final.
            let mut phases = vec![(Phase::Pretrain, Phase::ZeroShotEval, n)];
            for k in 2..=n {
                phases.push((
                    Phase::Adapt(k),
                    if k == n {
                        Phase::FinalEval
                    } else {
                        Phase::Eval(k)
                    },
                    k,
                ));
            }
            for (trained, eval_phase, level) in phases {
                let root = run_dir.join("checkpoints");
                let Some(dir) = psqd_learner::checkpoint::find(&root, &trained.name())? else {
                    continue;
                };
                let weights = psqd_learner::checkpoint::read_weights(&dir)?;
                let e = evaluate(&cfg, &weights, level, &eval_phase.name())?;
                println!("{}", report::eval_line(&e));
                evals.push(e);
            }
            if evals.is_empty() {
                bail!(
                    "no phase-end checkpoints under {}/checkpoints",
                    run_dir.display()
                );
            }
            let wall = serde_json::from_slice::<serde_json::Value>(
                &std::fs::read(run_dir.join("summary.json")).unwrap_or_default(),
            )
            .ok()
            .and_then(|v| v["wall_seconds"].as_f64())
            .unwrap_or(0.0);
            let run_id = run_dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let completed = evals.iter().any(|e| e.phase == "final_eval");
            report::write_results(&run_dir, &cfg, &run_id, wall, &evals, completed)?;
            println!(
                "wrote {0}/summary.json and {0}/report.md",
                run_dir.display()
            );
        }
    }
    Ok(())
}
