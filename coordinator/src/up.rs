//! `coordinator up`: one PSQD run from nothing to an evaluated agent. Starts the status API,
//! the learner and the actors, feeds the phase machine, carries out its decisions, evaluates,
//! supervises, and writes the run directory:
//!
//! ```text
//! RUN_DIR/config.toml      resolved configuration
//! RUN_DIR/run_state.json   where the run is (for --resume), the evaluations so far
//! RUN_DIR/checkpoints/     one directory per phase end (+ periodic/interrupted), LATEST
//! RUN_DIR/metrics.jsonl    one status line per second
//! RUN_DIR/summary.json     the results (wall_seconds, zero_shot_eval, final_eval, …)
//! RUN_DIR/report.md        the same for people
//! RUN_DIR/logs/            the children's logs
//! ```

use crate::config::RunConfig;
use crate::eval::{EvalResult, evaluate};
use crate::hub::Hub;
use crate::phase::{Decision, Event, Phase, PhaseBudgets, RunState, next};
use crate::report;
use crate::service::CoordinatorService;
use crate::supervisor::{ChildEvent, Role, SpawnSpec, Supervisor, default_bin_dir};
use anyhow::{Context, Result, bail};
use psqd_learner::checkpoint;
use psqd_proto::v1::coordinator_server::CoordinatorServer;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// What `up` was asked to do.
#[derive(Debug, Clone, Default)]
pub struct UpArgs {
    pub config: Option<PathBuf>,
    pub run_dir: Option<PathBuf>,
    pub actors: Option<usize>,
    pub transport: Option<String>,
    pub resume: Option<PathBuf>,
    pub listen: Option<String>,
    pub set: Vec<String>,
    /// Print a live progress line (a terminal) or structured lines (otherwise).
    pub progress: Progress,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Progress {
    #[default]
    Auto,
    Terminal,
    Lines,
    Off,
}

/// Where a run is, written at every phase boundary so `--resume` can continue.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunStateFile {
    pub run_id: String,
    /// The phase to continue in.
    pub phase: String,
    /// Checkpoint the phase starts from (the last phase end).
    pub checkpoint: Option<String>,
    /// Evaluations so far, by phase name.
    pub evals: Vec<EvalResult>,
    /// Wall time spent in earlier sessions of this run.
    pub wall_seconds_before: f64,
}

fn unix_secs() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

