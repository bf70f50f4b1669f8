//! The learner process of a run: registers with the coordinator, ingests every actor's
//! transitions into the one replay buffer, trains the subtasks the coordinator names (all of
//! them in pre-training, `Q_k` alone in `adapt[k]`), publishes versioned weights, and writes the
//! checkpoints the coordinator asks for. A heartbeat thread carries progress up and control
//! down; the training loop itself never waits on the network.
//!
//! Pacing (see [`crate::pacing`]): each transition a training phase takes in buys
//! `updates_per_env_step` gradient steps for every trained subtask, a phase takes in at most its
//! budget, and outside training the learner takes nothing. The loop asks the transport for no
//! more than that allows, so the transport's bounded queue holds the actors back, over shared
//! memory and gRPC alike, instead of the ratio or the budget drifting. A phase's checkpoint is
//! written once the steps it owes are spent; its `state.json` records what the phase took in
//! (`phase_env_steps`) and the gradient steps per subtask.

use crate::checkpoint::{self, CHECKPOINT_FORMAT, CheckpointState};
use crate::pacing::{Intake, Pacer};
use crate::replay::ReplayBuffer;
use crate::rounds::Rounds;
use crate::trainer::Learner;
use anyhow::{Context, Result, bail};
use psqd_core::secret::Secret;
use psqd_core::{EnvSpec, Rng, Transition};
use psqd_proto::v1::{
    self as pb, LearnerControl, LearnerReport, RegisterLearnerRequest, SubtaskProgress,
};
use psqd_run::config::{LearnerConfig, advertised};
use psqd_run::{Phase, RunConfig};
use psqd_transport::control::join_run;
use psqd_transport::{TransportConfig, TransportKind};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// How to reach the run.
#[derive(Debug, Clone)]
pub struct LearnerArgs {
    pub coordinator: String,
    pub run_id: Option<String>,
    /// The learner's token for the coordinator.
    pub token: Secret,
    /// The token the gRPC data service takes transitions and weights subscriptions with (the
    /// actors'); empty: `token`.
    pub actor_token: Secret,
    /// Where checkpoints are written (the run directory's `checkpoints/` when spawned by `up`).
    pub checkpoint_dir: PathBuf,
    /// Where the gRPC data service listens (transport = grpc).
    pub listen: Option<std::net::SocketAddr>,
    pub coordinator_timeout: Duration,
    /// The run's CA, when its servers serve TLS.
    pub ca: Option<PathBuf>,
    /// Without a CA, reach a coordinator beyond loopback in clear text anyway.
    pub insecure: bool,
}

