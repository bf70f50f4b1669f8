//! The live part of a `coordinator up` session: one event loop over one channel. Child deaths
//! and restarts (a watcher over the supervisor), the learner's reports and operators' stops
//! (the hub's gRPC service), evaluation results (an evaluation thread), the first SIGINT or
//! SIGTERM (a signal pipe) and a periodic tick all arrive as [`RunEvent`]s; each is handled by
//! a small function. Which phase comes next is [`phase::next`](crate::phase::next), how the
//! session stops is [`stop::step`](crate::stop::step), when a child counts as stalled is
//! [`health::Watch`]: pure rules, fed from here. Because evaluation runs on its own thread,
//! supervision, stall detection and Ctrl-C work during an evaluation too.

use crate::health::Watch;
use crate::hub::{Hub, HubNote};
use crate::phase::{Decision, Event, PhaseBudgets, next};
use crate::progress::{Display, Progress};
use crate::stop::{INTERRUPTED, Observed, StopAction, StopEvent, StopStage, step};
use crate::supervisor::{ChildEvent, Role, Supervisor};
use anyhow::{Context, Result, bail};
use psqd_analysis::eval::{EvalResult, Evaluation, evaluate};
use psqd_analysis::report;
use psqd_core::durable;
use psqd_core::export::PolicyExport;
use psqd_learner::checkpoint;
use psqd_proto::v1 as pb;
use psqd_run::Phase;
use psqd_run::RunConfig;
use psqd_run::RunDir;
use psqd_run::metrics::MetricsLog;
use psqd_run::records::RunStateFile;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// How often the loop ticks (supervision, stall checks, the stop sequence) and the supervisor
/// is polled for dead children.
const TICK: Duration = Duration::from_millis(50);

/// Everything the live loop reacts to.
#[derive(Debug)]
pub enum RunEvent {
    /// A child died or was started again (the supervisor's watcher).
    ChildExited(ChildEvent),
    /// The supervisor gave up on a child that keeps dying: the run fails.
    GaveUp(anyhow::Error),
    /// The learner's latest heartbeat report.
    Report(Box<pb::LearnerReport>),
    /// The evaluation of a phase finished (or failed).
    EvalDone(Box<EvalDone>),
    /// Someone asked the run to stop.
    Signal(StopCause),
    /// Time passed.
    Tick,
}

/// Who asked the run to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopCause {
    /// The first SIGINT or SIGTERM (a second one exits at once, in the signal handler).
    Interrupt,
    /// `StopRun` over gRPC.
    Operator,
}

/// What an evaluation thread hands back.
#[derive(Debug)]
pub struct EvalDone {
    pub phase: Phase,
    pub seconds: f64,
    pub outcome: Result<Evaluated>,
}

/// An evaluation and the portable policy of the agent it evaluated, not yet written.
#[derive(Debug)]
pub struct Evaluated {
    pub evaluation: Evaluation,
    pub policy: PolicyExport,
}

/// What the live loop starts from.
#[derive(Debug)]
pub struct LiveSession<'a> {
    pub cfg: &'a RunConfig,
    pub run_dir: &'a Path,
    pub run_id: &'a str,
    pub hub: Arc<Hub>,
    pub sup: Supervisor,
    pub progress: Progress,
    /// Evaluations of the run so far (before a resume point).
    pub evals: Vec<EvalResult>,
    /// The checkpoint that ended the phase before the current one.
    pub phase_checkpoint: Option<String>,
    /// Wall time of the run's earlier sessions.
    pub wall_before: f64,
    /// When this session started.
    pub started: Instant,
}

/// What a finished session leaves for its results.
#[derive(Debug)]
pub struct LiveOutcome {
    /// Whether the run completed (false: stopped, resumable) or why it failed.
    pub result: Result<bool>,
    pub evals: Vec<EvalResult>,
}

