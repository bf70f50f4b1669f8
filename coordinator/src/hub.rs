//! The coordinator's shared view of the run: what the phase machine decided, what actors and
//! the learner last reported, and the controls each of them gets back. The gRPC handlers and
//! the live loop both go through its methods, which say what happens (`record_eval`,
//! `request_stop`, `set_phase`, …); the state itself is private, plain data behind one mutex,
//! with no I/O, so it is tested without processes. What the live loop must act on (a learner
//! report, a stop request) is also passed to the listener set with [`Hub::listen`].

use crate::phase::RunState;
use crate::tickets::SpawnTickets;
use psqd_core::credential::Credentials;
use psqd_core::secret::Secret;
use psqd_proto::v1 as pb;
use psqd_run::Phase;
use psqd_run::RunConfig;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One actor as the coordinator knows it.
#[derive(Debug, Clone)]
pub struct ActorEntry {
    pub pid: u32,
    pub host: String,
    pub env_steps: u64,
    pub episodes: u64,
    pub weights_version: u64,
    pub restarts: u32,
    pub last_seen: Instant,
    /// Env steps of this actor process before its latest restart (its counter starts at 0 again).
    pub steps_before_restart: u64,
    /// The acting loop's pass counter as last reported, and when it last moved or reported
    /// waiting for the learner (`None` until then: the process is still starting), and when the
    /// latest heartbeat came: what stall detection judges.
    pub progress: u64,
    pub progress_at: Option<Instant>,
    pub heartbeat_at: Option<Instant>,
    /// Mean return per subtask of the training episodes in the latest report that had any.
    pub recent_returns: Vec<f64>,
    /// The actor last said it waits for the learner to take its batch (backpressure).
    pub waiting_on_learner: bool,
    /// The process holding the slot is known to be gone (its supervisor saw it die), so a
    /// successor may take the slot before the heartbeat timeout.
    pub gone: bool,
    /// The credential of the slot's latest registration: its heartbeats, its `finished` and
    /// its streams to the learner are taken with it only, and it alone takes the live slot
    /// again.
    pub credential: Secret,
}

/// The learner as the coordinator knows it.
#[derive(Debug, Clone)]
pub struct LearnerEntry {
    pub pid: u32,
    pub listen_addr: String,
    pub last_seen: Instant,
    pub report: pb::LearnerReport,
    /// When the training loop's pass counter (`report.progress`) last moved (`None` until it
    /// first did: the process is still starting), and when the latest heartbeat came.
    pub progress_at: Option<Instant>,
    pub heartbeat_at: Option<Instant>,
}

impl LearnerEntry {
    /// A learner process that just registered.
    pub fn registered(pid: u32, now: Instant) -> Self {
        Self {
            pid,
            listen_addr: String::new(),
            last_seen: now,
            report: pb::LearnerReport::default(),
            progress_at: None,
            heartbeat_at: None,
        }
    }
}

/// Everything that changes during a run; only the hub's methods touch it.
#[derive(Debug)]
struct HubState {
    run: RunState,
    actors: BTreeMap<u32, ActorEntry>,
    learner: Option<LearnerEntry>,
    /// Checkpoint a (re)started learner resumes from.
    resume_checkpoint: Option<String>,
    last_checkpoint: Option<pb::CheckpointInfo>,
    /// Mean return per subtask in the latest evaluation.
    eval_returns: Vec<Option<f64>>,
    /// Every evaluation of the run so far (this session's and those before a resume).
    evals: Vec<psqd_analysis::eval::EvalResult>,
    /// Actors are told to stop (the run is over or drained).
    stop: bool,
    /// The learner is told to stop (after the actors are gone, so it receives all they sent).
    stop_learner: bool,
    /// A user asked to stop (StopRun): checkpoint, then stop.
    stop_requested: bool,
    /// Checkpoint to write now under this tag, outside the phase machine (an interrupted run).
    checkpoint_tag: Option<String>,
    /// Highest weights version seen, so a restarted learner continues above it.
    max_weights_version: u64,
    /// Learner processes that registered in this session, each counted once.
    learners_joined: u32,
    /// Batches refused by earlier learner processes of this run (each counts from 0), and the
    /// reason of the latest refusal.
    rejected_before: u64,
    last_rejection: Option<String>,
    env_rate: Rate,
    /// The epoch of the last credential issued (each registration takes the next).
    credential_epoch: u64,
}

/// What the hub tells its listener (the live loop) as it happens.
#[derive(Debug, Clone, PartialEq)]
pub enum HubNote {
    /// The learner sent this heartbeat report.
    LearnerReport(Box<pb::LearnerReport>),
    /// An operator asked the run to stop (`StopRun`).
    StopRequested,
}

/// Who hears the hub's notes.
type Listener = Box<dyn Fn(HubNote) + Send + Sync>;

/// What a registering learner is told besides its control.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerJoin {
    pub control: pb::LearnerControl,
    /// The checkpoint it resumes from.
    pub resume_checkpoint: Option<String>,
    /// The lowest weights version it may publish (above anything its predecessor published).
    pub min_weights_version: u64,
    /// Learner processes that registered before this one in this session.
    pub learners_before: u32,
}

/// A copy of what the metrics endpoint shows beyond the status.
#[derive(Debug, Clone, Default)]
pub struct HubView {
    pub learner_report: Option<pb::LearnerReport>,
    pub actors: BTreeMap<u32, ActorEntry>,
    pub evals: Vec<psqd_analysis::eval::EvalResult>,
}

/// Env steps per second from cumulative counts.
#[derive(Debug, Default)]
struct Rate {
    samples: std::collections::VecDeque<(Instant, u64)>,
}

impl Rate {
    fn push(&mut self, total: u64) {
        let now = Instant::now();
        self.samples.push_back((now, total));
        while self
            .samples
            .front()
            .is_some_and(|(t, _)| now.duration_since(*t) > Duration::from_secs(5))
        {
            self.samples.pop_front();
        }
    }