/// The learner's configuration from the run's: its `[learner]` table, seeded by the run, with
/// each subtask's ε and value estimator from `[[subtasks]]` (set when the run config was
/// validated).
fn learner_config(run: &RunConfig) -> LearnerConfig {
    let cfg = run.file.learner.clone().seeded_by_run(run.file.seed);
    for (i, s) in run.file.subtasks.iter().enumerate() {
        tracing::info!(
            subtask = i,
            value_estimator = ?cfg.value_estimator_of(i),
            reward_scale = cfg.reward_scale_of(i),
            epsilon = ?s.epsilon,
            adapt_epsilon = ?cfg.eps.get(i),
            "subtask set-up"
        );
    }
    cfg
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn spec_from(pb: &pb::EnvSpec) -> EnvSpec {
    EnvSpec {
        name: pb.name.clone(),
        obs_dim: pb.obs_dim as usize,
        action_dim: pb.action_dim as usize,
        subtasks: pb.subtasks.clone(),
        horizon: pb.horizon,
    }
}

/// What the training loop tells the heartbeat thread, and what it hears back.
#[derive(Debug, Default)]
struct Shared {
    report: Mutex<LearnerReport>,
    control: Mutex<LearnerControl>,
    stop: AtomicBool,
}

/// Runs the learner until told to stop; returns an error when training or I/O fails.
pub fn run_learner(args: LearnerArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let tls = psqd_transport::tls::ClientTls::read_opt(args.ca.as_deref())?;
    let (mut client, run_id) = rt.block_on(join_run(
        &args.coordinator,
        tls.as_ref(),
        args.insecure,
        args.run_id.as_deref(),
        args.coordinator_timeout,
    ))?;

    // The data plane first, so the learner's address can be registered (gRPC transport).
    let reg_probe = rt
        .block_on(client.register_learner(RegisterLearnerRequest {
            run_id: run_id.clone(),
            token: args.token.expose().to_owned(),
            pid: std::process::id(),
            host: String::new(),
            listen_addr: String::new(),
        }))
        .context("the coordinator refused to register this learner")?
        .into_inner();
    let run_cfg = RunConfig::from_toml(&reg_probe.config_toml, &[])
        .context("the run's config is not readable")?;
    let cfg = learner_config(&run_cfg);
    let spec = spec_from(
        reg_probe
            .env
            .as_ref()
            .context("registration lacks the environment spec")?,
    );
    let kind = match pb::TransportKind::try_from(reg_probe.transport) {
        Ok(pb::TransportKind::Shm) => TransportKind::Shm,
        Ok(pb::TransportKind::Grpc) => TransportKind::Grpc,
        _ => bail!("the coordinator named no transport"),
    };
    let mut tcfg = TransportConfig::of_run(&run_id, &run_cfg, kind)?;
    if kind == TransportKind::Grpc {
        tcfg.grpc.listen = args.listen.unwrap_or(run_cfg.file.learner_listen);
        // `--listen` passes the run's rule for its server addresses, as learner_listen did.
        psqd_run::config::network::check_bind(&run_cfg.file, "--listen", tcfg.grpc.listen)?;
        let data_token = if args.actor_token.is_empty() {
            &args.token
        } else {
            &args.actor_token
        };
        tcfg.grpc.token = (!data_token.is_empty()).then(|| data_token.clone());
        // The control token keys the actors' credentials. A learner that holds it, apart from
        // the actors' token, takes from each stream the batches of its own actor only.
        if !args.token.is_empty() && *data_token != args.token {
            tcfg.grpc.credential_key = Some(args.token.clone());
        }
        let t = &run_cfg.file.tls;
        if t.enabled() {
            tcfg.grpc.server_tls = Some(psqd_transport::tls::ServerTls::read(
                std::path::Path::new(&t.cert),
                std::path::Path::new(&t.key),
            )?);
        }
    }
    let ports = psqd_transport::open_learner(&tcfg).context("opening the transport")?;
    // Register again with the real address of the data service (the call is idempotent).
    let reg = if let Some(addr) = ports.grpc_addr {
        rt.block_on(
            client.register_learner(RegisterLearnerRequest {
                run_id: run_id.clone(),
                token: args.token.expose().to_owned(),
                pid: std::process::id(),
                host: String::new(),
                listen_addr: match run_cfg.file.learner_advertise.as_str() {
                    "" => addr.to_string(),
                    a => advertised(a, addr.port())
                        .map_err(|e| anyhow::anyhow!("learner_advertise: {e}"))?,
                },
            }),
        )?
        .into_inner()
    } else {
        reg_probe
    };

    let mut learner = Learner::new(cfg.clone(), spec.clone())?;
    let mut replay = ReplayBuffer::new(
        spec.obs_dim,
        spec.action_dim,
        spec.n_subtasks(),
        cfg.replay_capacity,
    )?;
    // While an adaptation refines its constraints on filtered data: the replay before the
    // filter, which they train on (`Learner::train_with`).
    let mut unfiltered: Option<ReplayBuffer> = None;
    let mut version = reg.min_weights_version;
    let mut phase = PhaseState::default();
    // No other learner of this run is alive: what a predecessor left mid-write goes first.
    let recovered = checkpoint::recover(&args.checkpoint_dir)?;
    for path in &recovered.removed {
        tracing::warn!(path = %path.display(), "removed an unfinished checkpoint write");
    }
    if let Some(hint) = &reg.resume_checkpoint {
        let control_phase = reg.control.as_ref().map(phase_name).unwrap_or_default();
        let ck = open_resume_checkpoint(&args.checkpoint_dir, hint, &control_phase)?;
        let dir = ck.dir.display().to_string();
        match &ck.learner_state {
            // The complete training state: targets, optimisers, counters, RNG streams, the
            // active set and the installed constraints continue exactly.
            Some(bytes) => learner
                .restore_state(bytes)
                .with_context(|| format!("restoring the learner state of checkpoint {dir}"))?,
            None => {
                tracing::warn!(
                    checkpoint = dir,
                    "checkpoint has no learner_state.bin (older format): resuming from the nets \
                     only; target nets, optimiser state and RNG streams start afresh"
                );
                learner.load_snapshot(&ck.weights)?;
            }
        }
        replay = ck.replay;
        unfiltered = ck.unfiltered_replay;
        version = version.max(ck.state.weights_version);
        phase = PhaseState {
            name: ck.state.phase.clone(),
            env_steps: ck.state.phase_env_steps,
            updates: ck.state.phase_updates,
            entered: !ck.state.phase_complete,
        };
        if phase.entered {
            // The checkpoint's replay was filtered when the phase was entered; a learner that
            // was refining its constraints (its active set says so) goes on refining, its masks
            // taking a fresh copy of the constraint nets here, before the next scheduled one.
            let refine = learner.active().len() > 1;
            if refine
                && cfg.filter_online
                && unfiltered.is_none()
                && phase.name != Phase::Pretrain.name()
            {
                tracing::warn!(
                    checkpoint = dir,
                    "the checkpoint has no unfiltered replay (older format): the refined \
                     constraints go on training on the filtered one"
                );
            }
            enter_phase(
                &mut learner,
                &mut replay,
                &mut unfiltered,
                &phase.name,
                &cfg,
                false,
                refine,
            )?;
        }
        tracing::info!(
            checkpoint = dir,
            phase = phase.name,
            replay = replay.len(),
            "learner resumed"
        );
    }

    // A deterministic run follows its schedule from its start with its first learner; one that
    // takes over (a restart, a resume) cannot know what its predecessor took in, so it runs
    // free, and its weights, which carry no round, tell the actors to run free as well.
    let rounds = match run_cfg.schedule() {
        Some(schedule) if reg.learners_before == 0 && reg.resume_checkpoint.is_none() => {
            tracing::info!(
                actors = schedule.actors(),
                envs_per_actor = schedule.envs_per_actor(),
                "deterministic: following the run's schedule of rounds"
            );
            Some(Rounds::new(schedule))
        }
        Some(_) => {
            tracing::warn!(
                learners_before = reg.learners_before,
                resumed = reg.resume_checkpoint.is_some(),
                "the run is deterministic, but this learner takes over from another (or resumes a \
                 checkpoint): it runs free, and so will the actors; from here on the run is not a \
                 function of its seed"
            );
            None
        }
        None => None,
    };

    let shared = Arc::new(Shared::default());
    *shared.control.lock().expect("fresh") = reg.control.clone().unwrap_or_default();
    let heartbeat = {
        let shared = shared.clone();
        let (run_id, token, timeout) =
            (run_id.clone(), args.token.clone(), args.coordinator_timeout);
        std::thread::Builder::new().name("heartbeat".into()).spawn(move || {
            let mut last_ok = Instant::now();
            while !shared.stop.load(Ordering::SeqCst) {
                let mut report = shared.report.lock().expect("report").clone();
                report.run_id = run_id.clone();
                report.token = token.expose().to_owned();
                match rt.block_on(async {
                    tokio::time::timeout(Duration::from_secs(2), client.learner_heartbeat(report)).await
                }) {
                    Ok(Ok(reply)) => {
                        last_ok = Instant::now();
                        *shared.control.lock().expect("control") = reply.into_inner();
                    }
                    Ok(Err(status)) if matches!(status.code(), tonic::Code::InvalidArgument | tonic::Code::Unauthenticated) => {
                        tracing::error!(%status, "the coordinator rejected this learner; stopping");
                        shared.control.lock().expect("control").stop = true;
                    }
                    _ => {}
                }
                if last_ok.elapsed() > timeout {
                    tracing::error!("no coordinator for {timeout:?}; stopping");
                    shared.control.lock().expect("control").stop = true;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        })?
    };

    let result = train_loop(TrainLoop {
        learner: &mut learner,
        replay: &mut replay,
        unfiltered: &mut unfiltered,
        cfg: &cfg,
        ports,
        shared: &shared,
        version: &mut version,
        phase: &mut phase,
        checkpoint_root: args.checkpoint_dir.clone(),
        checkpoint_every: Duration::from_secs(run_cfg.file.supervision.checkpoint_every_s),
        rounds,
    });
    if let Err(e) = &result {
        // Tell the coordinator why before going (it restarts the learner or fails the run).
        shared.report.lock().expect("report").error = Some(format!("{e:#}"));
        std::thread::sleep(Duration::from_millis(500));
    }
    shared.stop.store(true, Ordering::SeqCst);
    let _ = heartbeat.join();
    result
}

/// The learner's view of the phase it trains in.
#[derive(Debug, Default, Clone)]
struct PhaseState {
    name: String,
    env_steps: u64,
    updates: u64,
    /// Training for `name` was set up (constraints frozen, data filtered).
    entered: bool,
}

fn phase_name(control: &LearnerControl) -> String {
    Phase::from_pb(control.phase, control.level).map_or_else(String::new, Phase::name)
}

/// Sets the learner up for a training phase: all subtasks in pre-training; in `adapt[k]`, the
/// higher levels installed as constraints (frozen, or with `refine` trained on and followed),
/// and, with `filter`, the retained data filtered to their indifference spaces. A filtering
/// entry also sets `unfiltered`: with `refine`, the replay as it was before the filter (the
/// refined constraints train on it); without, none.
fn enter_phase(
    learner: &mut Learner,
    replay: &mut ReplayBuffer,
    unfiltered: &mut Option<ReplayBuffer>,
    name: &str,
    cfg: &LearnerConfig,
    filter: bool,
    refine: bool,
) -> Result<()> {
    let phase = Phase::parse(name);
    if phase == Some(Phase::Pretrain) {
        let all: Vec<usize> = (0..learner.spec().n_subtasks()).collect();
        learner.set_active(&all)?;
    } else if let Some(Phase::Adapt(k)) = phase {
        learner.begin_adaptation(k)?;
        if refine {
            learner.refine_constraints(k)?;
        }
        if filter {
            // Filtered by their own masks, the constraints' data would lose almost every
            // transition into what they guard, and refined on it they would forget its cost.
            *unfiltered = refine.then(|| replay.clone());
            let before = replay.len();
            *replay = learner.filter_to_constraints(
                replay,
                k,
                &mut Rng::derive(cfg.seed, 1000 + k as u64),
            )?;
            tracing::info!(
                level = k,
                before,
                kept = replay.len(),
                constraints_read_unfiltered = unfiltered.is_some(),
                "retained data filtered"
            );
        }
    }
    Ok(())
}

/// The checkpoint a (re)started learner continues from: the newest under `root` that verifies
/// and fits the phase the coordinator is in (a phase's end, or a mid-phase checkpoint of that
/// very phase). Corrupt ones are set aside, and said so; finding none is an error, never a
/// silent start from fresh nets.
fn open_resume_checkpoint(
    root: &std::path::Path,
    hint: &str,
    control_phase: &str,
) -> Result<checkpoint::Checkpoint> {
    let sel = checkpoint::newest_valid(root, |e| {
        let ck = checkpoint::read(&e.dir)?;
        let fits = ck.state.phase_complete
            || control_phase.is_empty()
            || ck.state.phase == control_phase
            || e.dir == std::path::Path::new(hint);
        if fits {
            Ok(ck)
        } else {
            Err(checkpoint::CheckpointError::Unsuitable {
                path: e.dir.clone(),
                message: format!(
                    "it is mid-phase {} but the run is in {control_phase}",
                    ck.state.phase
                ),
            })
        }
    })?;
    for (dir, why) in &sel.skipped {
        if matches!(why, checkpoint::CheckpointError::Unsuitable { .. }) {
            tracing::warn!(checkpoint = %dir.display(), %why, "not resuming from a mid-phase checkpoint of another phase");
            continue;
        }
        tracing::error!(checkpoint = %dir.display(), %why, "checkpoint is corrupt; falling back to an older one");
        match checkpoint::quarantine(dir) {
            Ok(to) => tracing::warn!(kept_as = %to.display(), "set the corrupt checkpoint aside"),
            Err(e) => tracing::warn!(error = %e, "could not set the corrupt checkpoint aside"),
        }
    }
    match sel.chosen {
        Some((dir, ck)) => {
            if !sel.skipped.is_empty() {
                tracing::warn!(checkpoint = %dir.display(), asked = hint, "resuming from an older checkpoint than asked");
            }
            Ok(ck)
        }
        None => bail!(
            "the coordinator asked to resume from {hint}, but no checkpoint under {} verifies \
             ({} tried); refusing to start from fresh nets",
            root.display(),
            sel.skipped.len()
        ),
    }
}

struct TrainLoop<'a> {
    learner: &'a mut Learner,
    replay: &'a mut ReplayBuffer,
    unfiltered: &'a mut Option<ReplayBuffer>,
    cfg: &'a LearnerConfig,
    ports: psqd_transport::LearnerPorts,
    shared: &'a Shared,
    version: &'a mut u64,
    phase: &'a mut PhaseState,
    checkpoint_root: PathBuf,
    checkpoint_every: Duration,
    /// A deterministic run's intake; `None`: free-running.
    rounds: Option<Rounds>,
}

impl TrainLoop<'_> {
    /// Rounds of the schedule taken in (deterministic runs): those the nets are trained
    /// through once the steps they bought are spent.
    fn trained_rounds(&self) -> Option<u64> {
        self.rounds.as_ref().map(Rounds::taken)
    }
}

fn train_loop(mut s: TrainLoop<'_>) -> Result<()> {
    let n = s.learner.spec().n_subtasks();
    let mut inbox: Vec<Transition> = Vec::with_capacity(crate::pacing::DRAIN_CHUNK);
    let mut pacer = Pacer::new(s.cfg.updates_per_env_step);
    let mut slice: u64 = 16;
    let mut losses: Vec<Option<f64>> = vec![None; n];
    let mut env_steps_per_subtask = vec![0u64; n];
    let mut last_publish = Instant::now() - Duration::from_secs(1);
    let mut published_updates = u64::MAX;
    let mut last_periodic = Instant::now();
    let mut written: Option<String> = None;
    let mut no_space: Option<WaitingForSpace> = None;
    let mut rate = RateMeter::default();
    let (mut obs, mut next_obs) = (Vec::new(), Vec::new());
    let mut passes: u64 = 0;
    // Deterministic runs: what the transport delivered, before it is staged; the rounds the
    // published weights were trained through; transitions from actors outside the schedule.
    let mut arrivals: Vec<Transition> = Vec::with_capacity(crate::pacing::DRAIN_CHUNK);
    let mut published_rounds: u64 = 0;
    let mut unscheduled: u64 = 0;
    loop {
        let control = s.shared.control.lock().expect("control").clone();
        let name = phase_name(&control);
        if control.stop {
            break;
        }
        let training = matches!(
            pb::Phase::try_from(control.phase),
            Ok(pb::Phase::Pretrain | pb::Phase::Adapt)
        );
        if !name.is_empty() && name != s.phase.name {
            // Phase ends wait for the owed steps (below); anything left here is said, not lost
            // silently.
            let forgiven = pacer.forgive();
            if forgiven > 0 {
                tracing::warn!(
                    phase = s.phase.name,
                    forgiven,
                    "the phase changed with gradient steps still owed for its transitions"
                );
            }
            *s.phase = PhaseState {
                name: name.clone(),
                ..PhaseState::default()
            };
            if let Some(r) = s.rounds.as_mut() {
                r.begin_phase(control.env_step_budget);
            }
            let st = s.ports.source.stats();
            tracing::info!(
                phase = name,
                batches = st.batches,
                transitions = st.transitions,
                rejected = st.rejected_batches,
                replay = s.replay.len(),
                "learner entered phase"
            );
        }
        if training && !s.phase.entered {
            let filter = control.offline || s.cfg.filter_online;
            let refine = !control.offline && s.cfg.refine_constraints;
            enter_phase(
                s.learner,
                s.replay,
                s.unfiltered,
                &name,
                s.cfg,
                filter,
                refine,
            )?;
            s.phase.entered = true;
        }
        // A checkpoint the coordinator asked for (the phase's budget is spent, or the run
        // stops): nothing more is taken in, and it is written once the gradient steps already
        // bought are spent, so it holds them.
        let can_train = training && s.replay.len() >= s.cfg.batch_size;
        let owes = can_train && !control.offline && pacer.owed() > 0;
        // On a full disk it waits, retrying, and trains no further: nothing the checkpoint
        // would hold is lost, and the run goes on once there is room.
        if let Some(tag) = &control.checkpoint {
            if written.as_deref() != Some(tag.as_str())
                && !owes
                && no_space.as_ref().is_none_or(|w| w.retry_due())
            {
                let complete = tag == &s.phase.name;
                match write_checkpoint(&mut s, tag, complete) {
                    Ok(info) => {
                        if no_space.take().is_some() {
                            tracing::info!(
                                tag,
                                "space again: the checkpoint waited for is written"
                            );
                        }
                        s.shared.report.lock().expect("report").checkpoint_written = Some(info);
                        written = Some(tag.clone());
                        if complete {
                            tracing::info!(
                                phase = s.phase.name,
                                transitions = s.phase.env_steps,
                                budget = control.env_step_budget,
                                gradient_steps = s.phase.updates,
                                "phase finished"
                            );
                        }
                    }
                    Err(e) if out_of_space(&e) => {
                        if no_space.as_ref().is_none_or(|w| w.tag != *tag) {
                            tracing::warn!(
                                error = %format!("{e:#}"),
                                tag,
                                retry_every_ms = SPACE_RETRY.as_millis() as u64,
                                "no space for a checkpoint: waiting for space, training paused"
                            );
                        }
                        no_space = Some(WaitingForSpace::new(tag));
                    }
                    Err(e) => return Err(e),
                }
            }
        } else if training
            && s.rounds.is_none()
            && !s.checkpoint_every.is_zero()
            && last_periodic.elapsed() >= s.checkpoint_every
        {
            periodic_checkpoint(&mut s)?;
            last_periodic = Instant::now();
        }

        // Take in what pacing allows (see `crate::pacing`); whatever is declined waits in the
        // transport's bounded queue, which holds the actors.
        let intake = if control.drain || control.phase == pb::Phase::Done as i32 {
            Intake::Drain
        } else if training && !control.offline && control.checkpoint.is_none() {
            Intake::train(control.env_step_budget, s.phase.env_steps)
        } else {
            Intake::Refuse
        };
        let room = pacer.room(intake);
        // Offline adaptation trains its gradient-step budget (without one, until its checkpoint
        // is asked for); online, what is owed.
        let offline_left = match control.update_budget {
            0 => u64::MAX,
            budget => budget.saturating_sub(s.phase.updates),
        };
        let work = if control.offline {
            can_train && control.checkpoint.is_none() && offline_left > 0
        } else {
            can_train && pacer.owed() > 0
        };
        inbox.clear();
        let got = if s.rounds.is_some() && matches!(intake, Intake::Train { .. }) {
            // The schedule: stage what arrives; take the next round in once the last one's
            // gradient steps are spent, after publishing the weights they made.
            let r = s.rounds.as_mut().expect("checked");
            if r.left_in_phase() > 0 {
                arrivals.clear();
                let wait = if work {
                    Duration::ZERO
                } else {
                    Duration::from_millis(20)
                };
                let n = s
                    .ports
                    .source
                    .recv(&mut arrivals, crate::pacing::DRAIN_CHUNK, wait)?;
                for t in &arrivals[..n] {
                    if let Err(e) = r.stage(t) {
                        unscheduled += 1;
                        if unscheduled == 1 {
                            tracing::warn!(error = %e, "not taken in");
                        }
                    }
                }
            } else if !work {
                std::thread::sleep(Duration::from_millis(20));
            }
            let r = s.rounds.as_mut().expect("checked");
            if pacer.owed() == 0 && r.next_ready() {
                // Rounds before the ready one are trained, and the ready one is held: its
                // global index counts the one and names the other.
                let trained = r.taken();
                if trained > published_rounds
                    && psqd_run::schedule::Schedule::may_publish(trained, trained)
                {
                    *s.version += 1;
                    let mut snap = s.learner.snapshot(*s.version);
                    snap.trained_rounds = Some(trained);
                    s.ports
                        .weights
                        .publish(*s.version, control.level, &snap.encode())?;
                    published_rounds = trained;
                    // The learner is exactly at the weights just published: the one place a
                    // deterministic run's periodic checkpoint may go without changing the run.
                    if !s.checkpoint_every.is_zero()
                        && last_periodic.elapsed() >= s.checkpoint_every
                    {
                        periodic_checkpoint(&mut s)?;
                        last_periodic = Instant::now();
                    }
                }
                s.rounds
                    .as_mut()
                    .expect("checked")
                    .take_next(&mut inbox)
                    .unwrap_or(0)
            } else {
                0
            }
        } else if room > 0 {
            let wait = if work {
                Duration::ZERO
            } else {
                Duration::from_millis(20)
            };
            let n = s.ports.source.recv(&mut inbox, room, wait)?;
            if intake == Intake::Drain
                && let Some(r) = s.rounds.as_mut()
            {
                // What waited for its round goes in with the rest.
                inbox.truncate(n);
                r.drain(&mut inbox);
                inbox.len()
            } else {
                n
            }
        } else {
            if !work {
                // Nothing to take in or to train: wait for the next control.
                std::thread::sleep(Duration::from_millis(20));
            }
            0
        };
        for t in &inbox[..got] {
            let dims = t.dims()?;
            let (od, ad, ns) = (dims.obs_dim(), dims.action_dim(), dims.n_subtasks());
            obs.clear();
            obs.extend_from_slice(&t.obs[..od]);
            next_obs.clear();
            next_obs.extend_from_slice(&t.next_obs[..od]);
            let terminals: [bool; psqd_core::wire::MAX_SUBTASKS] = t.terminals.map(|x| x != 0);
            for r in std::iter::once(&mut *s.replay).chain(s.unfiltered.as_mut()) {
                r.push(
                    &obs,
                    &t.action[..ad],
                    &t.rewards[..ns],
                    &terminals[..ns],
                    &next_obs,
                )?;
            }
        }
        if matches!(intake, Intake::Train { .. }) {
            s.phase.env_steps += got as u64;
            for i in s.learner.active() {
                env_steps_per_subtask[i] += got as u64;
            }
            pacer.took(got);
            // Updates start once the buffer holds a batch; nothing is owed for the data before.
            if s.replay.len() < s.cfg.batch_size {
                pacer.forgive();
            }
        }
        // Spend in slices of about 100 ms, so control and publishing stay responsive whether an
        // update takes 2 ms (point-nav) or 200 ms (a 256-wide arm net).
        let steps = if !training || s.replay.len() < s.cfg.batch_size {
            0
        } else if control.offline {
            if control.checkpoint.is_none() {
                slice.min(offline_left)
            } else {
                0
            }
        } else {
            pacer.owed().min(slice)
        };
        if steps > 0 {
            let t0 = Instant::now();
            let refined = s.unfiltered.as_ref().unwrap_or(&*s.replay);
            for r in s.learner.train_with(s.replay, refined, steps) {
                let r = r?;
                losses[r.subtask] = Some(f64::from(r.mean_q_loss));
            }
            let took = t0.elapsed();
            if took > Duration::from_millis(200) {
                slice = (slice / 2).max(1);
            } else if took < Duration::from_millis(50) && steps == slice {
                slice = (slice * 2).min(256);
            }
            rate.add(steps, took);
            if !control.offline {
                pacer.spent(steps);
            }
            s.phase.updates += steps;
        }
        // Weights out at most every 200 ms, when they changed (free-running; a deterministic
        // run publishes by its schedule, above).
        let total_updates: u64 = s.learner.trainers().iter().map(|t| t.steps()).sum();
        if s.rounds.is_none()
            && last_publish.elapsed() >= Duration::from_millis(200)
            && total_updates != published_updates
        {
            *s.version += 1;
            let payload = s.learner.snapshot(*s.version).encode();
            s.ports
                .weights
                .publish(*s.version, control.level, &payload)?;
            last_publish = Instant::now();
            published_updates = total_updates;
        }
        // The report the heartbeat sends next.
        let active = s.learner.active();
        passes += 1;
        let stats = s.ports.source.stats();
        let mut report = s.shared.report.lock().expect("report");
        // The loop's own counter: it stops moving when the loop hangs, whatever the heartbeat
        // thread does.
        report.progress = passes;
        report.rejected_batches = stats.rejected_batches.saturating_add(unscheduled);
        report.last_rejection = stats.last_rejection;
        report.replay_size = s.replay.len() as u64;
        report.weights_version = *s.version;
        report.updates_per_sec = rate.per_sec();
        report.phase_name = s.phase.name.clone();
        report.phase_env_steps = s.phase.env_steps;
        report.phase_updates = s.phase.updates;
        report.subtasks = s
            .learner
            .trainers()
            .iter()
            .enumerate()
            .map(|(i, t)| SubtaskProgress {
                name: t.name().to_owned(),
                priority: i as u32,
                epsilon: s.cfg.eps.get(i).map(|&e| f64::from(e)),
                env_steps: env_steps_per_subtask[i],
                updates: t.steps(),
                loss: losses[i],
                last_eval_return: None,
                last_eval_fallback_steps: None,
                frozen: training && !active.contains(&i),
            })
            .collect();
    }
    Ok(())
}

/// How often a checkpoint the coordinator asked for is tried again on a full disk.
const SPACE_RETRY: Duration = Duration::from_secs(1);

/// A checkpoint the coordinator asked for that a full disk could not take, and when it was
/// last tried.
struct WaitingForSpace {
    tag: String,
    tried: Instant,
}

impl WaitingForSpace {
    fn new(tag: &str) -> Self {
        Self {
            tag: tag.to_owned(),
            tried: Instant::now(),
        }
    }

    fn retry_due(&self) -> bool {
        self.tried.elapsed() >= SPACE_RETRY
    }
}

/// A periodic checkpoint: one that a full disk cannot write is skipped, with a warning, and
/// training goes on (the phase's end writes one again; until then a restart resumes from the
/// last one written). Any other failure is the learner's.
fn periodic_checkpoint(s: &mut TrainLoop<'_>) -> Result<()> {
    match write_checkpoint(s, "periodic", false) {
        Ok(info) => {
            tracing::debug!(path = info.path, "periodic checkpoint");
            Ok(())
        }
        Err(e) if out_of_space(&e) => {
            tracing::warn!(error = %format!("{e:#}"), "no space for a periodic checkpoint: skipped, training goes on");
            Ok(())
        }
        Err(e) => Err(e),
    }
}

/// Whether `e` comes from a full disk or a spent quota.
fn out_of_space(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        cause.downcast_ref::<std::io::Error>().is_some_and(|io| {
            io.kind() == std::io::ErrorKind::StorageFull
                || matches!(io.raw_os_error(), Some(libc::ENOSPC | libc::EDQUOT))
        })
    })
}