fn random_token() -> String {
    let mut bytes = [0u8; 16];
    let ok = std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes));
    if ok.is_err() {
        let mut x = unix_secs() ^ u64::from(std::process::id()) << 32;
        for b in &mut bytes {
            *b = psqd_core::rng::splitmix64(&mut x) as u8;
        }
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Set by SIGINT/SIGTERM; the phase loop drains and checkpoints.
static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALLED.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// The outcome of `up`.
#[derive(Debug)]
pub struct UpOutcome {
    pub run_dir: PathBuf,
    /// The run reached `done` (false: it was stopped and can be resumed).
    pub completed: bool,
}

/// Resolves the config (fresh run) or reads it back (resume).
fn load(args: &UpArgs) -> Result<(RunConfig, PathBuf, Option<RunStateFile>)> {
    let mut overrides = args.set.clone();
    if let Some(n) = args.actors {
        overrides.push(format!("actors={n}"));
    }
    if let Some(t) = &args.transport {
        overrides.push(format!("transport=\"{t}\""));
    }
    if let Some(l) = &args.listen {
        overrides.push(format!("listen=\"{l}\""));
    }
    if let Some(dir) = &args.resume {
        let text = std::fs::read_to_string(dir.join("config.toml")).with_context(|| {
            format!("{} is not a run directory (no config.toml)", dir.display())
        })?;
        let cfg = RunConfig::from_toml(&text, &overrides)?;
        let state: RunStateFile = serde_json::from_slice(
            &std::fs::read(dir.join("run_state.json"))
                .with_context(|| format!("reading {}/run_state.json", dir.display()))?,
        )
        .context("run_state.json is corrupt")?;
        return Ok((cfg, dir.clone(), Some(state)));
    }
    let cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            RunConfig::from_toml(&text, &overrides)
                .with_context(|| format!("in {}", path.display()))?
        }
        None => RunConfig::default_with(&overrides)?,
    };
    let dir = match &args.run_dir {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!("{}-{}", cfg.file.env, unix_secs())),
    };
    Ok((cfg, dir, None))
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Runs `coordinator up` to completion (or until stopped).
pub fn up(args: UpArgs) -> Result<UpOutcome> {
    let (cfg, run_dir, resumed) = load(&args)?;
    if resumed.is_none() && run_dir.join("run_state.json").exists() {
        bail!(
            "{} already holds a run; use --resume {0} to continue it, or another --run-dir",
            run_dir.display()
        );
    }
    std::fs::create_dir_all(run_dir.join("checkpoints"))
        .with_context(|| format!("creating {}", run_dir.display()))?;
    let run_id = match &resumed {
        Some(s) => s.run_id.clone(),
        None => format!("r{}-{}", unix_secs(), std::process::id()),
    };
    write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;

    let n = cfg.n();
    let start_state = match &resumed {
        Some(s) => RunState {
            phase: Phase::parse(&s.phase)
                .with_context(|| format!("run_state.json names an unknown phase {:?}", s.phase))?,
            awaiting_checkpoint: false,
        },
        None => RunState::start(),
    };
    let mut evals: Vec<EvalResult> = resumed
        .as_ref()
        .map(|s| s.evals.clone())
        .unwrap_or_default();
    let wall_before = resumed.as_ref().map_or(0.0, |s| s.wall_seconds_before);
    let token = random_token();
    {
        // For actors joining by hand from other hosts; readable by the run's owner only.
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(run_dir.join("token"))
            .context("writing the run's token file")?;
        f.write_all(token.as_bytes())?;
    }
    let hub = Arc::new(Hub::new(
        run_id.clone(),
        token,
        cfg.clone(),
        run_dir.clone(),
        start_state,
    ));
    {
        let mut s = hub.lock();
        // Resume from the newest checkpoint: a phase end, or a periodic/interrupted one mid-phase.
        s.resume_checkpoint =
            checkpoint::latest(&run_dir.join("checkpoints")).map(|p| p.display().to_string());
        for e in &evals {
            for (i, name) in cfg.spec.subtasks.iter().enumerate() {
                if let Some(v) = e.returns.get(name) {
                    s.eval_returns[i] = Some(v);
                }
            }
        }
    }
    let mut phase_checkpoint: Option<String> = resumed.as_ref().and_then(|s| s.checkpoint.clone());

    // The status API and control plane.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(cfg.listen))
        .with_context(|| {
            format!(
                "cannot listen on {} (set --listen or listen = …)",
                cfg.listen
            )
        })?;
    let addr: SocketAddr = listener.local_addr()?;
    let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
    let server = {
        let svc = CoordinatorService::new(hub.clone());
        rt.spawn(async move {
            let router =
                tonic::transport::Server::builder().add_service(CoordinatorServer::new(svc));
            let (router, _health) = psqd_transport::add_health_and_reflection(
                router,
                &[psqd_proto::COORDINATOR_SERVICE],
            )
            .await?;
            router
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(listener),
                    async {
                        let _ = shutdown_rx.await;
                    },
                )
                .await
                .context("the coordinator's gRPC server failed")
        })
    };
    install_signal_handlers();
    tracing::info!(run_id, run_dir = %run_dir.display(), %addr, "coordinator up");
    eprintln!(
        "psqd: run {run_id} in {}; status API on {addr}",
        run_dir.display()
    );

    let mut sup = Supervisor::new(SpawnSpec {
        bin_dir: default_bin_dir()?,
        coordinator: addr.to_string(),
        run_id: run_id.clone(),
        token: hub.token.clone(),
        run_dir: run_dir.clone(),
        max_restarts: cfg.file.supervision.max_restarts,
        backoff: Duration::from_millis(cfg.file.supervision.backoff_ms),
    })?;
    sup.start(Role::Learner)?;
    for id in 0..cfg.file.actors as u32 {
        sup.start(Role::Actor(id))?;
    }

    let budgets = PhaseBudgets {
        subtasks: n,
        pretrain_env_steps: cfg.file.budgets.pretrain_env_steps,
        adapt_steps: if cfg.file.budgets.adapt_offline {
            cfg.file.budgets.adapt_gradient_steps
        } else {
            cfg.file.budgets.adapt_env_steps
        },
        adapt_offline: cfg.file.budgets.adapt_offline,
    };
    let progress = match args.progress {
        Progress::Auto if std::io::IsTerminal::is_terminal(&std::io::stderr()) => {
            Progress::Terminal
        }
        Progress::Auto => Progress::Lines,
        p => p,
    };
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join("metrics.jsonl"))
        .context("opening metrics.jsonl")?;
    let started = Instant::now();
    let mut last_tick = Instant::now() - Duration::from_secs(10);
    let mut phase_started = Instant::now();
    let mut interrupted = false;
    let mut stop_since: Option<Instant> = None;
    let save_state = |phase: Phase, checkpoint: &Option<String>, evals: &[EvalResult]| {
        let st = RunStateFile {
            run_id: run_id.clone(),
            phase: phase.name(),
            checkpoint: checkpoint.clone(),
            evals: evals.to_vec(),
            wall_seconds_before: wall_before + started.elapsed().as_secs_f64(),
        };
        write_atomic(
            &run_dir.join("run_state.json"),
            &serde_json::to_vec_pretty(&st).expect("plain data"),
        )
    };
    save_state(start_state.phase, &phase_checkpoint, &evals)?;

    let result: Result<bool> = (|| loop {
        std::thread::sleep(Duration::from_millis(50));
        let stopping = hub.lock().stop;
        for e in sup.poll(stopping)? {
            match e {
                ChildEvent::Died { role, status } => tracing::warn!(%role, status, "child died"),
                ChildEvent::Restarted {
                    role: Role::Actor(id),
                    restarts,
                    pid,
                } => {
                    if let Some(a) = hub.lock().actors.get_mut(&id) {
                        a.restarts = restarts;
                    }
                    tracing::info!(actor_id = id, restarts, pid, "actor restarted");
                }
                ChildEvent::Restarted {
                    role: Role::Learner,
                    restarts,
                    pid,
                } => {
                    tracing::info!(
                        restarts,
                        pid,
                        "learner restarted from the latest checkpoint"
                    );
                }
            }
        }
        if stopping {
            // Actors first: they flush and close; then the learner, which has received it all.
            if !sup.actors_running()
                || stop_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(5)
            {
                hub.lock().stop_learner = true;
                return Ok(!interrupted);
            }
            continue;
        }
        // A user's stop: checkpoint where we are, then stop (resume continues here).
        if SIGNALLED.load(Ordering::SeqCst) || hub.lock().stop_requested {
            if !interrupted {
                interrupted = true;
                eprintln!("\npsqd: stopping — writing a checkpoint first");
            }
            let s = hub.lock();
            let phase = s.run.phase;
            let written = s
                .learner
                .as_ref()
                .and_then(|l| l.report.checkpoint_written.as_ref())
                .map(|c| c.phase_name.clone());
            drop(s);
            if !phase.is_training() || written.as_deref() == Some("interrupted") {
                save_state(phase, &phase_checkpoint, &evals)?;
                hub.lock().stop = true;
            } else {
                hub.lock().checkpoint_tag = Some("interrupted".into());
            }
            continue;
        }
        // Feed the phase machine.
        let (state, report) = {
            let s = hub.lock();
            (s.run, s.learner.as_ref().map(|l| l.report.clone()))
        };
        if let Some(err) = report.as_ref().and_then(|r| r.error.clone()) {
            tracing::error!(error = err, "the learner reported a failure");
        }
        let mut events = Vec::new();
        if let Some(r) = &report {
            if r.phase_name == state.phase.name() {
                events.push(Event::Progress {
                    env_steps: r.phase_env_steps,
                    updates: r.phase_updates,
                });
            }
            if let Some(p) = r
                .checkpoint_written
                .as_ref()
                .and_then(|ck| Phase::parse(&ck.phase_name))
            {
                events.push(Event::CheckpointWritten { phase: p });
            }
        }
        if state.phase.is_eval() {
            let level = state.phase.level(n);
            let ck = phase_checkpoint
                .clone()
                .context("an evaluation needs the checkpoint of the phase before it")?;
            let weights = checkpoint::read_weights(Path::new(&ck))?;
            let t0 = Instant::now();
            let evaluation = evaluate(&cfg, &weights, level, &state.phase.name())?;
            crate::eval::write_records(&run_dir, &state.phase.name(), &evaluation.episodes)?;
            let result = evaluation.result;
            tracing::info!(phase = %state.phase, level, episodes = result.episodes, violation_episodes = result.violation_episodes, seconds = t0.elapsed().as_secs_f64(), "evaluated");
            eprintln!("{}", report::eval_line(&result));
            {
                let mut s = hub.lock();
                for (i, name) in cfg.spec.subtasks.iter().enumerate() {
                    s.eval_returns[i] = result.returns.get(name);
                }
            }
            evals.retain(|e| e.phase != result.phase);
            evals.push(result);
            events.push(Event::EvalFinished { phase: state.phase });
        }
        let mut s = hub.lock();
        for e in events {
            let (ns, decision) = next(s.run, &e, &budgets);
            s.run = ns;
            match decision {
                Decision::Continue => {}
                Decision::Checkpoint(p) => {
                    tracing::info!(phase = %p, "phase budget spent; checkpointing")
                }
                Decision::Enter(p) => {
                    if let Event::CheckpointWritten { .. } = e {
                        phase_checkpoint = s.last_checkpoint.as_ref().map(|c| c.path.clone());
                        s.resume_checkpoint = phase_checkpoint.clone();
                    }
                    tracing::info!(phase = %p, seconds = phase_started.elapsed().as_secs_f64(), "phase started");
                    phase_started = Instant::now();
                    save_state(p, &phase_checkpoint, &evals)?;
                }
                Decision::Finish => {
                    save_state(Phase::Done, &phase_checkpoint, &evals)?;
                    s.stop = true;
                }
            }
        }
        drop(s);
        if last_tick.elapsed() >= Duration::from_secs(1) {
            last_tick = Instant::now();
            let status = hub.status();
            let line = report::status_json(&status);
            let _ = writeln!(metrics, "{line}");
            match progress {
                Progress::Terminal => {
                    eprint!("\r\x1b[2K{}", report::progress_line(&status, &budgets))
                }
                Progress::Lines => eprintln!("{}", report::progress_line(&status, &budgets)),
                _ => {}
            }
        }
    })();
    if progress == Progress::Terminal {
        eprintln!();
    }
    // Drain: children were told to stop (or the run failed); give them a moment, then make sure.
    {
        let mut s = hub.lock();
        s.stop = true;
        s.stop_learner = true;
    }
    sup.shutdown(Duration::from_secs(5));
    let _ = shutdown_tx.send(());
    let _ = rt.block_on(server);
    if cfg.transport == psqd_transport::TransportKind::Shm
        && let Err(e) = psqd_transport::shm::remove_run_domain(&run_id)
    {
        tracing::warn!(error = %e, "shared-memory cleanup");
    }
    let completed = result?;
    let wall = wall_before + started.elapsed().as_secs_f64();
    report::write_results(&run_dir, &cfg, &run_id, wall, &evals, completed)?;
    if completed {
        eprintln!(
            "psqd: run complete in {wall:.0} s — results in {}/summary.json and report.md",
            run_dir.display()
        );
    } else {
        eprintln!(
            "psqd: run stopped; continue it with `coordinator up --resume {}`",
            run_dir.display()
        );
    }
    Ok(UpOutcome { run_dir, completed })
}
