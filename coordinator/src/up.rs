//! `coordinator up`: one PSQD run from nothing to an evaluated agent. Starts the status API,
//! the learner and the actors, feeds the phase machine, carries out its decisions, evaluates,
//! supervises, and writes the run directory:
//!
//! ```text
//! RUN_DIR/lock             held (flock) by the one coordinator that owns the run
//! RUN_DIR/config.toml      resolved configuration
//! RUN_DIR/run_state.json   where the run is (for --resume), the evaluations so far
//! RUN_DIR/checkpoints/     one directory per phase end (+ periodic/interrupted), LATEST
//! RUN_DIR/metrics.jsonl    one status line per second
//! RUN_DIR/summary.json     the results (wall_seconds, zero_shot_eval, final_eval, …)
//! RUN_DIR/report.md        the same for people
//! RUN_DIR/logs/            the children's logs
//! ```
//!
//! In order: decide everything that can be decided without writing (config, run directory,
//! where a resumed run continues); bind the status port; claim and lock the run directory;
//! clean up after crashed runs; write the run's files; serve the status API; hand over to the
//! live loop ([`crate::live`]: children, phases, evaluations, stopping); write the results. A
//! start refused at any step before the writes leaves the disk as it was. Every file the run
//! writes whole (`run_state.json`, `config.toml`, `token`, `summary.json`) is replaced
//! atomically and durably (`psqd_core::durable`).