fn write_checkpoint(
    s: &mut TrainLoop<'_>,
    tag: &str,
    complete: bool,
) -> Result<pb::CheckpointInfo> {
    // A diverged update never reaches a checkpoint: a restart resumes from the last sound one.
    if let Some(why) = s.learner.unsound() {
        bail!("refusing to write checkpoint {tag:?}: {why}");
    }
    // A deterministic run's periodic checkpoint is written at the weights it just published,
    // under their version, so that it changes nothing the run does after; any other takes the
    // next version, and only once it is written, so that a write a full disk refused changes
    // nothing either.
    let scheduled_periodic = s.rounds.is_some() && tag == "periodic";
    let version = if scheduled_periodic {
        *s.version
    } else {
        *s.version + 1
    };
    let mut weights = s.learner.snapshot(version);
    weights.trained_rounds = s.trained_rounds();
    let state = CheckpointState {
        format: CHECKPOINT_FORMAT,
        phase: s.phase.name.clone(),
        phase_complete: complete,
        phase_env_steps: s.phase.env_steps,
        phase_updates: s.phase.updates,
        updates: s.learner.trainers().iter().map(|t| t.steps()).collect(),
        weights_version: version,
        // No wall clock in a deterministic run's checkpoints, so that reruns are byte-identical.
        unix_ms: if s.rounds.is_some() { 0 } else { unix_ms() },
    };
    let learner_state = s.learner.save_state();
    let dir = checkpoint::write_with(
        &s.checkpoint_root,
        tag,
        &state,
        &weights,
        s.replay,
        s.unfiltered.as_ref(),
        &learner_state,
    )?;
    *s.version = version;
    tracing::info!(tag, path = %dir.display(), replay = s.replay.len(), "checkpoint written");
    Ok(pb::CheckpointInfo {
        phase_name: tag.to_owned(),
        path: dir.display().to_string(),
        unix_ms: state.unix_ms,
        weights_version: version,
    })
}