/// Starts the session's children and runs the loop until the session is over; then drains
/// the children, whatever the outcome.
pub fn run(ses: LiveSession<'_>) -> LiveOutcome {
    let (tx, rx) = channel();
    let sup = Arc::new(Mutex::new(ses.sup));
    let mut live = Live::new(
        ses.cfg,
        ses.run_dir,
        ses.run_id,
        ses.hub.clone(),
        sup.clone(),
        ses.progress,
        tx.clone(),
    );
    live.evals = ses.evals;
    live.phase_checkpoint = ses.phase_checkpoint;
    live.wall_before = ses.wall_before;
    live.started = ses.started;
    let watcher_done = Arc::new(AtomicBool::new(false));
    let result = (|| {
        signals::install(tx.clone())?;
        live.open_metrics()?;
        {
            let mut s = lock(&sup);
            s.start(Role::Learner)?;
            for id in 0..ses.cfg.file.actors as u32 {
                s.start(Role::Actor(id))?;
            }
        }
        let events = tx.clone();
        ses.hub.listen(move |note| {
            let _ = events.send(match note {
                HubNote::LearnerReport(r) => RunEvent::Report(r),
                HubNote::StopRequested => RunEvent::Signal(StopCause::Operator),
            });
        });
        // A `StopRun` that came before the listener (the API serves from before the children
        // start) is not lost.
        if ses.hub.stop_requested() {
            let _ = tx.send(RunEvent::Signal(StopCause::Operator));
        }
        spawn_ticker(tx.clone())?;
        spawn_watcher(
            sup.clone(),
            ses.hub.clone(),
            tx.clone(),
            watcher_done.clone(),
        )?;
        live.save_state(live.hub.run_state().phase)?;
        live.begin()?;
        live.run_loop(&rx)
    })();
    live.display.finish();
    // Drain: children were told to stop (or the run failed); give them a moment, then make sure.
    ses.hub.stop_learner();
    watcher_done.store(true, Ordering::SeqCst);
    lock(&sup).shutdown(Duration::from_secs(5));
    LiveOutcome {
        result,
        evals: live.evals,
    }
}

fn lock(sup: &Mutex<Supervisor>) -> MutexGuard<'_, Supervisor> {
    sup.lock().unwrap_or_else(|p| p.into_inner())
}

/// Sends a [`RunEvent::Tick`] every [`TICK`] until the loop is gone.
fn spawn_ticker(tx: Sender<RunEvent>) -> Result<()> {
    std::thread::Builder::new()
        .name("tick".into())
        .spawn(move || {
            while tx.send(RunEvent::Tick).is_ok() {
                std::thread::sleep(TICK);
            }
        })
        .context("starting the tick thread")?;
    Ok(())
}

/// Polls the supervisor for dead children (it restarts them after their backoff, none while
/// the run is stopping) and sends what happened, until `done` or the loop is gone.
fn spawn_watcher(
    sup: Arc<Mutex<Supervisor>>,
    hub: Arc<Hub>,
    tx: Sender<RunEvent>,
    done: Arc<AtomicBool>,
) -> Result<()> {
    std::thread::Builder::new()
        .name("supervise".into())
        .spawn(move || {
            while !done.load(Ordering::SeqCst) {
                let polled = lock(&sup).poll(hub.stopping());
                match polled {
                    Ok(events) => {
                        for e in events {
                            if tx.send(RunEvent::ChildExited(e)).is_err() {
                                return;
                            }
                        }
                    }
                    Err(e) => {
                        let _ = tx.send(RunEvent::GaveUp(e));
                        return;
                    }
                }
                std::thread::sleep(TICK);
            }
        })
        .context("starting the supervision thread")?;
    Ok(())
}

/// The loop's state: what the session knows beyond the hub.
struct Live<'a> {
    cfg: &'a RunConfig,
    run_dir: &'a Path,
    run_id: &'a str,
    hub: Arc<Hub>,
    sup: Arc<Mutex<Supervisor>>,
    watch: Watch,
    budgets: PhaseBudgets,
    progress: Progress,
    display: Display,
    metrics: Option<MetricsLog>,
    /// For the evaluation threads' results.
    tx: Sender<RunEvent>,
    stage: StopStage,
    /// How long the drain waits for the actors.
    grace: Duration,
    evals: Vec<EvalResult>,
    phase_checkpoint: Option<String>,
    wall_before: f64,
    started: Instant,
    /// When the last metrics line was written; a phase's first one is written as it starts,
    /// so `metrics.jsonl` has each phase's env steps to the second (report.md's "Phases").
    last_line: Option<Instant>,
    phase_started: Instant,
    /// The phase whose evaluation runs now.
    evaluating: Option<Phase>,
}

impl<'a> Live<'a> {
    fn new(
        cfg: &'a RunConfig,
        run_dir: &'a Path,
        run_id: &'a str,
        hub: Arc<Hub>,
        sup: Arc<Mutex<Supervisor>>,
        progress: Progress,
        tx: Sender<RunEvent>,
    ) -> Self {
        let supervision = &cfg.file.supervision;
        let b = &cfg.file.budgets;
        let timeout = Duration::from_millis(supervision.heartbeat_timeout_ms);
        Self {
            cfg,
            run_dir,
            run_id,
            hub,
            sup,
            watch: Watch::new(timeout),
            budgets: PhaseBudgets {
                subtasks: cfg.n(),
                pretrain_env_steps: b.pretrain_env_steps,
                adapt_steps: if b.adapt_offline {
                    b.adapt_gradient_steps
                } else {
                    b.adapt_env_steps
                },
                adapt_offline: b.adapt_offline,
            },
            progress,
            display: Display::new(progress),
            metrics: None,
            tx,
            stage: StopStage::Running,
            grace: timeout.max(Duration::from_secs(5)),
            evals: Vec::new(),
            phase_checkpoint: None,
            wall_before: 0.0,
            started: Instant::now(),
            last_line: None,
            phase_started: Instant::now(),
            evaluating: None,
        }
    }