use crate::hub::Hub;
use crate::phase::RunState;
use crate::resume::{self, Continue, Verified};
use crate::service::CoordinatorService;
use crate::supervisor::{SpawnSpec, Supervisor, default_bin_dir};
use anyhow::{Context, Result, bail};
use psqd_analysis::eval::EvalResult;
use psqd_analysis::report;
use psqd_core::durable;
use psqd_learner::checkpoint;
use psqd_proto::v1::coordinator_server::CoordinatorServer;
use psqd_run::Phase;
use psqd_run::RunConfig;
use psqd_run::RunDir;
use psqd_run::records::RunStateFile;
use std::io::{Read, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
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

pub use crate::progress::Progress;

fn unix_secs() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// The run's token: on a resume, the one in `RUN_DIR/token` (so actors that joined by hand with
/// it can join again), which must be readable by its owner only; otherwise, or when a resumed
/// run has none, a fresh one from the OS's secure random source. Reads and checks only; the
/// caller writes the file.
fn run_token(run_dir: &Path, resuming: bool) -> Result<String> {
    use std::os::unix::fs::PermissionsExt;
    let path = RunDir::new(run_dir).token();
    if resuming {
        match std::fs::metadata(&path) {
            Ok(meta) => {
                let mode = meta.permissions().mode() & 0o777;
                if mode & 0o077 != 0 {
                    bail!(
                        "{} is readable or writable by others (mode {mode:o}); the token must \
                         be the owner's alone: `chmod 600` it, or remove it to give the run a \
                         new token",
                        path.display()
                    );
                }
                let text = std::fs::read_to_string(&path)
                    .with_context(|| format!("reading {}", path.display()))?;
                let token = text.trim();
                if !psqd_core::secret::is_token(token) {
                    bail!(
                        "{} does not hold a token (hex digits); remove it to give the run a \
                         new one",
                        path.display()
                    );
                }
                return Ok(token.to_owned());
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        }
    }
    psqd_core::secret::random_token().context("drawing the run's token")
}

/// The run's TLS, read and checked before anything starts: the servers' identity and the CA
/// the run's own clients (children, probes) verify them with.
#[derive(Debug, Clone, Default)]
pub struct RunTls {
    pub server: Option<psqd_transport::tls::ServerTls>,
    pub client: Option<psqd_transport::tls::ClientTls>,
}

impl RunTls {
    pub fn read(cfg: &psqd_run::config::TlsConfig) -> Result<Self> {
        if !cfg.enabled() {
            return Ok(Self::default());
        }
        Ok(Self {
            server: Some(psqd_transport::tls::ServerTls::read(
                Path::new(&cfg.cert),
                Path::new(&cfg.key),
            )?),
            client: Some(psqd_transport::tls::ClientTls::read(Path::new(&cfg.ca))?),
        })
    }
}

/// The address this host's clients (children, `status --run-dir`, probes) dial for a server
/// bound to `addr`: loopback for a wildcard, which reaches nobody by name (and the run's
/// certificate covers loopback).
fn dial_addr(addr: SocketAddr) -> SocketAddr {
    match addr.ip() {
        std::net::IpAddr::V4(ip) if ip.is_unspecified() => {
            SocketAddr::from(([127, 0, 0, 1], addr.port()))
        }
        std::net::IpAddr::V6(ip) if ip.is_unspecified() => {
            SocketAddr::from((std::net::Ipv6Addr::LOCALHOST, addr.port()))
        }
        _ => addr,
    }
}

/// Paths in the config made absolute (from the working directory), so the run's children and a
/// later resume read the same files.
fn absolute_paths(cfg: &mut RunConfig) -> Result<()> {
    let f = &mut cfg.file;
    for p in [
        &mut f.tls.cert,
        &mut f.tls.key,
        &mut f.tls.ca,
        &mut f.actor_token_file,
    ] {
        if !p.is_empty() {
            *p = std::path::absolute(&*p)
                .with_context(|| format!("the path {p:?}"))?
                .display()
                .to_string();
        }
    }
    Ok(())
}

/// The arguments of a server's command that name files relative to this directory, made
/// absolute, so that a resumed run finds them from anywhere.
fn absolute_command(command: &mut [String]) -> Result<()> {
    for arg in command.iter_mut() {
        if arg.contains('/') && !arg.starts_with('-') && std::path::Path::new(arg).exists() {
            *arg = std::path::absolute(&*arg)
                .with_context(|| format!("the path {arg:?}"))?
                .display()
                .to_string();
        }
    }
    Ok(())
}

/// The outcome of `up`.
#[derive(Debug)]
pub struct UpOutcome {
    pub run_dir: PathBuf,
    /// The run reached `done` (false: it was stopped and can be resumed).
    pub completed: bool,
}

/// What `up` will do, decided before anything is written.
#[derive(Debug)]
struct Plan {
    cfg: RunConfig,
    /// The run directory; `None`: a fresh one under `runs/`, picked when it is claimed.
    dir: Option<PathBuf>,
    resumed: Option<RunStateFile>,
}

fn read_state(dir: &Path) -> Result<RunStateFile> {
    serde_json::from_slice(
        &std::fs::read(RunDir::new(dir).state())
            .with_context(|| format!("reading {}/run_state.json", dir.display()))?,
    )
    .context("run_state.json is corrupt")
}

/// The configuration `up` would run with these arguments, as the TOML it writes to the run
/// directory; starts and writes nothing.
pub fn resolved_config(args: &UpArgs) -> Result<String> {
    Ok(plan(args)?.cfg.to_toml())
}

/// Resolves the config (fresh run) or reads it back (resume); writes nothing.
/// Over gRPC, whether the learner's ingest budget has room for the run's actors: refused here,
/// before anything starts, rather than by the learner.
fn check_ingest_budget(cfg: &RunConfig) -> Result<()> {
    if cfg.file.transport != psqd_transport::TransportKind::Grpc {
        return Ok(());
    }
    let tcfg = psqd_transport::TransportConfig::of_run("check", cfg, cfg.file.transport)?;
    psqd_transport::grpc::check_ingest_budget(&tcfg)
        .context("the run's config; nothing was started or written")
}

fn plan(args: &UpArgs) -> Result<Plan> {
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
        let text = std::fs::read_to_string(RunDir::new(dir).config()).with_context(|| {
            format!("{} is not a run directory (no config.toml)", dir.display())
        })?;
        let mut cfg = RunConfig::from_toml(&text, &overrides)?;
        absolute_paths(&mut cfg)?;
        check_ingest_budget(&cfg)?;
        let state = read_state(dir)?;
        if state.phase == Phase::Done.name() {
            bail!("{}: {}", dir.display(), resume::ResumeError::Complete);
        }
        return Ok(Plan {
            cfg,
            dir: Some(dir.clone()),
            resumed: Some(state),
        });
    }
    let (text, origin) = match &args.config {
        Some(path) => (
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
            format!("in {}", path.display()),
        ),
        None => (String::new(), "in the embedded default".to_owned()),
    };
    let mut file = RunConfig::parse(&text, &overrides).with_context(|| origin.clone())?;
    if file.env_server.is_served() {
        absolute_command(&mut file.env_server.command)?;
        // What the server serves goes into the resolved config, so the learner sizes its nets
        // from it and every later connection is checked against it.
        let spec = psqd_actors::env::served::fetch_spec(&file.env_server)
            .with_context(|| format!("asking the env server what it serves ({origin})"))?;
        file.env_server.spec = Some(spec);
    }
    let mut cfg = RunConfig::validate(file).with_context(|| origin)?;
    absolute_paths(&mut cfg)?;
    check_ingest_budget(&cfg)?;
    if let Some(dir) = &args.run_dir {
        refuse_if_it_holds_a_run(dir)?;
    }
    Ok(Plan {
        cfg,
        dir: args.run_dir.clone(),
        resumed: None,
    })
}

fn refuse_if_it_holds_a_run(dir: &Path) -> Result<()> {
    if RunDir::new(dir).state().exists() {
        bail!(
            "{} already holds a run; use --resume {0} to continue it, or another --run-dir",
            dir.display()
        );
    }
    Ok(())
}

/// The run directory, locked (`flock` on `RUN_DIR/lock`) by this coordinator for as long as
/// the value lives; the kernel releases the lock however the process ends.
#[derive(Debug)]
struct OwnedRunDir {
    path: PathBuf,
    lock: std::fs::File,
}

impl OwnedRunDir {
    /// Creates the directory of a fresh run (a default one under `runs/` is never shared with
    /// another run, even one started in the same second), then locks it. A directory this
    /// creates is its owner's alone (mode 0700): checkpoints, the replay, the token and the
    /// logs are nobody else's to read. One that already existed keeps its mode.
    fn claim(plan: &Plan) -> Result<Self> {
        let path = match &plan.dir {
            Some(d) => {
                let created = !d.exists();
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
                if created {
                    make_private(d)?;
                }
                d.clone()
            }
            None => new_run_dir(Path::new("runs"), &plan.cfg.file.env, unix_secs())?,
        };
        let lock = lock_run_dir(&path)?;
        if plan.resumed.is_none() {
            // Under the lock: nobody has started a run here meanwhile.
            refuse_if_it_holds_a_run(&path)?;
        }
        Ok(Self { path, lock })
    }
}

/// Creates `base/<env>-<secs>` (or `…-<secs>-<k>` when that exists) and returns it; the
/// creation itself is the claim, so two runs never get the same directory.
fn new_run_dir(base: &Path, env: &str, secs: u64) -> Result<PathBuf> {
    std::fs::create_dir_all(base).with_context(|| format!("creating {}", base.display()))?;
    for k in 0..1000 {
        let name = match k {
            0 => format!("{env}-{secs}"),
            k => format!("{env}-{secs}-{k}"),
        };
        let dir = base.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => {
                make_private(&dir)?;
                return Ok(dir);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e).with_context(|| format!("creating {}", dir.display())),
        }
    }
    bail!("no free run directory name under {}", base.display())
}