/// Gradient steps per second over the last few seconds.
#[derive(Debug, Default)]
struct RateMeter {
    window: std::collections::VecDeque<(Instant, u64)>,
}

impl RateMeter {
    fn add(&mut self, steps: u64, _took: Duration) {
        let now = Instant::now();
        self.window.push_back((now, steps));
        while self
            .window
            .front()
            .is_some_and(|(t, _)| now.duration_since(*t) > Duration::from_secs(5))
        {
            self.window.pop_front();
        }
    }

    fn per_sec(&self) -> f64 {
        match (self.window.front(), self.window.back()) {
            (Some((a, _)), Some((b, _))) if b > a => {
                let steps: u64 = self.window.iter().skip(1).map(|(_, s)| s).sum();
                steps as f64 / b.duration_since(*a).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_run::config::learner::ValueEstimator;

    /// A full disk (ENOSPC) or a spent quota (EDQUOT), however deep in the error's causes, is
    /// what a periodic checkpoint skips; anything else is not.
    #[test]
    fn a_full_disk_is_told_apart_from_other_failures() {
        let wrapped = |io: std::io::Error| -> anyhow::Error {
            anyhow::Error::new(checkpoint::CheckpointError::Io {
                path: "/x".into(),
                source: io,
            })
            .context("writing checkpoint periodic")
        };
        assert!(out_of_space(&wrapped(std::io::Error::from_raw_os_error(
            libc::ENOSPC
        ))));
        assert!(out_of_space(&wrapped(std::io::Error::from_raw_os_error(
            libc::EDQUOT
        ))));
        assert!(out_of_space(&wrapped(
            std::io::ErrorKind::StorageFull.into()
        )));
        assert!(!out_of_space(&wrapped(std::io::Error::from_raw_os_error(
            libc::EACCES
        ))));
        assert!(!out_of_space(&anyhow::anyhow!(
            "refusing to write checkpoint: a NaN"
        )));
    }

    /// The learner reads each subtask's ε and value estimator from `[[subtasks]]`, the rest from
    /// `[learner]`, as the coordinator writes them (`RunConfig::to_toml`); a constraint's
    /// `adapt_epsilon` is the slack it filters and backs up under.
    #[test]
    fn learner_config_takes_each_subtasks_estimator_and_epsilon() {
        let text = r#"
            seed = 3
            [[subtasks]]
            name = "obstacle"
            epsilon = 0.5
            value_estimator = "expected"
            [[subtasks]]
            name = "top_reach"
            epsilon = 1.0
            adapt_epsilon = 1.25
            [[subtasks]]
            name = "side_reach"
            [learner]
            value_estimator = "grid"
            q_lr = 0.002
        "#;
        let cfg = learner_config(&RunConfig::from_toml(text, &[]).unwrap());
        assert_eq!(cfg.eps, [0.5, 1.25]);
        assert_eq!(cfg.q_lr, 0.002);
        assert_eq!(
            (0..3)
                .map(|i| cfg.value_estimator_of(i))
                .collect::<Vec<_>>(),
            [
                ValueEstimator::Expected,
                ValueEstimator::Grid,
                ValueEstimator::Grid
            ]
        );
        assert_eq!(cfg.for_subtask(0).value_estimator, ValueEstimator::Expected);
        assert_eq!(cfg.seed, LearnerConfig::default().seeded_by_run(3).seed);
        // Without per-subtask estimators every subtask uses [learner]'s.
        let plain =
            RunConfig::from_toml(&text.replace("value_estimator = \"expected\"", ""), &[]).unwrap();
        let cfg = learner_config(&plain);
        assert!(cfg.subtask_value_estimators.is_empty());
        assert_eq!(cfg.value_estimator_of(0), ValueEstimator::Grid);
    }

    /// Entering `adapt[2]` drops the retained transitions outside `Q_1`'s indifference space
    /// when `filter_online` is on (the default), and keeps them all when it is off; pre-training
    /// never filters. `Q_1` is trained with γ = 0 on `r_1 = 10·a_0`, so with ε = 1 only actions
    /// with `a_0` near the right edge are indifferent (`trainer.rs` checks the filter itself).
    #[test]
    fn online_adaptation_starts_from_the_filtered_replay() {
        use crate::trainer::tests::trained_on_right_edge;
        let (trained, full) = trained_on_right_edge();
        let cfg = trained.config().clone();
        assert!(cfg.filter_online, "the default filters");
        let enter_refining = |name: &str, filter: bool, refine: bool| {
            let mut l = trained.clone();
            let mut replay = full.clone();
            let mut unfiltered = None;
            enter_phase(
                &mut l,
                &mut replay,
                &mut unfiltered,
                name,
                &cfg,
                filter,
                refine,
            )
            .unwrap();
            (replay, unfiltered)
        };
        let enter = |name: &str, filter: bool| {
            let (replay, unfiltered) = enter_refining(name, filter, false);
            assert!(
                unfiltered.is_none(),
                "only a refinement keeps the unfiltered replay"
            );
            replay
        };
        let filtered = enter("adapt[2]", cfg.filter_online);
        assert!(
            filtered.len() < full.len() / 4 && !filtered.is_empty(),
            "kept {} of {}",
            filtered.len(),
            full.len()
        );
        for i in 0..filtered.len() {
            assert!(filtered.obs_action(i).1[0] > 0.7);
        }
        assert_eq!(enter("adapt[2]", false).len(), full.len());
        assert_eq!(enter("pretrain", cfg.filter_online).len(), full.len());
        // Refining `Q_1`, the learner keeps the replay as it was for it, the collisions of a
        // safety constraint included; the adapted level gets the filtered one.
        let (adapted, unfiltered) = enter_refining("adapt[2]", true, true);
        assert_eq!(adapted.to_bytes(), filtered.to_bytes());
        assert_eq!(unfiltered.expect("kept").to_bytes(), full.to_bytes());
        // Unfiltered anyway: nothing to keep twice.
        let (adapted, unfiltered) = enter_refining("adapt[2]", false, true);
        assert_eq!(adapted.len(), full.len());
        assert!(unfiltered.is_none());
    }
}