    fn per_sec(&self) -> f64 {
        match (self.samples.front(), self.samples.back()) {
            (Some((t0, a)), Some((t1, b))) if t1 > t0 && b >= a => {
                (b - a) as f64 / t1.duration_since(*t0).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

/// A training phase against its own budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseProgress {
    /// What the phase took in so far, in `unit`s.
    pub done: u64,
    pub budget: u64,
    /// `unit`s per second now.
    pub rate: f64,
    /// `env steps` (online phases) or `updates` (offline adaptation).
    pub unit: &'static str,
}

/// The run's shared state and its fixed facts.
pub struct Hub {
    pub run_id: String,
    /// The actors' token (`RUN_DIR/token`): registers actors and sends their heartbeats, and
    /// the learner's data service takes transitions with it. Nothing else.
    pub token: String,
    /// The learner's and the operator's token (`RUN_DIR/control.token`): everything, including
    /// the learner's registration and heartbeats and `StopRun`. Equal to `token` unless set.
    pub control_token: String,
    pub config: RunConfig,
    pub config_toml: String,
    pub run_dir: PathBuf,
    pub started: Instant,
    /// Issues actors' credentials, keyed by the control token (the learner checks them with
    /// the same key).
    credentials: Credentials,
    /// The tickets of the slots this coordinator spawns actors for: those slots take only the
    /// process the supervisor started with the slot's current ticket.
    tickets: std::sync::Arc<SpawnTickets>,
    state: Mutex<HubState>,
    listener: Mutex<Option<Listener>>,
}

impl std::fmt::Debug for Hub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Tokens stay out of logs.
        f.debug_struct("Hub")
            .field("run_id", &self.run_id)
            .field("run_dir", &self.run_dir)
            .field("state", &self.state)
            .finish_non_exhaustive()
    }
}

/// Who may make a call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// An actor's call: registering, heartbeats.
    Actor,
    /// A call of the learner or the operator (what it does, for the refusal).
    Control(&'static str),
}

/// Why a join or heartbeat was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HubError {
    #[error("unknown run id {}", psqd_core::peer_text::shown(.0))]
    UnknownRun(String),
    #[error("wrong token")]
    BadToken,
    #[error("the actors' token may not {0}; that takes the run's control token")]
    Forbidden(&'static str),
    #[error("unknown actor id {0} (register first)")]
    UnknownActor(u32),
    #[error(
        "actor id {id} is held by a live actor (pid {pid} on host {host:?}); it is free once that \
         actor misses its heartbeats for the timeout, or register without an id"
    )]
    SlotTaken { id: u32, pid: u32, host: String },
    #[error(
        "actor id {0} belongs to an actor this coordinator spawns; only the process it started \
         with that slot's ticket takes it (join with an id of your own, or none)"
    )]
    Spawned(u32),
    #[error("this report is not actor {0}'s: its credential is missing, old or another's")]
    NotThisActor(u32),
    #[error("actor id {id} is out of range (the run has {max} actor slots, limits.max_actors)")]
    ActorIdRange { id: u32, max: u32 },
    #[error("{0}")]
    Invalid(String),
}

pub use crate::health::Seen;

/// The status as a caller without any of the run's tokens sees it: no actor's pid or host,
/// no run directory, no rejection text. Progress, counts and evaluations stay: what dashboards
/// and probes need, without telling a stranger where the processes run or what peers sent.
pub fn redacted(mut status: pb::RunStatus) -> pb::RunStatus {
    for a in &mut status.actors {
        a.pid = 0;
        a.host.clear();
    }
    status.run_dir.clear();
    status.last_rejection = None;
    if let Some(ck) = &mut status.last_checkpoint {
        ck.path.clear();
    }
    status
}