    fn open_metrics(&mut self) -> Result<()> {
        self.metrics = Some(
            MetricsLog::open(&RunDir::new(self.run_dir).metrics())
                .context("opening metrics.jsonl")?,
        );
        Ok(())
    }

    /// Writes `run_state.json`: the run continues in `phase`.
    fn save_state(&self, phase: Phase) -> Result<()> {
        let st = RunStateFile {
            run_id: self.run_id.to_owned(),
            phase: phase.name(),
            checkpoint: self.phase_checkpoint.clone(),
            evals: self.evals.clone(),
            wall_seconds_before: self.wall_before + self.started.elapsed().as_secs_f64(),
        };
        let bytes = serde_json::to_vec_pretty(&st).context("encoding run_state.json")?;
        durable::write_atomic(&RunDir::new(self.run_dir).state(), &bytes)
            .context("writing run_state.json")
    }

    /// A session that starts in an evaluation phase (a resume) evaluates at once.
    fn begin(&mut self) -> Result<()> {
        let phase = self.hub.run_state().phase;
        if phase.is_eval() {
            self.start_eval(phase)?;
        }
        Ok(())
    }

    /// Handles events until the session is over; returns whether the run completed.
    fn run_loop(&mut self, rx: &Receiver<RunEvent>) -> Result<bool> {
        loop {
            let event = rx.recv().context("the live loop's channel closed")?;
            match event {
                RunEvent::ChildExited(e) => self.on_child(e),
                RunEvent::GaveUp(e) => return Err(e),
                RunEvent::Report(r) => self.on_report(&r)?,
                RunEvent::EvalDone(done) => self.on_eval_done(*done)?,
                RunEvent::Signal(cause) => self.on_stop_asked(cause),
                RunEvent::Tick => self.on_tick()?,
            }
            if let Some(completed) = self.stage.outcome() {
                return Ok(completed);
            }
        }
    }

