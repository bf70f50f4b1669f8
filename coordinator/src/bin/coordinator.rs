//! The `coordinator` binary: `up` runs a whole PSQD run, `status` asks a running one, `eval`
//! evaluates a run directory's checkpoints again, `export` writes a trained arbiter to a file,
//! `serve` answers with it over gRPC, `results-table` prints RESULTS.md's headline table from
//! `results/*.jsonl`.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use psqd_analysis::eval::{EvalOptions, evaluate_with, write_records};
use psqd_analysis::{baselines, export, headline, report, sweep};
use psqd_coordinator::status;
use psqd_coordinator::up::{Progress, UpArgs, resolved_config, up};
use psqd_run::Phase;
use psqd_run::RunDir;
use psqd_run::config::RunConfig;
use psqd_run::config::TransportKind;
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

/// `--transport`.
#[derive(Clone, Copy, ValueEnum)]
enum TransportArg {
    /// iceoryx2 shared memory (actors on this host).
    Shm,
    /// gRPC streams (actors anywhere).
    Grpc,
}

/// `--progress`.
#[derive(Clone, Copy, ValueEnum)]
enum ProgressArg {
    /// A live line on a terminal, log lines otherwise.
    Auto,
    /// Always the live line.
    Terminal,
    /// Always plain log lines.
    Lines,
    /// Nothing but errors.
    Off,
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
        /// How actors send transitions to the learner.
        #[arg(long, value_enum)]
        transport: Option<TransportArg>,
        /// Seed of the whole run (the same as --set seed=N).
        #[arg(long, conflicts_with = "resume")]
        seed: Option<u64>,
        /// Continue the stopped run in this directory.
        #[arg(long, conflicts_with_all = ["config", "run_dir"])]
        resume: Option<PathBuf>,
        /// Where the status API listens (default 127.0.0.1:50051).
        #[arg(long)]
        listen: Option<String>,
        /// Where the Prometheus endpoint (GET /metrics) listens (default 127.0.0.1:0, any free port; the
        /// same as --set metrics_listen=ADDR).
        #[arg(long, value_name = "ADDR")]
        metrics_listen: Option<String>,
        /// Override a config key by its dotted path (repeatable), e.g. --set
        /// budgets.pretrain_env_steps=20000 or --set subtasks.obstacle.epsilon=0.5.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Progress display.
        #[arg(long, value_enum, default_value_t = ProgressArg::Auto)]
        progress: ProgressArg,
        /// Print the resolved configuration (TOML, as the run would write it) and exit.
        #[arg(long)]
        print_config: bool,
        /// When the run completes, run the baselines next to it (as `coordinator baselines`).
        #[arg(long)]
        baselines: bool,
    },
    /// Run the baselines of a finished PSQD run on its budget and its evaluation episodes:
    /// SQL on the summed reward (trained in RUN_DIR/baselines/sql_summed), SQL on a weighted
    /// sum when weights are given (RUN_DIR/baselines/sql_weighted), the sum of the pre-trained
    /// Qs without masks, and the lowest-priority subtask alone. Writes RUN_DIR/baselines/ and
    /// adds the comparison table to RUN_DIR/report.md.
    Baselines {
        /// The finished PSQD run.
        #[arg(long)]
        run_dir: PathBuf,
        /// Weights of the weighted-sum baseline, one per subtask in priority order (e.g.
        /// 4,1,1), in place of the run's `[baselines] weights`.
        #[arg(long, value_delimiter = ',', num_args = 1..)]
        weights: Option<Vec<f32>>,
        /// Progress display of the summed-reward run.
        #[arg(long, value_enum, default_value_t = ProgressArg::Auto)]
        progress: ProgressArg,
    },
    /// Print the status of a running coordinator.
    Status {
        /// The coordinator's status API.
        #[arg(long, default_value = psqd_run::config::DEFAULT_LISTEN, conflicts_with = "run_dir")]
        addr: String,
        /// Ask the run in this directory, wherever it listens (its endpoint.json).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Keep printing the status (WatchStatus) until the run ends; with --json, one JSON
        /// line per update.
        #[arg(long)]
        watch: bool,
        /// With --watch: milliseconds between updates.
        #[arg(long, default_value_t = 1000, value_name = "MS")]
        interval_ms: u64,
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// The run's CA (PEM), when its servers serve TLS (with --run-dir: taken from the run).
        #[arg(long, value_name = "FILE")]
        ca: Option<PathBuf>,
        /// A file of one of the run's tokens: the status then shows what it keeps from
        /// others (actors' pids and hosts, the run directory, rejections). With --run-dir, the
        /// run's own token file is used when it can be read.
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
    },
    /// Make a private CA and a server certificate for a run's TLS ([tls] cert, key, ca):
    /// OUT/ca.pem, OUT/server.pem and OUT/server.key (0600). The certificate covers every
    /// --host plus localhost, 127.0.0.1 and ::1; existing files are never replaced.
    Certs {
        /// Where to write the three files (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// A DNS name or IP address clients dial the coordinator or the learner at (repeatable).
        #[arg(long = "host", value_name = "NAME")]
        hosts: Vec<String>,
    },
    /// Write a fresh actors' token (from the OS's secure random source) to FILE, mode 0600, for
    /// actor_token_file and the actors' --token-file; an existing file is never replaced.
    Token {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Ask a psqd gRPC server's grpc.health.v1 service; exit 0 only when it is SERVING (a probe
    /// for process supervisors and clusters).
    Health {
        /// The server, HOST:PORT.
        #[arg(long, default_value = psqd_run::config::DEFAULT_LISTEN)]
        addr: String,
        /// The run's CA (PEM), when the server serves TLS.
        #[arg(long, value_name = "FILE")]
        ca: Option<PathBuf>,
        /// The service to ask about, e.g. psqd.v1.Coordinator or psqd.v1.Learner (default: the
        /// server as a whole).
        #[arg(long, default_value = "")]
        service: String,
        /// Seconds to wait for the answer.
        #[arg(long, default_value_t = 3)]
        timeout_s: u64,
    },
    /// Run N seeds one after another, optionally for each value of one config key, and
    /// aggregate them: mean ± std of the returns and the violation episodes per value,
    /// OUT/sweep.md, OUT/sweep.json and (for numeric values) OUT/sweep.png. Finished runs are
    /// read, not run again, so the same command continues a sweep that stopped.
    Sweep {
        /// Run configuration (TOML); default: the embedded point-nav run.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seeds: a list (0,1,2) or a range (0..5, end excluded).
        #[arg(long, default_value = "0..5")]
        seeds: String,
        /// The swept key and its values, e.g. subtasks.obstacle.epsilon=0,0.1,0.25,0.63,1.
        #[arg(long, value_name = "KEY=V1,V2,…")]
        values: Option<String>,
        /// Override a config key in every run (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Where the runs and the aggregates go.
        #[arg(long)]
        out: PathBuf,
        /// Progress display of each run.
        #[arg(long, value_enum, default_value_t = ProgressArg::Lines)]
        progress: ProgressArg,
    },
    /// Write a run's trained arbiter to a safetensors file (nets, priority order, slacks and
    /// proposals in its metadata; docs/policy-export.md reads it from Python).
    Export {
        /// The run directory whose checkpoints hold the nets.
        #[arg(long)]
        run_dir: PathBuf,
        /// The arbiter over the first K subtasks (default: all n, the final agent). Its nets come
        /// from the checkpoint that ended adapt[K], or from pre-training if adapt[K] has not ended.
        #[arg(long, value_name = "K")]
        level: Option<usize>,
        /// The file to write (FILE.safetensors).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Show what each slack ε would let a constraint forbid, on a run's pre-trained nets: the
    /// allowed fraction of actions over states the run visited, and (2-D actions) a picture of
    /// the indifference space at chosen states under each ε (docs/algorithm.md, "Choosing ε").
    Epsilon {
        /// The run whose pre-training checkpoint holds the nets.
        #[arg(long)]
        run_dir: PathBuf,
        /// One constraint, by name (default: every constraint).
        #[arg(long)]
        subtask: Option<String>,
        /// The slacks to show, e.g. 0.1,0.5,1 (default: the run's ε of each constraint × ¼, ½,
        /// 1, 2 and 4).
        #[arg(long, value_delimiter = ',', value_name = "EPS,...")]
        values: Option<Vec<f32>>,
        /// A state to draw, its values separated by commas (repeat for more; default: the
        /// first four fixed starts).
        #[arg(long = "state", value_name = "X,Y,...", allow_hyphen_values = true)]
        states: Vec<String>,
        /// States of pre-training's replay the fractions average over.
        #[arg(long, default_value_t = 500)]
        sample: usize,
        /// Where to write epsilon.md, epsilon.json and the pictures (default: RUN_DIR/epsilon).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Serve a finished run's agent over gRPC (psqd.v1.Policy: Act, GetPolicyInfo; health and
    /// reflection too) until SIGINT or SIGTERM; docs/serving.md has a client.
    Serve {
        /// The run whose agent is served: the final agent, from the checkpoint that ended the
        /// last adaptation.
        #[arg(long)]
        run_dir: PathBuf,
        /// Where to listen; port 0 takes any free one (the address is printed).
        #[arg(long, default_value = psqd_coordinator::serve::DEFAULT_LISTEN, value_name = "ADDR")]
        listen: std::net::SocketAddr,
        /// Serve an earlier phase's agent: a checkpoint's phase (pretrain: the zero-shot agent,
        /// adapt[K]: the level-K one) or the evaluation of one (zero_shot_eval, eval[K],
        /// final_eval).
        #[arg(long, value_name = "NAME")]
        phase: Option<String>,
        /// The server's certificate chain (PEM), to serve TLS (with --tls-key).
        #[arg(long, value_name = "FILE", requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// The certificate's private key (PEM).
        #[arg(long, value_name = "FILE", requires = "tls_cert")]
        tls_key: Option<PathBuf>,
        /// Accept clear text on an address beyond loopback.
        #[arg(long)]
        insecure: bool,
        /// Seed of the random stream of requests that bring no seed (default: drawn from the
        /// OS's random source).
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Evaluate the phase-end checkpoints of a run directory again: every episode to
    /// OUT/eval/<phase>.jsonl, the aggregates to OUT/summary.json and OUT/report.md.
    Eval {
        /// The run directory whose checkpoints are evaluated.
        #[arg(long)]
        run_dir: PathBuf,
        /// Random-start episodes per evaluation, besides the fixed starts (default: the run's
        /// eval.random_starts).
        #[arg(long)]
        episodes: Option<usize>,
        /// Seed of the random starts and of acting (default: the run's eval.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Only the evaluations of the level-K arbiter (K = n: zero-shot and final).
        #[arg(long, value_name = "K")]
        level: Option<usize>,
        /// Where results go (default: the run directory itself when no option changes what is
        /// evaluated, else RUN_DIR/reeval/seed<S>-episodes<N>[-level<K>], so the run's own
        /// results are never overwritten by a different evaluation).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Print RESULTS.md's headline table (Markdown) from the raw lines in DIR/*.jsonl: per
    /// environment, the violation and success rates over every run's evaluation episodes, with
    /// 95% Wilson score intervals, for PSQD and each baseline (results/README.md has the fields).
    ResultsTable {
        /// The directory of the `*.jsonl` files.
        #[arg(long, default_value = "results")]
        dir: PathBuf,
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

/// The `--progress` value as the command line spells it.
fn progress_name(p: ProgressArg) -> &'static str {
    match p {
        ProgressArg::Auto => "auto",
        ProgressArg::Terminal => "terminal",
        ProgressArg::Lines => "lines",
        ProgressArg::Off => "off",
    }
}

/// `--seeds`: `0,1,2` or `0..5`.
fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let bad = || anyhow::anyhow!("--seeds {s:?}: expected a list (0,1,2) or a range (0..5)");
    let seeds: Vec<u64> = if let Some((a, b)) = s.split_once("..") {
        let (a, b): (u64, u64) = (
            a.trim().parse().map_err(|_| bad())?,
            b.trim().parse().map_err(|_| bad())?,
        );
        (a..b).collect()
    } else {
        s.split(',')
            .map(|x| x.trim().parse().map_err(|_| bad()))
            .collect::<Result<_>>()?
    };
    if seeds.is_empty() {
        return Err(bad());
    }
    Ok(seeds)
}

/// `coordinator baselines`: every baseline of the finished run in `run_dir`, its table
/// printed and written into the run's report.
fn run_baselines(
    run_dir: &std::path::Path,
    weights: Option<&[f32]>,
    progress: ProgressArg,
) -> Result<()> {
    let exe = std::env::current_exe().context("locating the coordinator binary")?;
    let progress = progress_name(progress);
    let results = baselines::run(
        &exe,
        run_dir,
        weights,
        &["--progress".into(), progress.into()],
    )?;
    for b in &results {
        println!("{}", report::eval_line(&b.eval));
    }
    report::rewrite(run_dir)?;
    println!(
        "wrote {0}/baselines/summary.json and the table in {0}/report.md",
        run_dir.display()
    );
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    psqd_core::nn::Kernels::from_env().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Up {
            config,
            run_dir,
            actors,
            transport,
            seed,
            resume,
            listen,
            metrics_listen,
            mut set,
            progress,
            print_config,
            baselines,
        } => {
            let progress_arg = progress;
            let progress = match progress {
                ProgressArg::Auto => Progress::Auto,
                ProgressArg::Terminal => Progress::Terminal,
                ProgressArg::Lines => Progress::Lines,
                ProgressArg::Off => Progress::Off,
            };
            if let Some(seed) = seed {
                set.push(format!("seed={seed}"));
            }
            if let Some(addr) = metrics_listen {
                set.push(format!("metrics_listen=\"{addr}\""));
            }
            let transport = transport.map(|t| match t {
                TransportArg::Shm => TransportKind::Shm.to_string(),
                TransportArg::Grpc => TransportKind::Grpc.to_string(),
            });
            let args = UpArgs {
                config,
                run_dir,
                actors,
                transport,
                resume,
                listen,
                set,
                progress,
            };
            if print_config {
                print!("{}", resolved_config(&args)?);
                return Ok(());
            }
            let out = up(args)?;
            if !out.completed {
                eprintln!("psqd: {} holds the stopped run", out.run_dir.display());
            } else if baselines {
                run_baselines(&out.run_dir, None, progress_arg)?;
            }
        }
        Command::Status {
            addr,
            run_dir,
            watch,
            interval_ms,
            json,
            ca,
            token_file,
        } => {
            let (addr, run_ca) = match &run_dir {
                Some(dir) => status::endpoint_of(dir)?,
                None => (addr, None),
            };
            let tls = psqd_transport::tls::ClientTls::read_opt(ca.or(run_ca).as_deref())?;
            let token = match (&token_file, &run_dir) {
                (Some(path), _) => Some(psqd_core::secret::read_token_file(path)?),
                // The run's own token, when this user may read it and it would not cross the
                // network in clear text (else the status without what it keeps from others).
                (None, Some(dir)) => {
                    psqd_core::secret::read_token_file(&psqd_run::RunDir::new(dir).token())
                        .ok()
                        .filter(|_| {
                            psqd_transport::clear_text::refuse_clear_text(
                                "the coordinator",
                                &addr,
                                tls.is_some(),
                                false,
                            )
                            .is_ok()
                        })
                }
                (None, None) => None,
            }
            .map(psqd_core::secret::Secret::new);
            if watch {
                use std::io::Write as _;
                let mut out = std::io::stdout().lock();
                return status::watch(
                    &addr,
                    tls.as_ref(),
                    token.as_ref(),
                    Duration::from_millis(interval_ms),
                    |s| {
                        if json {
                            writeln!(out, "{}", status::to_json_line(s))?;
                        } else {
                            writeln!(out, "{}", status::to_table(s))?;
                        }
                        out.flush()?;
                        Ok(())
                    },
                );
            }
            let s = status::fetch(&addr, tls.as_ref(), token.as_ref(), Duration::from_secs(5))?;
            if json {
                println!("{}", status::to_json(&s));
            } else {
                print!("{}", status::to_table(&s));
            }
        }
        Command::Certs { out, hosts } => {
            let certs = psqd_transport::certs::make(&hosts).context("making the certificates")?;
            psqd_transport::certs::write(&out, &certs)
                .with_context(|| format!("writing the certificates to {}", out.display()))?;
            eprintln!(
                "psqd: wrote {0}/ca.pem, {0}/server.pem and {0}/server.key for {1}; give actors \
                 ca.pem, keep server.key private",
                out.display(),
                hosts
                    .iter()
                    .map(String::as_str)
                    .chain(psqd_transport::certs::LOOPBACK_NAMES)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        Command::Token { out } => {
            let token = psqd_core::secret::random_token().context("drawing a token")?;
            psqd_core::durable::write_new_synced_with_mode(
                &out,
                format!("{token}\n").as_bytes(),
                0o600,
            )
            .with_context(|| format!("creating {} (it must not exist)", out.display()))?;
        }
        Command::Health {
            addr,
            ca,
            service,
            timeout_s,
        } => {
            let tls = psqd_transport::tls::ClientTls::read_opt(ca.as_deref())?;
            let status = psqd_transport::serve::check_health(
                &addr,
                tls.as_ref(),
                &service,
                Duration::from_secs(timeout_s),
            )?;
            println!("{status}");
            if status != "SERVING" {
                bail!(
                    "{addr}: {} is {status}",
                    if service.is_empty() {
                        "the server"
                    } else {
                        &service
                    }
                );
            }
        }
        Command::Baselines {
            run_dir,
            weights,
            progress,
        } => run_baselines(&run_dir, weights.as_deref(), progress)?,
        Command::ResultsTable { dir } => {
            let lines = headline::read_dir(&dir).map_err(anyhow::Error::msg)?;
            if lines.is_empty() {
                bail!("no result lines in {}/*.jsonl", dir.display());
            }
            print!("{}", headline::render(&lines));
        }
        Command::Sweep {
            config,
            seeds,
            values,
            set,
            out,
            progress,
        } => {
            let (key, values) = match values {
                Some(v) => {
                    let (k, vs) = sweep::SweepSpec::parse_values(&v)?;
                    (Some(k), vs)
                }
                None => (None, Vec::new()),
            };
            let spec = sweep::SweepSpec {
                config,
                seeds: parse_seeds(&seeds)?,
                key,
                values,
                set,
                out,
            };
            let exe = std::env::current_exe().context("locating the coordinator binary")?;
            let outcomes = sweep::run(
                &exe,
                &spec,
                &["--progress".into(), progress_name(progress).into()],
            )?;
            let written = sweep::write_results(&spec, &outcomes)?;
            print!("{}", std::fs::read_to_string(&written[0])?);
            for w in &written {
                println!("wrote {}", w.display());
            }
        }
        Command::Export {
            run_dir,
            level,
            out,
        } => {
            let ex = export::export_run(&run_dir, level)?;
            export::write(&ex.policy, &out)?;
            println!(
                "level {} ({}) from {} → {}",
                ex.level,
                ex.policy.recipe.subtasks.join(" ≻ "),
                ex.checkpoint.display(),
                out.display()
            );
        }
        Command::Epsilon {
            run_dir,
            subtask,
            values,
            states,
            sample,
            out,
        } => {
            let states = states
                .iter()
                .map(|s| {
                    s.split(',')
                        .map(|v| v.trim().parse::<f32>())
                        .collect::<Result<Vec<f32>, _>>()
                        .map_err(|_| {
                            anyhow::anyhow!(
                                "--state {s:?}: expected numbers separated by commas, e.g. 0,-9"
                            )
                        })
                })
                .collect::<Result<Vec<_>>>()?;
            let out = out.unwrap_or_else(|| RunDir::new(&run_dir).epsilon());
            let opts = psqd_analysis::epsilon::Options {
                subtask,
                values,
                states,
                sample,
            };
            let w = psqd_analysis::epsilon::run(&run_dir, &opts, &out)?;
            print!("{}", psqd_analysis::epsilon::markdown(&w.studies));
            println!("written: {}, {}", w.markdown.display(), w.json.display());
            for p in &w.pictures {
                println!("picture: {}", p.display());
            }
        }
        Command::Serve {
            run_dir,
            listen,
            phase,
            tls_cert,
            tls_key,
            insecure,
            seed,
        } => psqd_coordinator::serve::serve(psqd_coordinator::serve::ServeArgs {
            run_dir,
            listen,
            phase,
            tls: tls_cert.zip(tls_key),
            insecure,
            seed,
        })?,
        Command::Eval {
            run_dir,
            episodes,
            seed,
            level,
            out,
        } => {
            let cfg = RunConfig::load(&run_dir)?;
            let n = cfg.n();
            if let Some(k) = level
                && !(2..=n).contains(&k)
            {
                bail!("--level {k}: this run has evaluations at levels 2..={n}");
            }
            let defaults = EvalOptions::from_config(&cfg);
            let opts = EvalOptions {
                random_starts: episodes.unwrap_or(defaults.random_starts),
                seed: seed.unwrap_or(defaults.seed),
            };
            let changed = opts != defaults || level.is_some();
            let out = match out {
                Some(o) => o,
                None if changed => run_dir.join("reeval").join(format!(
                    "seed{}-episodes{}{}",
                    opts.seed,
                    opts.random_starts,
                    level.map_or(String::new(), |k| format!("-level{k}"))
                )),
                None => run_dir.clone(),
            };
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
            for (trained, eval_phase, lvl) in phases {
                if level.is_some_and(|k| k != lvl) {
                    continue;
                }
                let root = RunDir::new(&run_dir).checkpoints();
                let Some(dir) = psqd_learner::checkpoint::find(&root, &trained.name())? else {
                    continue;
                };
                let weights = psqd_learner::checkpoint::read_weights(&dir)?;
                let ev = evaluate_with(&cfg, &weights, lvl, &eval_phase.name(), opts)?;
                let path = write_records(&out, &eval_phase.name(), &ev.episodes)?;
                let policy = export::policy_of(&cfg, &weights, lvl, &trained.name())?;
                export::write(&policy, &psqd_run::RunDir::new(&out).policy(eval_phase))?;
                println!("{} → {}", report::eval_line(&ev.result), path.display());
                evals.push(ev.result);
            }
            if evals.is_empty() {
                bail!(
                    "no phase-end checkpoints to evaluate under {}/checkpoints",
                    run_dir.display()
                );
            }
            let wall = serde_json::from_slice::<serde_json::Value>(
                &std::fs::read(RunDir::new(&run_dir).summary()).unwrap_or_default(),
            )
            .ok()
            .and_then(|v| v["wall_seconds"].as_f64())
            .unwrap_or(0.0);
            let run_id = run_dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let last = psqd_run::phase::last_eval(n).name();
            let completed = evals.iter().any(|e| e.phase == last);
            report::write_results(&out, &cfg, &run_id, wall, &evals, completed)?;
            println!("wrote {0}/summary.json and {0}/report.md", out.display());
            // After the results: a figure that cannot be drawn is said, never fatal.
            let drawn = psqd_analysis::plots::draw_and_report(&run_dir, &out);
            println!(
                "drew {} figures into {}/{}{}",
                drawn.figures.len(),
                out.display(),
                psqd_analysis::plots::PLOTS_DIR,
                if drawn.errors.is_empty() {
                    String::new()
                } else {
                    format!(" ({} could not be drawn; see stderr)", drawn.errors.len())
                }
            );
        }
    }
    Ok(())
}