impl Hub {
    pub fn new(
        run_id: String,
        token: String,
        config: RunConfig,
        run_dir: PathBuf,
        run: RunState,
    ) -> Self {
        let n = config.n();
        let config_toml = config.to_toml();
        let credentials = Credentials::new(&Secret::new(token.clone()), &run_id);
        Self {
            credentials,
            tickets: Default::default(),
            run_id,
            control_token: token.clone(),
            token,
            config,
            config_toml,
            run_dir,
            started: Instant::now(),
            state: Mutex::new(HubState {
                run,
                actors: BTreeMap::new(),
                learner: None,
                resume_checkpoint: None,
                last_checkpoint: None,
                eval_returns: vec![None; n],
                evals: Vec::new(),
                stop: false,
                stop_learner: false,
                stop_requested: false,
                checkpoint_tag: None,
                max_weights_version: 0,
                rejected_before: 0,
                learners_joined: 0,
                last_rejection: None,
                env_rate: Rate::default(),
                credential_epoch: 0,
            }),
            listener: Mutex::new(None),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HubState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Sets who hears the hub's notes (the live loop); replaces any earlier listener.
    pub fn listen(&self, f: impl Fn(HubNote) + Send + Sync + 'static) {
        *self.listener.lock().unwrap_or_else(|p| p.into_inner()) = Some(Box::new(f));
    }

    /// Tells the listener, outside the state's lock.
    fn note(&self, note: HubNote) {
        if let Some(f) = &*self.listener.lock().unwrap_or_else(|p| p.into_inner()) {
            f(note);
        }
    }

    /// What a session starts from: the checkpoint a learner resumes from, and the evaluations
    /// of the run before it (shown in the status, the metrics and the summary).
    pub fn start_session(
        &self,
        resume_checkpoint: Option<String>,
        evals: &[psqd_analysis::eval::EvalResult],
    ) {
        let mut s = self.lock();
        s.resume_checkpoint = resume_checkpoint;
        for e in evals {
            for (i, name) in self.config.spec.subtasks.iter().enumerate() {
                if let Some(v) = e.returns.get(name) {
                    s.eval_returns[i] = Some(v);
                }
            }
        }
        s.evals = evals.to_vec();
    }

    /// Where the run is.
    pub fn run_state(&self) -> RunState {
        self.lock().run
    }

    /// Moves the run to `state` (what the phase machine decided); children learn of it with
    /// their next heartbeat.
    pub fn set_phase(&self, state: RunState) {
        self.lock().run = state;
    }

    /// The learner's latest report, if one came.
    pub fn learner_report(&self) -> Option<pb::LearnerReport> {
        self.lock().learner.as_ref().map(|l| l.report.clone())
    }

    /// The tag of the checkpoint the current learner process last reported writing.
    pub fn checkpoint_reported(&self) -> Option<String> {
        let s = self.lock();
        let l = s.learner.as_ref()?;
        l.report
            .checkpoint_written
            .as_ref()
            .map(|c| c.phase_name.clone())
    }

    /// The phase-end checkpoint just written becomes the one the next phase starts from and a
    /// restarted learner resumes from; returns its path.
    pub fn adopt_phase_checkpoint(&self) -> Option<String> {
        let mut s = self.lock();
        let path = s.last_checkpoint.as_ref().map(|c| c.path.clone());
        s.resume_checkpoint.clone_from(&path);
        path
    }

    /// Records an evaluation: its mean returns into the status, the evaluation into the run's
    /// list (replacing an earlier one of the same phase).
    pub fn record_eval(&self, result: psqd_analysis::eval::EvalResult) {
        let mut s = self.lock();
        for (i, name) in self.config.spec.subtasks.iter().enumerate() {
            s.eval_returns[i] = result.returns.get(name);
        }
        s.evals.retain(|e| e.phase != result.phase);
        s.evals.push(result);
    }

    /// An operator's stop (`StopRun`): the run checkpoints, then stops.
    pub fn request_stop(&self) {
        self.lock().stop_requested = true;
        self.note(HubNote::StopRequested);
    }

    /// Whether an operator asked the run to stop.
    pub fn stop_requested(&self) -> bool {
        self.lock().stop_requested
    }

    /// Asks the learner for a checkpoint tagged `tag` now, outside the phase machine (actors
    /// pause meanwhile).
    pub fn request_checkpoint(&self, tag: &str) {
        self.lock().checkpoint_tag = Some(tag.to_owned());
    }

    /// Tells the actors to stop and the learner to drain what they still send.
    pub fn stop_actors(&self) {
        self.lock().stop = true;
    }

    /// Whether the actors were told to stop.
    pub fn stopping(&self) -> bool {
        self.lock().stop
    }

    /// Tells the learner to stop (once the actors are gone, so it has all they sent).
    pub fn stop_learner(&self) {
        let mut s = self.lock();
        s.stop = true;
        s.stop_learner = true;
    }

    /// What an actor should do now.
    pub fn control_for_actor(&self, actor_id: u32) -> pb::ActorControl {
        self.actor_control(&self.lock(), actor_id)
    }

    /// Actor `id` was restarted by the supervisor, `restarts` times in all.
    pub fn actor_restarted(&self, id: u32, restarts: u32) {
        if let Some(a) = self.lock().actors.get_mut(&id) {
            a.restarts = restarts;
        }
    }

    /// The learner's data address (empty until it registered one).
    pub fn learner_addr(&self) -> String {
        self.lock()
            .learner
            .as_ref()
            .map(|l| l.listen_addr.clone())
            .unwrap_or_default()
    }

    /// A learner process registers: it is told its control, the checkpoint to resume from
    /// (`on_disk`, the newest on disk, else the session's), and the weights version to
    /// publish above.
    pub fn register_learner(
        &self,
        pid: u32,
        listen_addr: &str,
        on_disk: Option<String>,
    ) -> LearnerJoin {
        let mut s = self.lock();
        // A restarted learner: its predecessor's report no longer describes the run.
        self.learner_registered(&mut s, pid, listen_addr);
        LearnerJoin {
            control: self.learner_control(&s),
            resume_checkpoint: on_disk.or_else(|| s.resume_checkpoint.clone()),
            // Room above anything the previous learner may have published after its last report.
            min_weights_version: if s.max_weights_version > 0 {
                s.max_weights_version + 1000
            } else {
                0
            },
            learners_before: s.learners_joined.saturating_sub(1),
        }
    }

    /// What the coordinator has seen of the learner process `pid`.
    pub fn seen_learner(&self, pid: u32) -> Seen {
        self.learner_seen(&self.lock(), pid)
    }

    /// What the coordinator has seen of actor `id`'s process `pid`.
    pub fn seen_actor(&self, id: u32, pid: u32) -> Seen {
        self.actor_seen(&self.lock(), id, pid)
    }

    /// A copy of the learner's report, the actors and the evaluations, for the metrics.
    pub fn view(&self) -> HubView {
        let s = self.lock();
        HubView {
            learner_report: s.learner.as_ref().map(|l| l.report.clone()),
            actors: s.actors.clone(),
            evals: s.evals.clone(),
        }
    }

    /// Actors known to the run (spawned or joined), live or not.
    pub fn actor_count(&self) -> usize {
        self.lock().actors.len()
    }

    /// The same hub with its own control token (the learner's and the operator's).
    pub fn with_control_token(mut self, control_token: String) -> Self {
        self.credentials = Credentials::new(&Secret::new(control_token.clone()), &self.run_id);
        self.control_token = control_token;
        self
    }

    /// The same hub, taking the spawned slots' tickets from `tickets` (the supervisor's).
    pub fn with_spawn_tickets(mut self, tickets: std::sync::Arc<SpawnTickets>) -> Self {
        self.tickets = tickets;
        self
    }

    /// Checks run id and token of a call that needs `access`: the control token may make every
    /// call, the actors' token only [`Access::Actor`] ones (else [`HubError::Forbidden`]), any
    /// other token none ([`HubError::BadToken`]). Both comparisons run in constant time.
    pub fn authorize(&self, run_id: &str, token: &str, access: Access) -> Result<(), HubError> {
        if run_id != self.run_id {
            return Err(HubError::UnknownRun(run_id.to_owned()));
        }
        let control = psqd_core::secret::ct_eq(token.as_bytes(), self.control_token.as_bytes());
        let actor = psqd_core::secret::ct_eq(token.as_bytes(), self.token.as_bytes());
        match access {
            _ if control => Ok(()),
            Access::Actor if actor => Ok(()),
            Access::Control(what) if actor => Err(HubError::Forbidden(what)),
            _ => Err(HubError::BadToken),
        }
    }

    /// What an actor should do now.
    fn actor_control(&self, s: &HubState, actor_id: u32) -> pb::ActorControl {
        let n = self.config.n();
        let (phase, _) = s.run.phase.to_pb();
        let training = s.run.phase.is_training();
        let offline =
            self.config.file.budgets.adapt_offline && matches!(s.run.phase, Phase::Adapt(_));
        pb::ActorControl {
            phase: phase as i32,
            level: s.run.phase.level(n) as u32,
            acting_subtask: (s.run.phase == Phase::Pretrain).then_some(actor_id % n as u32),
            uniform_random: false,
            min_weights_version: 0,
            stop: s.stop || s.run.phase == Phase::Done,
            paused: !training || s.run.awaiting_checkpoint || offline || s.checkpoint_tag.is_some(),
        }
    }

    /// Whether adaptation trains the constraint levels on (`learner.refine_constraints`, online
    /// adaptation only).
    fn refines_constraints(&self) -> bool {
        self.config.file.learner.refine_constraints && !self.config.file.budgets.adapt_offline
    }

    /// What the learner should do now.
    fn learner_control(&self, s: &HubState) -> pb::LearnerControl {
        let n = self.config.n();
        let (phase, _) = s.run.phase.to_pb();
        let budgets = &self.config.file.budgets;
        let offline = budgets.adapt_offline && matches!(s.run.phase, Phase::Adapt(_));
        let active = match s.run.phase {
            Phase::Pretrain => (0..n as u32).collect(),
            Phase::Adapt(k) if self.refines_constraints() => (0..k as u32).collect(),
            Phase::Adapt(k) => vec![k as u32 - 1],
            _ => Vec::new(),
        };
        pb::LearnerControl {
            phase: phase as i32,
            level: s.run.phase.level(n) as u32,
            active_subtasks: active,
            offline,
            checkpoint: s
                .checkpoint_tag
                .clone()
                .or_else(|| s.run.awaiting_checkpoint.then(|| s.run.phase.name())),
            stop: s.stop_learner,
            // The learner takes in no more than this, so the phase ends on what training took.
            env_step_budget: self.config.env_step_budget(s.run.phase),
            update_budget: self.config.update_budget(s.run.phase),
            // Actors are told to stop: the learner takes what they still send, so they can close.
            drain: s.stop,
        }
    }

    /// Registers (or re-registers) an actor; returns its id and its new credential.
    /// `presented` is what the caller showed: its last credential (to take back a slot it
    /// still holds) or its spawn ticket. Neither pid nor host makes a caller an actor: both are
    /// public, and anyone can claim them.
    pub fn register_actor(
        &self,
        wanted: Option<u32>,
        pid: u32,
        host: String,
        presented: &str,
    ) -> Result<(u32, Secret), HubError> {
        // A host name is at most 255 bytes (RFC 1123); anything longer would be stored, shown
        // by the status and echoed into logs at the peer's choosing.
        if host.len() > 255 {
            return Err(HubError::Invalid(format!(
                "a host name of {} bytes is longer than 255: {}",
                host.len(),
                psqd_core::peer_text::shown(&host)
            )));
        }
        let mut s = self.lock();
        // The run's limit, which sizes the transport too (`limits.max_actors`).
        let max = self.config.file.limits.max_actors as u32;
        let id = match wanted {
            Some(id) if id >= max => {
                return Err(HubError::ActorIdRange { id, max });
            }
            Some(id) => id,
            // Ids below `actors` belong to the processes this coordinator spawns: an actor from
            // another host that comes first must not take one.
            None => (self.config.file.actors as u32..max)
                .find(|i| !s.actors.contains_key(i))
                .ok_or_else(|| {
                    HubError::Invalid(format!(
                        "the run already has {max} actors (limits.max_actors)"
                    ))
                })?,
        };
        // A deterministic run's schedule names its actors: another one's data has no place in it.
        let scheduled = self.config.file.actors as u32;
        if self.config.file.deterministic && id >= scheduled {
            return Err(HubError::Invalid(format!(
                "this run is deterministic: its schedule takes actors 0..{scheduled} only, and \
                 actor {id} would be another (join one of those ids, or run without \
                 `deterministic`)"
            )));
        }
        let now = Instant::now();
        let timeout = Duration::from_millis(self.config.file.supervision.heartbeat_timeout_ms);
        // The slot's holder itself: its credential, or (a spawned slot's process retrying a
        // registration whose answer it lost) the slot's current ticket.
        let same = !presented.is_empty()
            && (s
                .actors
                .get(&id)
                .is_some_and(|a| a.credential.matches(presented))
                || self.tickets.is_current(id, presented));
        if let Some(a) = s.actors.get(&id)
            && !same
            && !a.gone
            && a.last_seen.elapsed() < timeout
        {
            return Err(HubError::SlotTaken {
                id,
                pid: a.pid,
                host: a.host.clone(),
            });
        }
        // A spawned slot, even free, takes only its process: else a token holder could take
        // it while its actor restarts, and the supervisor's new actor would be refused.
        if !same && !self.tickets.admits(id, presented) {
            return Err(HubError::Spawned(id));
        }
        s.credential_epoch += 1;
        let credential = self.credentials.issue(id, s.credential_epoch);
        match s.actors.get_mut(&id) {
            Some(a) => {
                a.gone = false;
                // Counts a peer reports may be anything: they saturate, never wrap or panic.
                a.steps_before_restart = a.steps_before_restart.saturating_add(a.env_steps);
                a.env_steps = 0;
                a.pid = pid;
                a.host = host;
                a.last_seen = now;
                a.progress = 0;
                a.progress_at = None;
                a.heartbeat_at = None;
                a.credential = credential.clone();
            }
            None => {
                s.actors.insert(
                    id,
                    ActorEntry {
                        pid,
                        host,
                        env_steps: 0,
                        episodes: 0,
                        weights_version: 0,
                        restarts: 0,
                        last_seen: now,
                        steps_before_restart: 0,
                        progress: 0,
                        progress_at: None,
                        heartbeat_at: None,
                        recent_returns: Vec::new(),
                        waiting_on_learner: false,
                        gone: false,
                        credential: credential.clone(),
                    },
                );
            }
        }
        Ok((id, credential))
    }

    /// Marks actor `id`'s process as gone (its supervisor saw it die): a successor may take its
    /// slot at once.
    pub fn actor_gone(&self, id: u32) {
        if let Some(a) = self.lock().actors.get_mut(&id) {
            a.gone = true;
        }
    }

    /// Whether any actor (spawned or joined from another host) is still live: not gone, not
    /// finished, heard from within the heartbeat timeout.
    pub fn actors_live(&self) -> bool {
        let timeout = Duration::from_millis(self.config.file.supervision.heartbeat_timeout_ms);
        self.lock()
            .actors
            .values()
            .any(|a| !a.gone && a.last_seen.elapsed() < timeout)
    }

    /// Records an actor's heartbeat.
    pub fn actor_heartbeat(&self, r: &pb::ActorReport) -> Result<pb::ActorControl, HubError> {
        let mut s = self.lock();
        let a = s
            .actors
            .get_mut(&r.actor_id)
            .ok_or(HubError::UnknownActor(r.actor_id))?;
        // Only the slot's current holder reports for it (and says it finished).
        if !a.credential.matches(&r.actor_credential) {
            return Err(HubError::NotThisActor(r.actor_id));
        }
        a.env_steps = r.env_steps;
        a.episodes = r.episodes;
        a.weights_version = r.weights_version;
        a.last_seen = Instant::now();
        a.heartbeat_at = Some(a.last_seen);
        a.waiting_on_learner = r.waiting_on_learner;
        if r.finished {
            // It has stopped, and the learner has all it sent: its slot is free.
            a.gone = true;
        }
        if !r.recent_returns.is_empty() {
            a.recent_returns.clone_from(&r.recent_returns);
        }
        // Waiting for the learner to take a batch is where the learner's pacing holds the
        // actor: as good as progress.
        if r.progress != a.progress || r.waiting_on_learner {
            a.progress = r.progress;
            a.progress_at = Some(a.last_seen);
        }
        let total: u64 = s
            .actors
            .values()
            .map(|a| a.env_steps.saturating_add(a.steps_before_restart))
            .fold(0u64, u64::saturating_add);
        s.env_rate.push(total);
        Ok(self.actor_control(&s, r.actor_id))
    }

    /// Records the learner's heartbeat, and passes its report on to the listener.
    pub fn learner_heartbeat(&self, r: pb::LearnerReport) -> pb::LearnerControl {
        let control = self.record_learner_report(r.clone());
        self.note(HubNote::LearnerReport(Box::new(r)));
        control
    }

    fn record_learner_report(&self, r: pb::LearnerReport) -> pb::LearnerControl {
        let mut s = self.lock();
        s.max_weights_version = s.max_weights_version.max(r.weights_version);
        if let Some(ck) = &r.checkpoint_written {
            s.last_checkpoint = Some(ck.clone());
        }
        let now = Instant::now();
        let l = s
            .learner
            .get_or_insert_with(|| LearnerEntry::registered(0, now));
        if r.progress != l.report.progress {
            l.progress_at = Some(now);
        }
        l.heartbeat_at = Some(now);
        l.report = r;
        l.last_seen = now;
        self.learner_control(&s)
    }

    /// A learner process registered: a new process (another pid) starts its counters over,
    /// so what the previous one reported is set aside.
    fn learner_registered(&self, s: &mut HubState, pid: u32, listen_addr: &str) {
        let now = Instant::now();
        match &mut s.learner {
            Some(entry) if entry.pid == pid => entry.last_seen = now,
            slot => {
                s.learners_joined = s.learners_joined.saturating_add(1);
                if let Some(old) = slot.replace(LearnerEntry::registered(pid, now)) {
                    s.rejected_before = s
                        .rejected_before
                        .saturating_add(old.report.rejected_batches);
                    if old.report.last_rejection.is_some() {
                        s.last_rejection = old.report.last_rejection;
                    }
                }
            }
        }
        if let Some(entry) = &mut s.learner
            && !listen_addr.is_empty()
        {
            entry.listen_addr = listen_addr.to_owned();
        }
    }

    /// What the coordinator has seen of the learner process `pid` (nothing yet, unless it is
    /// the registered one).
    fn learner_seen(&self, s: &HubState, pid: u32) -> Seen {
        s.learner
            .as_ref()
            .filter(|l| l.pid == pid)
            .map_or_else(Seen::default, |l| Seen {
                heartbeat_at: l.heartbeat_at,
                progress_at: l.progress_at,
            })
    }

    /// What the coordinator has seen of actor `id`'s process `pid`.
    fn actor_seen(&self, s: &HubState, id: u32, pid: u32) -> Seen {
        s.actors
            .get(&id)
            .filter(|a| a.pid == pid)
            .map_or_else(Seen::default, |a| Seen {
                heartbeat_at: a.heartbeat_at,
                progress_at: a.progress_at,
            })
    }

    /// The status API's answer.
    pub fn status(&self) -> pb::RunStatus {
        let s = self.lock();
        let n = self.config.n();
        let (phase, level) = s.run.phase.to_pb();
        let report = s.learner.as_ref().map(|l| &l.report);
        let latest = report.map_or(0, |r| r.weights_version);
        let heartbeat_timeout =
            Duration::from_millis(self.config.file.supervision.heartbeat_timeout_ms);
        let refining = self.refines_constraints();
        let subtasks = (0..n)
            .map(|i| {
                let from_learner = report.and_then(|r| r.subtasks.get(i));
                pb::SubtaskProgress {
                    name: self.config.spec.subtasks[i].clone(),
                    priority: i as u32,
                    epsilon: self.config.file.subtasks[i].epsilon.map(f64::from),
                    env_steps: from_learner.map_or(0, |p| p.env_steps),
                    updates: from_learner.map_or(0, |p| p.updates),
                    loss: from_learner.and_then(|p| p.loss),
                    last_eval_return: s.eval_returns[i],
                    last_eval_fallback_steps: s
                        .evals
                        .last()
                        .map(|e| e.fallback_levels.get(i).copied().unwrap_or(0)),
                    frozen: match s.run.phase {
                        // Online adaptation with `refine_constraints` trains the levels above.
                        Phase::Adapt(k) => i + 1 < k && !refining,
                        Phase::Eval(k) => i + 1 < k,
                        Phase::FinalEval | Phase::Done => true,
                        _ => false,
                    },
                }
            })
            .collect();
        pb::RunStatus {
            run_id: self.run_id.clone(),
            phase: phase as i32,
            level,
            phase_name: if s.run.awaiting_checkpoint {
                format!("{} (checkpointing)", s.run.phase)
            } else {
                s.run.phase.name()
            },
            wall_seconds: self.started.elapsed().as_secs_f64(),
            subtasks,
            learner_updates_per_sec: report.map_or(0.0, |r| r.updates_per_sec),
            env_steps_per_sec: s.env_rate.per_sec(),
            replay_size: report.map_or(0, |r| r.replay_size),
            weights_version: latest,
            actors: s
                .actors
                .iter()
                .map(|(&id, a)| pb::ActorStatus {
                    actor_id: id,
                    alive: a.last_seen.elapsed() < heartbeat_timeout,
                    pid: a.pid,
                    host: a.host.clone(),
                    env_steps: a.env_steps.saturating_add(a.steps_before_restart),
                    episodes: a.episodes,
                    weights_version: a.weights_version,
                    weights_lag: latest.saturating_sub(a.weights_version),
                    restarts: a.restarts,
                    recent_returns: a.recent_returns.clone(),
                })
                .collect(),
            last_checkpoint: s.last_checkpoint.clone(),
            run_dir: self.run_dir.display().to_string(),
            phase_eta_seconds: self.phase_eta(&s),
            rejected_batches: s
                .rejected_before
                .saturating_add(report.map_or(0, |r| r.rejected_batches)),
            last_rejection: report
                .and_then(|r| r.last_rejection.clone())
                .or_else(|| s.last_rejection.clone()),
        }
    }

    /// Whether `token` is one of the run's (the actors' or the control token): its holder sees
    /// the whole status.
    pub fn holds_a_token(&self, token: &str) -> bool {
        !token.is_empty() && self.authorize(&self.run_id, token, Access::Actor).is_ok()
    }

    /// Seconds left in the current training phase at the current rate, when known.
    fn phase_eta(&self, s: &HubState) -> Option<f64> {
        let p = self.phase_progress_of(s)?;
        (p.rate > 0.0).then(|| p.budget.saturating_sub(p.done) as f64 / p.rate)
    }

    /// How far the current training phase is through its budget (`None` outside training, or
    /// before the learner reports on this phase).
    pub fn phase_progress(&self) -> Option<PhaseProgress> {
        self.phase_progress_of(&self.lock())
    }

    fn phase_progress_of(&self, s: &HubState) -> Option<PhaseProgress> {
        let r = &s.learner.as_ref()?.report;
        if r.phase_name != s.run.phase.name() || !s.run.phase.is_training() {
            return None;
        }
        let b = &self.config.file.budgets;
        let (done, budget, rate, unit) = match s.run.phase {
            Phase::Pretrain => (
                r.phase_env_steps,
                b.pretrain_env_steps,
                s.env_rate.per_sec(),
                "env steps",
            ),
            _ if b.adapt_offline => (
                r.phase_updates,
                b.adapt_gradient_steps,
                r.updates_per_sec,
                "updates",
            ),
            _ => (
                r.phase_env_steps,
                b.adapt_env_steps,
                s.env_rate.per_sec(),
                "env steps",
            ),
        };
        Some(PhaseProgress {
            done,
            budget,
            rate,
            unit,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Registers as a caller that shows nothing (no credential, no ticket).
    fn join(h: &Hub, wanted: Option<u32>, pid: u32, host: &str) -> Result<u32, HubError> {
        h.register_actor(wanted, pid, host.into(), "")
            .map(|(id, _)| id)
    }

    /// A heartbeat of actor `id` with its current credential.
    fn report_of(h: &Hub, id: u32) -> pb::ActorReport {
        pb::ActorReport {
            run_id: "r1".into(),
            actor_id: id,
            actor_credential: h.lock().actors[&id].credential.expose().to_owned(),
            ..Default::default()
        }
    }

    fn hub() -> Hub {
        let cfg = RunConfig::default_with(&[]).unwrap();
        Hub::new(
            "r1".into(),
            "tok".into(),
            cfg,
            PathBuf::from("/tmp/x"),
            RunState::start(),
        )
    }

    /// The status gives each subtask its latest evaluation's fallback steps at its level: 0
    /// where none fell back to it, absent before any evaluation.
    #[test]
    fn the_status_counts_the_latest_evaluations_fallbacks_per_level() {
        use psqd_analysis::eval::{EvalResult, Named};
        let h = hub();
        let fallbacks = |s: &pb::RunStatus| -> Vec<Option<u64>> {
            s.subtasks
                .iter()
                .map(|t| t.last_eval_fallback_steps)
                .collect()
        };
        assert_eq!(fallbacks(&h.status()), [None, None, None]);
        let eval = |phase: &str, levels: Vec<u64>| EvalResult {
            phase: phase.into(),
            level: 3,
            episodes: 10,
            violation_episodes: 0,
            success_episodes: 10,
            violation_steps: 0,
            returns: Named(vec![]),
            fixed_starts: Vec::new(),
            weights_version: 1,
            random_starts: 0,
            seed: 0,
            fallback_steps: levels.iter().sum(),
            fallback_episodes: u64::from(levels.iter().any(|&l| l > 0)),
            fallback_levels: levels,
        };
        h.record_eval(eval("zero_shot_eval", vec![0, 6]));
        assert_eq!(fallbacks(&h.status()), [Some(0), Some(6), Some(0)]);
        h.record_eval(eval("final_eval", vec![0, 0]));
        assert_eq!(fallbacks(&h.status()), [Some(0), Some(0), Some(0)]);
    }

    #[test]
    fn actors_explore_with_their_own_subtask_in_pretraining_then_the_level_arbiter() {
        let h = hub();
        let a0 = join(&h, Some(0), 1, "h").unwrap();
        let a1 = join(&h, Some(1), 2, "h").unwrap();
        let a3 = join(&h, Some(3), 3, "h").unwrap();
        assert_eq!((a0, a1, a3), (0, 1, 3));
        let s = h.lock();
        assert_eq!(h.actor_control(&s, 1).acting_subtask, Some(1));
        assert_eq!(
            h.actor_control(&s, 3).acting_subtask,
            Some(0),
            "3 mod 3 subtasks"
        );
        assert!(!h.actor_control(&s, 0).paused);
        drop(s);
        h.lock().run = RunState {
            phase: Phase::Adapt(3),
            awaiting_checkpoint: false,
        };
        let s = h.lock();
        let c = h.actor_control(&s, 0);
        assert_eq!((c.acting_subtask, c.level, c.paused), (None, 3, false));
        let l = h.learner_control(&s);
        assert_eq!(l.active_subtasks, [2]);
        assert_eq!(l.checkpoint, None);
    }

    #[test]
    fn refined_constraints_train_in_online_adaptation_and_are_not_shown_frozen() {
        let in_adapt = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| (*s).to_owned()).collect();
            let h = Hub::new(
                "r1".into(),
                "tok".into(),
                RunConfig::default_with(&sets).unwrap(),
                PathBuf::from("/tmp/x"),
                RunState {
                    phase: Phase::Adapt(3),
                    awaiting_checkpoint: false,
                },
            );
            let active = h.learner_control(&h.lock()).active_subtasks;
            let frozen: Vec<bool> = h.status().subtasks.iter().map(|t| t.frozen).collect();
            (active, frozen)
        };
        let frozen_above = (vec![2], vec![true, true, false]);
        assert_eq!(in_adapt(&[]), frozen_above);
        assert_eq!(
            in_adapt(&["learner.refine_constraints=true"]),
            (vec![0, 1, 2], vec![false, false, false])
        );
        assert_eq!(
            in_adapt(&[
                "learner.refine_constraints=true",
                "budgets.adapt_offline=true"
            ]),
            frozen_above,
            "offline adaptation keeps the constraints frozen"
        );
    }

    #[test]
    fn a_spent_budget_pauses_actors_and_asks_the_learner_for_a_checkpoint() {
        let h = hub();
        h.lock().run = RunState {
            phase: Phase::Pretrain,
            awaiting_checkpoint: true,
        };
        let s = h.lock();
        assert!(h.actor_control(&s, 0).paused);
        assert_eq!(
            h.learner_control(&s).checkpoint.as_deref(),
            Some("pretrain")
        );
    }

    #[test]
    fn the_learner_gets_each_phase_budget_and_drains_once_actors_stop() {
        let h = hub();
        let b = h.config.file.budgets.clone();
        let budget_in = |phase| {
            h.lock().run = RunState {
                phase,
                awaiting_checkpoint: false,
            };
            let s = h.lock();
            h.learner_control(&s).env_step_budget
        };
        assert_eq!(budget_in(Phase::Pretrain), b.pretrain_env_steps);
        assert_eq!(budget_in(Phase::Adapt(2)), b.adapt_env_steps);
        assert_eq!(budget_in(Phase::ZeroShotEval), 0);
        assert_eq!(budget_in(Phase::FinalEval), 0);
        assert!(!h.learner_control(&h.lock()).drain);
        h.lock().stop = true;
        assert!(h.learner_control(&h.lock()).drain);
        // Offline, an adaptation takes nothing in and spends exactly its gradient steps.
        let offline = Hub::new(
            "r1".into(),
            "tok".into(),
            RunConfig::default_with(&["budgets.adapt_offline=true".into()]).unwrap(),
            PathBuf::from("/tmp/x"),
            RunState {
                phase: Phase::Adapt(2),
                awaiting_checkpoint: false,
            },
        );
        let c = offline.learner_control(&offline.lock());
        assert_eq!(
            (c.env_step_budget, c.update_budget, c.offline),
            (0, b.adapt_gradient_steps, true)
        );
        assert_eq!(h.learner_control(&h.lock()).update_budget, 0);
    }

    /// A deterministic run's schedule names actors `0..actors`: any other id is refused, with
    /// the reason; those ids register as in any run.
    #[test]
    fn a_deterministic_run_takes_only_its_scheduled_actors() {
        let h = Hub::new(
            "r1".into(),
            "tok".into(),
            RunConfig::default_with(&["deterministic=true".into()]).unwrap(),
            PathBuf::from("/tmp/x"),
            RunState::start(),
        );
        assert_eq!(join(&h, Some(1), 7, "h"), Ok(1));
        for wanted in [Some(2), None] {
            let e = join(&h, wanted, 8, "h").unwrap_err();
            assert!(
                e.to_string().contains("deterministic") && e.to_string().contains("0..2"),
                "{e}"
            );
        }
        let free = hub();
        assert_eq!(join(&free, None, 8, "h"), Ok(2));
    }

    #[test]
    fn joins_are_checked() {
        let h = hub();
        // What a peer sends is echoed only cut and escaped, and a host name has a length.
        let e = h
            .authorize(&"r\n".repeat(5000), "tok", Access::Actor)
            .unwrap_err()
            .to_string();
        assert!(e.len() < 200 && e.contains("10000 bytes in all"), "{e}");
        let e = join(&h, None, 1, &"h".repeat(256)).unwrap_err().to_string();
        assert!(e.contains("256 bytes") && e.len() < 200, "{e}");
        assert_eq!(
            h.authorize("r2", "tok", Access::Actor),
            Err(HubError::UnknownRun("r2".into()))
        );
        assert_eq!(
            h.authorize("r1", "nope", Access::Actor),
            Err(HubError::BadToken)
        );
        assert!(h.authorize("r1", "tok", Access::Actor).is_ok());
        // Without a control token of its own, the run's token is also the control token.
        assert!(h.authorize("r1", "tok", Access::Control("stop")).is_ok());
        let h = hub().with_control_token("ctl".into());
        assert_eq!(
            h.authorize("r1", "tok", Access::Control("stop the run")),
            Err(HubError::Forbidden("stop the run"))
        );
        assert!(
            h.authorize("r1", "ctl", Access::Control("stop the run"))
                .is_ok()
        );
        assert!(h.authorize("r1", "ctl", Access::Actor).is_ok());
        assert_eq!(
            join(&h, Some(99), 1, ""),
            Err(HubError::ActorIdRange { id: 99, max: 16 })
        );
        let r = pb::ActorReport {
            actor_id: 5,
            ..Default::default()
        };
        assert_eq!(
            h.actor_heartbeat(&r).unwrap_err(),
            HubError::UnknownActor(5)
        );
    }

    /// An actor joining without an id gets none of the ids the coordinator's own actors use;
    /// an actor that reported finishing is no longer live, and its slot is free at once.
    #[test]
    fn joiners_get_ids_past_the_spawned_actors_and_finished_ones_free_their_slots() {
        let h = hub();
        assert_eq!(h.config.file.actors, 2);
        assert_eq!(join(&h, None, 100, "far"), Ok(2));
        assert_eq!(join(&h, Some(0), 200, "here"), Ok(0));
        assert_eq!(join(&h, None, 101, "far"), Ok(3));
        assert!(h.actors_live());
        for id in [0, 2, 3] {
            h.actor_heartbeat(&pb::ActorReport {
                finished: true,
                ..report_of(&h, id)
            })
            .unwrap();
        }
        assert!(!h.actors_live());
        assert_eq!(join(&h, Some(2), 300, "other"), Ok(2));
        assert!(h.actors_live());
    }

    /// Counts that peers report are added up saturating: a restarted actor that reports the
    /// largest count neither wraps the run's total nor panics the coordinator.
    #[test]
    fn counts_peers_report_saturate_instead_of_overflowing() {
        let h = hub();
        let beat = |steps| {
            h.actor_heartbeat(&pb::ActorReport {
                env_steps: steps,
                ..report_of(&h, 0)
            })
            .unwrap();
        };
        join(&h, Some(0), 1, "h").unwrap();
        beat(u64::MAX);
        h.actor_gone(0);
        join(&h, Some(0), 2, "h").unwrap();
        beat(u64::MAX);
        join(&h, Some(1), 3, "h").unwrap();
        let s = h.status();
        assert_eq!(
            s.actors.iter().find(|a| a.actor_id == 0).unwrap().env_steps,
            u64::MAX
        );
    }

    /// A heartbeat thread that still runs proves nothing: only the loop's counter moving does.
    #[test]
    fn only_a_moving_loop_counter_counts_as_progress() {
        let h = hub();
        let id = join(&h, None, 7, "").unwrap();
        let at = |pid| h.actor_seen(&h.lock(), id, pid).progress_at;
        assert_eq!(at(7), None, "starting");
        let beat = |progress| {
            h.actor_heartbeat(&pb::ActorReport {
                progress,
                ..report_of(&h, id)
            })
            .unwrap()
        };
        beat(5);
        let first = at(7).unwrap();
        std::thread::sleep(Duration::from_millis(2));
        beat(5);
        assert_eq!(at(7), Some(first));
        assert!(h.actor_seen(&h.lock(), id, 7).heartbeat_at > Some(first));
        beat(6);
        assert!(at(7).unwrap() > first);
        assert_eq!(at(8), None, "another process");
        // Blocked in a send by the learner's pacing: not stuck.
        let before = at(7).unwrap();
        std::thread::sleep(Duration::from_millis(2));
        h.actor_heartbeat(&pb::ActorReport {
            progress: 6,
            waiting_on_learner: true,
            ..report_of(&h, id)
        })
        .unwrap();
        assert!(at(7).unwrap() > before);

        h.learner_registered(&mut h.lock(), 42, "");
        assert_eq!(h.learner_seen(&h.lock(), 42), Seen::default());
        let report = |progress, rejected_batches| pb::LearnerReport {
            progress,
            rejected_batches,
            last_rejection: (rejected_batches > 0).then(|| "rewards[1] = 3e38".to_owned()),
            ..Default::default()
        };
        h.learner_heartbeat(report(1, 2));
        assert!(h.learner_seen(&h.lock(), 42).progress_at.is_some());
        // A restarted learner counts its refusals from 0; the run's total goes on.
        h.learner_registered(&mut h.lock(), 43, "");
        assert_eq!(h.learner_seen(&h.lock(), 43).heartbeat_at, None);
        h.learner_heartbeat(report(1, 1));
        let st = h.status();
        assert_eq!(st.rejected_batches, 3);
        assert_eq!(st.last_rejection.as_deref(), Some("rewards[1] = 3e38"));
    }

    #[test]
    fn a_restarted_actor_keeps_its_counted_steps() {
        let h = hub();
        let id = join(&h, None, 1, "").unwrap();
        h.actor_heartbeat(&pb::ActorReport {
            env_steps: 500,
            ..report_of(&h, id)
        })
        .unwrap();
        // The supervisor saw it die; its successor takes the slot.
        h.actor_gone(id);
        assert_eq!(join(&h, Some(id), 2, "").unwrap(), id);
        h.actor_heartbeat(&pb::ActorReport {
            env_steps: 20,
            ..report_of(&h, id)
        })
        .unwrap();
        let st = h.status();
        assert_eq!(st.actors[0].env_steps, 520);
        assert_eq!(st.actors[0].pid, 2);
    }

    /// A live actor's slot cannot be taken by another process: its holder may register again
    /// with its credential, a successor may once the supervisor saw the holder die or once the
    /// holder missed its heartbeats for the timeout. The holder's pid and host, which the
    /// status shows, do not make a caller the holder.
    #[test]
    fn a_live_actors_slot_is_not_taken_over() {
        let cfg = RunConfig::default_with(&[
            "actor.heartbeat_ms=50".into(),
            "supervision.heartbeat_timeout_ms=200".into(),
        ])
        .unwrap();
        let h = Hub::new(
            "r1".into(),
            "tok".into(),
            cfg,
            PathBuf::from("/tmp/x"),
            RunState::start(),
        );
        let (id, holder) = h.register_actor(Some(3), 10, "a".into(), "").unwrap();
        assert_eq!(id, 3);
        assert_eq!(
            join(&h, Some(3), 11, "b"),
            Err(HubError::SlotTaken {
                id: 3,
                pid: 10,
                host: "a".into()
            })
        );
        assert_eq!(
            join(&h, Some(3), 10, "a").unwrap_err(),
            HubError::SlotTaken {
                id: 3,
                pid: 10,
                host: "a".into()
            },
            "the holder's pid and host, without its credential"
        );
        assert_eq!(h.lock().actors[&3].pid, 10, "the holder keeps its slot");
        let (again, renewed) = h
            .register_actor(Some(3), 10, "a".into(), holder.expose())
            .unwrap();
        assert_eq!(again, 3, "a retry of the holder");
        assert_ne!(renewed, holder, "each registration a new credential");
        assert_eq!(
            h.actor_heartbeat(&pb::ActorReport {
                actor_credential: holder.expose().to_owned(),
                ..report_of(&h, 3)
            }),
            Err(HubError::NotThisActor(3)),
            "the credential before it is spent"
        );
        assert_eq!(
            join(&h, None, 11, "b"),
            Ok(2),
            "without an id: a free slot past the spawned actors' ids"
        );
        h.actor_gone(3);
        assert_eq!(
            join(&h, Some(3), 12, "a"),
            Ok(3),
            "the supervisor's successor"
        );
        assert!(join(&h, Some(3), 13, "c").is_err());
        std::thread::sleep(Duration::from_millis(250));
        assert_eq!(join(&h, Some(3), 13, "c"), Ok(3), "lost after the timeout");
    }

    /// A holder of the actors' token who claims actor 0, with the pid and host the status
    /// shows, is refused: its registration, its heartbeats and its forged `finished`. The real
    /// actor's slot, counters and liveness stay as they were.
    #[test]
    fn another_actor_is_not_impersonated_nor_finished_for_it() {
        let h = hub().with_control_token("ctl".into());
        let (id, real) = h
            .register_actor(Some(0), 4242, "node-a".into(), "")
            .unwrap();
        h.actor_heartbeat(&pb::ActorReport {
            env_steps: 100,
            ..report_of(&h, id)
        })
        .unwrap();
        let shown = h.status();
        let a = &shown.actors[0];
        assert_eq!(
            join(&h, Some(0), a.pid, &a.host),
            Err(HubError::SlotTaken {
                id: 0,
                pid: 4242,
                host: "node-a".into()
            })
        );
        let forged = |credential: &str| pb::ActorReport {
            run_id: "r1".into(),
            actor_id: 0,
            env_steps: 7,
            finished: true,
            actor_credential: credential.into(),
            ..Default::default()
        };
        // No credential, a made-up one, one for another actor, one under another key.
        let (_, other) = h.register_actor(None, 1, "node-b".into(), "").unwrap();
        let foreign = Credentials::new(&Secret::new("tok"), "r1").issue(0, 1);
        for c in ["", "0.1.00", other.expose(), foreign.expose()] {
            assert_eq!(
                h.actor_heartbeat(&forged(c)),
                Err(HubError::NotThisActor(0)),
                "{c:?}"
            );
        }
        let a = &h.lock().actors[&0];
        assert!(!a.gone, "a forged finished frees no slot");
        assert_eq!(a.env_steps, 100);
        assert!(a.credential == real);
    }

    /// A spawned slot takes only the process its supervisor started with the slot's ticket,
    /// even while it is free (its actor died and restarts); a slot nobody spawns takes any
    /// holder of the actors' token.
    #[test]
    fn a_spawned_slot_takes_only_the_ticket_holder() {
        let tickets = std::sync::Arc::new(SpawnTickets::default());
        let h = hub().with_spawn_tickets(tickets.clone());
        let first = tickets.renew(0).unwrap();
        assert_eq!(join(&h, Some(0), 1, "h"), Err(HubError::Spawned(0)));
        let (id, _) = h
            .register_actor(Some(0), 1, "h".into(), first.expose())
            .unwrap();
        assert_eq!(id, 0);
        // Its answer lost, the same process asks again with its ticket: the same slot.
        let (again, _) = h
            .register_actor(Some(0), 1, "h".into(), first.expose())
            .unwrap();
        assert_eq!(again, 0);
        h.actor_gone(0);
        assert_eq!(
            join(&h, Some(0), 9, "x"),
            Err(HubError::Spawned(0)),
            "while it restarts"
        );
        let second = tickets.renew(0).unwrap();
        assert_eq!(
            h.register_actor(Some(0), 2, "h".into(), first.expose())
                .unwrap_err(),
            HubError::Spawned(0),
            "the dead process's ticket"
        );
        assert!(
            h.register_actor(Some(0), 2, "h".into(), second.expose())
                .is_ok()
        );
        assert_eq!(join(&h, Some(1), 5, "h"), Ok(1), "not spawned");
    }
}