    fn on_child(&mut self, e: ChildEvent) {
        match e {
            ChildEvent::Died { role, status } => {
                if let Role::Actor(id) = role {
                    self.hub.actor_gone(id);
                }
                tracing::warn!(%role, status, "child died");
            }
            ChildEvent::Restarted {
                role: Role::Actor(id),
                restarts,
                pid,
            } => {
                self.hub.actor_restarted(id, restarts);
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

    /// Feeds the phase machine what the learner reported (while the run goes on as usual).
    fn on_report(&mut self, r: &pb::LearnerReport) -> Result<()> {
        if let Some(err) = &r.error {
            tracing::error!(error = err, "the learner reported a failure");
        }
        if !self.stage.running() {
            return Ok(());
        }
        let state = self.hub.run_state();
        let mut events = Vec::new();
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
        self.feed(&events)
    }

    /// Runs the phase machine over `events` and carries out its decisions.
    fn feed(&mut self, events: &[Event]) -> Result<()> {
        for e in events {
            let (ns, decision) = next(self.hub.run_state(), e, &self.budgets);
            self.hub.set_phase(ns);
            match decision {
                Decision::Continue => {}
                Decision::Checkpoint(p) => {
                    tracing::info!(phase = %p, "phase budget spent; checkpointing")
                }
                Decision::Enter(p) => self.enter(p, e)?,
                Decision::Finish => {
                    self.save_state(Phase::Done)?;
                    self.apply_stop(StopEvent::Finished {
                        now: Instant::now(),
                    })?;
                }
            }
        }
        Ok(())
    }

    /// Phase `p` starts (after `cause`): saved for a resume, said, evaluated if it evaluates.
    fn enter(&mut self, p: Phase, cause: &Event) -> Result<()> {
        if let Event::CheckpointWritten { .. } = cause {
            self.phase_checkpoint = self.hub.adopt_phase_checkpoint();
        }
        tracing::info!(phase = %p, seconds = self.phase_started.elapsed().as_secs_f64(), "phase started");
        self.phase_started = Instant::now();
        self.save_state(p)?;
        self.metrics_line();
        if p.is_eval() {
            self.start_eval(p)?;
        }
        Ok(())
    }

    /// Starts evaluating `phase` on a thread of its own; its result comes back as
    /// [`RunEvent::EvalDone`].
    fn start_eval(&mut self, phase: Phase) -> Result<()> {
        let ck = self
            .phase_checkpoint
            .clone()
            .context("an evaluation needs the checkpoint of the phase before it")?;
        if self.progress == Progress::Terminal {
            self.display.update(&self.hub.status(), None);
        }
        let cfg = self.cfg.clone();
        let tx = self.tx.clone();
        self.evaluating = Some(phase);
        std::thread::Builder::new()
            .name(format!("eval {phase}"))
            .spawn(move || {
                let t0 = Instant::now();
                let outcome = evaluate_phase(&cfg, Path::new(&ck), phase);
                let done = EvalDone {
                    phase,
                    seconds: t0.elapsed().as_secs_f64(),
                    outcome,
                };
                // A session that stopped meanwhile has gone: the result is not needed.
                let _ = tx.send(RunEvent::EvalDone(Box::new(done)));
            })
            .context("starting the evaluation thread")?;
        Ok(())
    }

    /// An evaluation finished: written, recorded, said, and the phase machine moves on. One
    /// that finishes after a stop was asked for is dropped (a resume evaluates again).
    fn on_eval_done(&mut self, done: EvalDone) -> Result<()> {
        if self.evaluating != Some(done.phase) {
            return Ok(());
        }
        self.evaluating = None;
        if !self.stage.running() || self.hub.run_state().phase != done.phase {
            tracing::info!(phase = %done.phase, "an evaluation finished after the stop; dropped");
            return Ok(());
        }
        let Evaluated { evaluation, policy } = done.outcome?;
        let phase = done.phase;
        let name = phase.name();
        psqd_analysis::eval::write_records(self.run_dir, &name, &evaluation.episodes)?;
        psqd_analysis::export::write(&policy, &RunDir::new(self.run_dir).policy(phase))?;
        let result = evaluation.result;
        tracing::info!(phase = %phase, level = result.level, episodes = result.episodes, violation_episodes = result.violation_episodes, seconds = done.seconds, "evaluated");
        // Into the status first, then said: whoever acts on the line (a person, a test) finds
        // the result in the status API and the metrics.
        self.hub.record_eval(result.clone());
        self.display.message(&report::eval_line(&result));
        self.evals.retain(|e| e.phase != result.phase);
        self.evals.push(result);
        self.feed(&[Event::EvalFinished { phase }])
    }

    fn on_stop_asked(&mut self, cause: StopCause) {
        tracing::info!(?cause, "stop asked for");
        // Nothing in the first steps of a stop can fail.
        let _ = self.apply_stop(StopEvent::Asked);
    }

    /// Supervision (stalled children are killed; the supervisor restarts them), the stop
    /// sequence, and the once-a-second metrics and progress line.
    fn on_tick(&mut self) -> Result<()> {
        if self.stage.supervising() {
            let running = lock(&self.sup).running();
            for (role, why) in stalled_children(&self.hub, &running, &mut self.watch) {
                lock(&self.sup).kill(role, why);
            }
        }
        if self.stage.running() {
            if self
                .last_line
                .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
            {
                self.metrics_line();
            }
            return Ok(());
        }
        let observed = Observed {
            now: Instant::now(),
            training: self.hub.run_state().phase.is_training(),
            interrupted_written: self.hub.checkpoint_reported().as_deref() == Some(INTERRUPTED),
            actors_gone: !lock(&self.sup).actors_running() && !self.hub.actors_live(),
        };
        self.apply_stop(StopEvent::Tick(observed))
    }

    /// Steps the stop machine and carries out its action.
    fn apply_stop(&mut self, event: StopEvent) -> Result<()> {
        let (stage, action) = step(self.stage, event, self.grace);
        self.stage = stage;
        match action {
            None => {}
            Some(StopAction::Announce) => self.display.message(
                "psqd: stopping — writing a checkpoint first (a second Ctrl-C exits at once, \
                 keeping the last complete checkpoint)",
            ),
            Some(StopAction::RequestCheckpoint) => self.hub.request_checkpoint(INTERRUPTED),
            Some(StopAction::SaveAndStopActors) => {
                if let Some(phase) = self.evaluating.take() {
                    tracing::info!(%phase, "abandoning the evaluation in flight; a resume runs it again");
                }
                self.save_state(self.hub.run_state().phase)?;
                self.hub.stop_actors();
            }
            Some(StopAction::StopActors) => self.hub.stop_actors(),
            Some(StopAction::StopLearner) => self.hub.stop_learner(),
        }
        Ok(())
    }

    /// One status line into `metrics.jsonl`, and the progress display.
    fn metrics_line(&mut self) {
        self.last_line = Some(Instant::now());
        let status = self.hub.status();
        if let Some(m) = &mut self.metrics {
            m.append(&psqd_run::metrics::status_json(&status).to_string());
        }
        self.display
            .update(&status, self.hub.phase_progress().as_ref());
    }
}

/// Evaluates the agent of `phase` from the checkpoint `ck` of the phase before it.
fn evaluate_phase(cfg: &RunConfig, ck: &Path, phase: Phase) -> Result<Evaluated> {
    let n = cfg.n();
    let level = phase.level(n);
    let weights = checkpoint::read_weights(ck)?;
    let evaluation = evaluate(cfg, &weights, level, &phase.name())?;
    let Some(trained) = phase.trained_before(n) else {
        bail!("{phase} is not an evaluation phase");
    };
    let policy = psqd_analysis::export::policy_of(cfg, &weights, level, &trained.name())?;
    Ok(Evaluated { evaluation, policy })
}

/// The running children that have made no progress for too long, with why.
fn stalled_children(
    hub: &Hub,
    running: &[(Role, u32, Instant)],
    watch: &mut Watch,
) -> Vec<(Role, String)> {
    let now = Instant::now();
    let mut out = Vec::new();
    // The learner first: the actors are judged by how it is doing.
    match running.iter().find(|(role, ..)| *role == Role::Learner) {
        Some(&(role, pid, spawned)) => {
            if let Some(why) = watch.judge_learner(now, spawned, hub.seen_learner(pid)) {
                out.push((role, why));
            }
        }
        None => watch.learner_gone(),
    }
    for &(role, pid, spawned) in running {
        if let Role::Actor(id) = role
            && let Some(why) = watch.judge_actor(now, spawned, hub.seen_actor(id, pid))
        {
            out.push((role, why));
        }
    }
    out
}

/// SIGINT and SIGTERM: the first is passed to the live loop (through a pipe, the one thing a
/// handler may safely do), a second exits at once.
mod signals {
    use super::*;

    /// Signals received so far.
    static SIGNALS: AtomicUsize = AtomicUsize::new(0);
    /// The write end of the pipe the handler wakes the loop through (-1: none yet).
    static WAKE: AtomicI32 = AtomicI32::new(-1);

    extern "C" fn on_signal(_: libc::c_int) {
        if SIGNALS.fetch_add(1, Ordering::SeqCst) == 0 {
            let fd = WAKE.load(Ordering::SeqCst);
            if fd >= 0 {
                let byte = 1u8;
                // SAFETY: write(2) is async-signal-safe; one byte from the stack.
                unsafe { libc::write(fd, (&raw const byte).cast(), 1) };
            }
            return;
        }
        // The user wants out now, whatever the coordinator is waiting for. The children die
        // with it (PR_SET_PDEATHSIG); every checkpoint on disk is complete or not there at all
        // (`checkpoint::write`), so the last good one stays, and the next start removes the
        // shared memory left behind.
        const MSG: &[u8] = b"\npsqd: second signal: exiting now; the last complete checkpoint \
stays (continue with `coordinator up --resume RUN_DIR`)\n";
        // SAFETY: write(2) and _exit(2) are async-signal-safe; MSG is a static buffer.
        unsafe {
            libc::write(2, MSG.as_ptr().cast(), MSG.len());
            libc::_exit(130);
        }
    }

    /// Installs the handlers; the first signal arrives on `tx` as [`RunEvent::Signal`].
    pub fn install(tx: Sender<RunEvent>) -> Result<()> {
        let mut fds = [0 as libc::c_int; 2];
        // SAFETY: pipe2 fills the two descriptors of the array it is given.
        if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
            return Err(std::io::Error::last_os_error()).context("a pipe for signals");
        }
        let [read_end, write_end] = fds;
        WAKE.store(write_end, Ordering::SeqCst);
        std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                let mut byte = 0u8;
                loop {
                    // SAFETY: a read into one byte on the stack from a descriptor we own.
                    let got = unsafe { libc::read(read_end, (&raw mut byte).cast(), 1) };
                    if got == 1 {
                        if tx.send(RunEvent::Signal(StopCause::Interrupt)).is_err() {
                            return;
                        }
                    } else if got < 0
                        && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted
                    {
                        continue;
                    } else {
                        return;
                    }
                }
            })
            .context("starting the signal thread")?;
        // SAFETY: the handler only touches atomics and calls async-signal-safe functions.
        unsafe {
            libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
            libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        }
        Ok(())
    }
}