/// Mode 0700 on the run directory `dir`.
fn make_private(dir: &Path) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("making {} private (mode 0700)", dir.display()))
}

/// Takes the run directory's lock, or says who holds it.
fn lock_run_dir(dir: &Path) -> Result<std::fs::File> {
    use std::os::fd::AsRawFd;
    let path = RunDir::new(dir).lock();
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let err = std::io::Error::last_os_error();
        if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
            let mut holder = String::new();
            let _ = f.read_to_string(&mut holder);
            let holder = match holder.trim() {
                "" => String::new(),
                pid => format!(" (pid {pid})"),
            };
            bail!(
                "{} is in use by another coordinator{holder}; nothing was changed. Wait for it to \
                 finish, or stop it (Ctrl-C) and then `coordinator up --resume {0}`",
                dir.display()
            );
        }
        return Err(err).with_context(|| format!("locking {}", path.display()));
    }
    Ok(f)
}

/// Writes this process's id into the held lock file, for the message a refused `up` prints
/// (the lock is the flock, not the content).
fn record_holder(lock: &mut std::fs::File) -> Result<()> {
    lock.set_len(0)?;
    lock.write_all(std::process::id().to_string().as_bytes())?;
    Ok(())
}

/// The checkpoints of a run as they are on disk, verified, newest first.
#[derive(Debug, Default)]
struct Survey {
    verified: Vec<Verified>,
    corrupt: Vec<(PathBuf, String)>,
}

/// Verifies every checkpoint under `root`; changes nothing.
fn survey_checkpoints(root: &Path) -> Result<Survey> {
    let mut out = Survey::default();
    for e in checkpoint::list(root)?.into_iter().rev() {
        match checkpoint::verify(&e.dir) {
            Ok(state) => match Phase::parse(&state.phase).filter(|p| p.is_training()) {
                Some(phase) => out.verified.push(Verified {
                    path: e.dir.display().to_string(),
                    phase,
                    complete: state.phase_complete,
                }),
                None => out.corrupt.push((
                    e.dir,
                    format!("it names no training phase ({:?})", state.phase),
                )),
            },
            Err(err) => out.corrupt.push((e.dir, err.to_string())),
        }
    }
    Ok(out)
}

/// Removes what crashed processes left that only this run's owner may remove: shared memory
/// of runs whose every process is dead, the temporaries of this directory's atomic writes and
/// of unfinished checkpoint writes, and (set aside, not deleted) the corrupt checkpoints.
fn clean_up_after_crashes(run_dir: &Path, survey: &Survey) -> Result<()> {
    let dead = psqd_transport::shm::remove_dead_runs();
    if !dead.removed.is_empty() {
        eprintln!(
            "psqd: removed the shared memory of {} run(s) whose processes are all dead: {}",
            dead.removed.len(),
            dead.removed.join(", ")
        );
    }
    for (run, why) in &dead.failed {
        tracing::warn!(run, why, "could not remove a dead run's shared memory");
    }
    let targets = RunDir::new(run_dir).replaced_whole();
    let targets: Vec<String> = targets
        .iter()
        .filter_map(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .collect();
    for e in std::fs::read_dir(run_dir)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if targets.iter().any(|t| durable::is_tmp_of(&name, t)) {
            tracing::warn!(file = name, "removing an unfinished write");
            std::fs::remove_file(e.path())?;
        }
    }
    let root = RunDir::new(run_dir).checkpoints();
    for path in checkpoint::recover(&root)?.removed {
        eprintln!(
            "psqd: removed {}, a checkpoint write that never finished",
            path.display()
        );
    }
    for (dir, why) in &survey.corrupt {
        let kept = checkpoint::quarantine(dir)?;
        eprintln!(
            "psqd: checkpoint {} is corrupt ({why}); set aside as {}",
            dir.display(),
            kept.display()
        );
    }
    Ok(())
}

/// Where this session starts, and what the run has done before it.
#[derive(Debug)]
struct Start {
    run_id: String,
    at: Continue,
    evals: Vec<EvalResult>,
    wall_before: f64,
}

/// Decides where a resumed run continues (or that it cannot), from its saved state and the
/// checkpoints that verify.
fn resume_start(state: &RunStateFile, survey: &Survey, n: usize) -> Result<Start> {
    let saved = Phase::parse(&state.phase)
        .with_context(|| format!("run_state.json names an unknown phase {:?}", state.phase))?;
    let at = resume::decide(
        saved,
        state.checkpoint.as_deref(),
        &survey.verified,
        survey.corrupt.len(),
        n,
    )?;
    // Evaluations of the phases this session does again are redone.
    let evals = state
        .evals
        .iter()
        .filter(|e| Phase::parse(&e.phase).is_some_and(|p| p.ordinal() < at.phase.ordinal()))
        .cloned()
        .collect();
    Ok(Start {
        run_id: state.run_id.clone(),
        at,
        evals,
        wall_before: state.wall_seconds_before,
    })
}

/// Runs `coordinator up` to completion (or until stopped).
pub fn up(args: UpArgs) -> Result<UpOutcome> {
    // 1. Everything that can be decided without writing.
    let plan = plan(&args)?;
    let cfg = plan.cfg.clone();
    let tls =
        RunTls::read(&cfg.file.tls).context("the run's [tls]; nothing was started or written")?;
    let given_token = match cfg.file.actor_token_file.as_str() {
        "" => None,
        path => {
            Some(psqd_core::secret::read_token_file(Path::new(path)).context("actor_token_file")?)
        }
    };
    // 2. The ports: one in use stops the start here, before anything is written.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(cfg.file.listen))
        .with_context(|| {
            format!(
                "cannot listen on {} (set --listen or listen = …); nothing was started or written",
                cfg.file.listen
            )
        })?;
    let metrics_listener = rt
        .block_on(tokio::net::TcpListener::bind(cfg.file.metrics_listen))
        .with_context(|| {
            format!(
                "cannot serve metrics on {} (set --metrics-listen or metrics_listen = …); nothing \
                 was started or written",
                cfg.file.metrics_listen
            )
        })?;
    if cfg.file.transport == psqd_transport::TransportKind::Grpc
        && cfg.file.learner_listen.port() != 0
    {
        // The learner binds it later; a taken port would only show as a learner that keeps
        // failing. (Released at once; a fixed port is the user's to keep free.)
        std::net::TcpListener::bind(cfg.file.learner_listen).with_context(|| {
            format!(
                "learner_listen {} is not free; nothing was started or written",
                cfg.file.learner_listen
            )
        })?;
    }
    let addr: SocketAddr = listener.local_addr()?;
    let metrics_addr: SocketAddr = metrics_listener.local_addr()?;
    // 3. The run directory, ours alone from here on.
    let owned = OwnedRunDir::claim(&plan)?;
    let run_dir = owned.path.clone();
    let ck_root = RunDir::new(&run_dir).checkpoints();
    // 4. Where the run continues; a resume that cannot continue changes nothing.
    let survey = survey_checkpoints(&ck_root)?;
    let start = match &plan.resumed {
        Some(_) => {
            // Read again under the lock: a coordinator that held it may have moved the run on.
            let state = read_state(&run_dir)?;
            resume_start(&state, &survey, cfg.n())
                .with_context(|| format!("cannot resume {}", run_dir.display()))?
        }
        None => Start {
            run_id: format!("r{}-{}", unix_secs(), std::process::id()),
            at: Continue {
                phase: Phase::Pretrain,
                phase_checkpoint: None,
                resume_checkpoint: None,
                note: None,
            },
            evals: Vec::new(),
            wall_before: 0.0,
        },
    };
    // 5. Clean up after crashes, then write the run's files.
    let token = match given_token {
        Some(t) => t,
        None => run_token(&run_dir, plan.resumed.is_some())?,
    };
    let control_token =
        psqd_core::secret::random_token().context("drawing the run's control token")?;
    let mut owned = owned;
    record_holder(&mut owned.lock)?;
    clean_up_after_crashes(&run_dir, &survey)?;
    if let Some(note) = &start.at.note {
        eprintln!("psqd: {note}");
    }
    if let Some(ck) = &start.at.resume_checkpoint {
        checkpoint::point_latest_at(&ck_root, Path::new(ck))?;
        tracing::info!(checkpoint = ck, phase = %start.at.phase, "resuming");
    }
    std::fs::create_dir_all(&ck_root).with_context(|| format!("creating {}", ck_root.display()))?;
    durable::write_atomic(&RunDir::new(&run_dir).config(), cfg.to_toml().as_bytes())
        .context("writing config.toml")?;
    // For actors joining by hand from other hosts; readable by the run's owner only.
    durable::write_atomic_with_mode(&RunDir::new(&run_dir).token(), token.as_bytes(), 0o600)
        .context("writing the run's token file")?;
    // For the operator (`StopRun`) and the learner; new each session, the owner's alone.
    durable::write_atomic_with_mode(
        &RunDir::new(&run_dir).control_token(),
        control_token.as_bytes(),
        0o600,
    )
    .context("writing the run's control token file")?;
    let run_id = start.run_id.clone();
    // Where this run answers, for `coordinator status --run-dir` (its port may be any free one).
    crate::status::write_endpoint(
        &run_dir,
        &run_id,
        dial_addr(addr),
        metrics_addr,
        tls.client.as_ref(),
    )
    .context("writing endpoint.json")?;
    // Marks the run alive to other coordinators' clean-up for as long as this process lives.
    let domain = match psqd_transport::shm::RunDomain::hold(&run_id) {
        Ok(d) => Some(d),
        Err(e) if cfg.file.transport == psqd_transport::TransportKind::Grpc => {
            tracing::warn!(error = %e, "no shared-memory domain for this run");
            None
        }
        Err(e) => return Err(e).context("joining the run's shared-memory domain"),
    };
    let result = run(Session {
        cfg: &cfg,
        args: &args,
        run_dir: &run_dir,
        run_id: &run_id,
        token,
        control_token,
        tls,
        start,
        rt: &rt,
        listener,
        addr,
        metrics_listener,
        metrics_addr,
    });
    if let Some(d) = domain
        && let Err(e) = d.release()
    {
        tracing::warn!(error = %e, "shared-memory cleanup");
    }
    let completed = result?;
    Ok(UpOutcome { run_dir, completed })
}

/// One session of a run, from the status API to the results.
struct Session<'a> {
    cfg: &'a RunConfig,
    args: &'a UpArgs,
    run_dir: &'a Path,
    run_id: &'a str,
    token: String,
    control_token: String,
    tls: RunTls,
    start: Start,
    rt: &'a tokio::runtime::Runtime,
    listener: tokio::net::TcpListener,
    addr: SocketAddr,
    metrics_listener: tokio::net::TcpListener,
    metrics_addr: SocketAddr,
}

/// Runs the session: returns whether the run completed (false: stopped, resumable).
fn run(ses: Session<'_>) -> Result<bool> {
    let Session {
        cfg,
        args,
        run_dir,
        run_id,
        token,
        control_token,
        tls,
        start,
        rt,
        listener,
        addr,
        metrics_listener,
        metrics_addr,
    } = ses;
    let start_state = RunState {
        phase: start.at.phase,
        awaiting_checkpoint: false,
    };
    let wall_before = start.wall_before;
    // The slots this coordinator spawns actors for take only the processes it starts.
    let tickets = Arc::new(crate::tickets::SpawnTickets::default());
    // Reserved before the API serves: no one takes a spawned slot before its actor starts.
    tickets
        .reserve(0..cfg.file.actors as u32)
        .context("drawing the spawned slots' tickets")?;
    let hub = Arc::new(
        Hub::new(
            run_id.to_owned(),
            token,
            cfg.clone(),
            run_dir.to_owned(),
            start_state,
        )
        .with_control_token(control_token)
        .with_spawn_tickets(tickets.clone()),
    );
    hub.start_session(start.at.resume_checkpoint.clone(), &start.evals);
    // The Prometheus endpoint; it ends with the runtime.
    rt.spawn(crate::prometheus::serve(hub.clone(), metrics_listener));

    // The status API and control plane.
    let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
    let server = {
        let svc = CoordinatorService::new(hub.clone());
        let max_actors = cfg.file.limits.max_actors;
        let mut builder = psqd_transport::serve::limited_server(tls.server.as_ref())?;
        rt.spawn(async move {
            // Requests to the coordinator are small: 1 MiB is far above any of them.
            let router =
                builder.add_service(CoordinatorServer::new(svc).max_decoding_message_size(1 << 20));
            let (router, _health) = psqd_transport::add_health_and_reflection(
                router,
                &[psqd_proto::COORDINATOR_SERVICE],
            )
            .await?;
            router
                .serve_with_incoming_shutdown(
                    psqd_transport::serve::admit(
                        tokio_stream::wrappers::TcpListenerStream::new(listener),
                        psqd_transport::serve::Admission::for_actors(max_actors),
                    ),
                    async {
                        let _ = shutdown_rx.await;
                    },
                )
                .await
                .context("the coordinator's gRPC server failed")
        })
    };
    tracing::info!(run_id, run_dir = %run_dir.display(), %addr, "coordinator up");
    eprintln!(
        "psqd: run {run_id} in {}; status API on {addr}",
        run_dir.display()
    );
    eprintln!("psqd: metrics on http://{metrics_addr}/metrics");

    let supervision = &cfg.file.supervision;
    let sup = Supervisor::new(SpawnSpec {
        bin_dir: default_bin_dir()?,
        coordinator: dial_addr(addr).to_string(),
        run_id: run_id.to_owned(),
        tickets,
        run_dir: run_dir.to_owned(),
        tls_ca: tls.client.as_ref().map(|c| c.path().to_owned()),
        insecure: cfg.file.insecure,
        max_restarts: supervision.max_restarts,
        backoff: Duration::from_millis(supervision.backoff_ms),
        stable_after: Duration::from_secs(supervision.stable_after_s),
    })?;
    let started = Instant::now();
    let live = crate::live::run(crate::live::LiveSession {
        cfg,
        run_dir,
        run_id,
        hub: hub.clone(),
        sup,
        progress: args.progress.resolve(),
        evals: start.evals,
        phase_checkpoint: start.at.phase_checkpoint.clone(),
        wall_before,
        started,
    });
    let _ = shutdown_tx.send(());
    let _ = rt.block_on(server);
    let evals = live.evals;
    let completed = live.result?;
    let wall = wall_before + started.elapsed().as_secs_f64();
    report::write_results(run_dir, cfg, run_id, wall, &evals, completed)?;
    if completed {
        // The results are on disk; a figure that cannot be drawn is said, never fatal.
        psqd_analysis::plots::draw_and_report(run_dir, run_dir);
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
    Ok(completed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_started_in_the_same_second_get_their_own_directories() {
        let base = std::env::temp_dir().join(format!("psqd-rundirs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let a = new_run_dir(&base, "point-nav", 1700000000).unwrap();
        let b = new_run_dir(&base, "point-nav", 1700000000).unwrap();
        assert_ne!(a, b);
        assert_eq!(a, base.join("point-nav-1700000000"));
        assert_eq!(b, base.join("point-nav-1700000000-1"));
        use std::os::unix::fs::PermissionsExt;
        for d in [&a, &b] {
            let mode = std::fs::metadata(d).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o700, "{}: {mode:o}", d.display());
        }
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn a_locked_run_directory_is_refused_with_its_holder() {
        let dir = std::env::temp_dir().join(format!("psqd-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut held = lock_run_dir(&dir).unwrap();
        record_holder(&mut held).unwrap();
        // flock locks belong to the open file: a second open, even in this process, is refused.
        let err = lock_run_dir(&dir).unwrap_err().to_string();
        assert!(
            err.contains("in use by another coordinator")
                && err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(held);
        lock_run_dir(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A fresh run draws a new token; a resume keeps the one its directory holds, if that file
    /// is the owner's alone and holds a token, and refuses otherwise without changing it.
    #[test]
    fn a_resumed_run_keeps_its_token_only_from_a_private_file() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("psqd-token-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fresh = run_token(&dir, false).unwrap();
        assert!(psqd_core::secret::is_token(&fresh) && fresh.len() == 64);
        assert_eq!(
            run_token(&dir, true).unwrap().len(),
            64,
            "no file yet: a new one"
        );
        let path = dir.join("token");
        durable::write_atomic_with_mode(&path, fresh.as_bytes(), 0o600).unwrap();
        assert_eq!(run_token(&dir, true).unwrap(), fresh);
        assert_ne!(
            run_token(&dir, false).unwrap(),
            fresh,
            "a fresh run never reuses it"
        );
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let err = run_token(&dir, true).unwrap_err().to_string();
        assert!(
            err.contains("mode 644") && err.contains("chmod 600"),
            "{err}"
        );
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            fresh,
            "left as it was"
        );
        durable::write_atomic_with_mode(&path, b"not a token\n", 0o600).unwrap();
        let err = run_token(&dir, true).unwrap_err().to_string();
        assert!(err.contains("does not hold a token"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
