//! `actor run`: the actor process of a psqd run.
//!
//! It registers with the coordinator, opens its transition sink and weights subscriber, and then
//! steps its environment for as long as the run lasts: acting uniformly at random for the
//! warm-up episodes, then with the policy the coordinator names (one subtask's Boltzmann policy
//! in pre-training, the level-k arbiter in adaptation) built from the newest weights snapshot.
//! Every transition carries the whole reward vector in the run's priority order.
//!
//! The environment loop runs on the main thread; a heartbeat thread reports progress and
//! fetches the current [`ActorControl`]. An actor that loses its coordinator for longer than
//! the heartbeat timeout exits, so no actor outlives its run.

use crate::env::served::ServedEnvs;
use crate::env::vec_env::{Local, Start, VecEnv};
use crate::env::{EnvError, make_env};
use anyhow::{Context, Result, bail};
use psqd_core::acting::PolicyRecipe;
use psqd_core::policy::ArbiterPolicy;
use psqd_core::secret::Secret;
use psqd_core::weights::WeightsSnapshot;
use psqd_core::wire::TransitionParts;
use psqd_core::{Rng, Transition, WireDims};
use psqd_proto::v1::coordinator_client::CoordinatorClient;
use psqd_proto::v1::{self as pb, ActorControl, ActorReport, RegisterActorRequest};
use psqd_run::Phase;
use psqd_run::RunConfig;
use psqd_run::acting::{Slack, recipe};
use psqd_run::schedule::Schedule;
use psqd_run::task::Reward;
use psqd_transport::control::join_run;
use psqd_transport::grpc::ActorCredential;
use psqd_transport::{TransitionSink, TransportConfig, TransportKind, WeightsSubscriber};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How to reach the run. Its `Debug` prints no secret.
#[derive(Debug, Clone)]
pub struct ActorArgs {
    /// The coordinator's address, `HOST:PORT` or a URL.
    pub coordinator: String,
    /// The run to join; asked from the coordinator when absent.
    pub run_id: Option<String>,
    pub token: Secret,
    /// The ticket of the slot the coordinator's supervisor started this process for (a
    /// spawned actor only): without it, that slot refuses the actor.
    pub ticket: Option<psqd_core::secret::Secret>,
    /// The run's CA, when its servers serve TLS.
    pub ca: Option<std::path::PathBuf>,
    /// Without a CA, reach a coordinator or learner beyond loopback in clear text anyway (the
    /// run's `insecure = true` also lets the learner be reached so).
    pub insecure: bool,
    /// Rejoin under this id (a restarted actor).
    pub actor_id: Option<u32>,
    /// The learner's address, instead of the one the coordinator names.
    pub learner: Option<String>,
    /// Give up when the coordinator has not answered for this long.
    pub coordinator_timeout: Duration,
}

/// Progress shared between the environment loop and the heartbeat thread.
#[derive(Debug, Default)]
struct Shared {
    /// Passes of the acting loop (stepping or paused): the heartbeat carries it, so a loop that
    /// hangs shows as stuck even while the heartbeat thread runs.
    progress: AtomicU64,
    /// The acting loop is inside a send, waiting for the learner to take the batch.
    waiting_on_learner: AtomicBool,
    env_steps: AtomicU64,
    episodes: AtomicU64,
    weights_version: AtomicU64,
    stop: AtomicBool,
    /// The acting loop ended cleanly: everything sent was taken in (the last report says so).
    finished: AtomicBool,
    /// Sum and count of finished episodes' returns per subtask since the last report.
    returns: Mutex<(Vec<f64>, u64)>,
    control: Mutex<ActorControl>,
}

/// Set by SIGTERM: stop as if the coordinator had said so (flush, close, report).
static TERMINATED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigterm(_: libc::c_int) {
    if TERMINATED.swap(true, Ordering::SeqCst) {
        // A second SIGTERM: exit at once.
        // SAFETY: _exit is async-signal-safe.
        unsafe { libc::_exit(143) };
    }
}

/// SIGTERM (a process supervisor or a cluster stopping the actor) ends the acting loop
/// cleanly: what was collected is delivered before the actor exits.
fn stop_on_sigterm() {
    // SAFETY: installs a handler that only stores to an atomic (or calls _exit).
    unsafe {
        libc::signal(libc::SIGTERM, on_sigterm as *const () as libc::sighandler_t);
    }
}

/// Runs the actor until the coordinator says stop (exit 0) or an error ends it.
pub fn run_actor(args: ActorArgs) -> Result<()> {
    stop_on_sigterm();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let tls = psqd_transport::tls::ClientTls::read_opt(args.ca.as_deref())?;
    let Some(joined) = rt.block_on(until_sigterm(join_and_register(&args, tls.as_ref()))) else {
        tracing::info!(
            coordinator = args.coordinator,
            "SIGTERM while waiting to join the run: stopping"
        );
        return Ok(());
    };
    let (client, run_id, request, reg) = joined?;
    let actor_id = reg.actor_id;
    // What makes this process the actor `actor_id`: its heartbeats and its stream to the
    // learner show it, and joining again renews it.
    let credential = ActorCredential::new(Secret::new(reg.actor_credential.clone()));
    // A coordinator that restarted (and resumed the run) knows this actor no longer: the
    // heartbeat registers again with this request, under the same id.
    let rejoin = RegisterActorRequest {
        actor_id: Some(actor_id),
        ..request.clone()
    };
    let run_cfg =
        RunConfig::from_toml(&reg.config_toml, &[]).context("the run's config is not readable")?;
    let mut env: Box<dyn VecEnv> = if run_cfg.file.env_server.is_served() {
        let server = &run_cfg.file.env_server;
        Box::new(ServedEnvs::connect(
            server,
            &run_cfg.file.env,
            server.num_envs,
        )?)
    } else {
        Box::new(Local::new(1, || make_env(&run_cfg.file.env))?)
    };
    let run_spec = run_cfg.spec.clone();
    let rewards = run_cfg.task.rewards.clone();
    let kind = match pb::TransportKind::try_from(reg.transport) {
        Ok(pb::TransportKind::Shm) => TransportKind::Shm,
        Ok(pb::TransportKind::Grpc) => TransportKind::Grpc,
        _ => bail!("the coordinator named no transport"),
    };
    let mut tcfg = TransportConfig::of_run(&run_id, &run_cfg, kind)?;
    if kind == TransportKind::Grpc {
        tcfg.grpc.learner_addr = args
            .learner
            .clone()
            .unwrap_or_else(|| reg.learner_addr.clone());
        tcfg.grpc.client_tls = tls.clone();
        tcfg.grpc.insecure = args.insecure || run_cfg.file.insecure;
        tcfg.grpc.token = (!args.token.is_empty()).then(|| args.token.clone());
        tcfg.grpc.actor_credential = Some(credential.clone());
        // A learner lost (restarted, a link down) is waited for as long as the coordinator is.
        tcfg.grpc.reconnect_timeout = args.coordinator_timeout;
    }
    let ports = psqd_transport::open_actor(&tcfg, actor_id).context("opening the transport")?;
    tracing::info!(actor_id, run_id, transport = %kind, env = run_cfg.file.env, "actor joined the run");

    let shared = Arc::new(Shared::default());
    *shared.control.lock().expect("fresh mutex") = reg.control.unwrap_or_default();
    let heartbeat = {
        let shared = shared.clone();
        let who = Who {
            run_id: run_id.clone(),
            token: args.token.expose().to_owned(),
            actor_id,
            credential,
            rejoin,
        };
        let period = Duration::from_millis(run_cfg.file.actor.heartbeat_ms);
        let timeout = args.coordinator_timeout;
        std::thread::Builder::new()
            .name("heartbeat".into())
            .spawn(move || heartbeat_loop(rt, client, &who, &shared, period, timeout))?
    };
    // Actors act in pre-training (no mask) and in adaptation, under the training slack.
    let recipe = recipe(&run_cfg, Slack::Training);
    let mut actor = ActorLoop {
        actor_id,
        env: env.as_mut(),
        dims: WireDims::from_spec(&run_spec)?,
        rewards,
        recipe,
        warmup_episodes: run_cfg.file.budgets.warmup_episodes,
        exploring_starts: run_cfg.file.budgets.exploring_starts,
        pretrain_arbiter_share: run_cfg.file.budgets.pretrain_arbiter_share,
        train_episode_steps: run_cfg.file.budgets.train_episode_steps,
        rng: Rng::derive(reg.seed, u64::from(actor_id)),
        seed: reg.seed,
        batch: Vec::with_capacity(reg.batch_size.max(1) as usize),
        batch_size: reg.batch_size.max(1) as usize,
        scheduled: run_cfg.schedule().map(|schedule| Scheduled {
            schedule,
            cfg: run_cfg.clone(),
            phase: None,
            base: 0,
            round: 0,
            left: 0,
            slipped: false,
        }),
    };
    let result = actor.run(ports.sink, ports.weights, &shared);
    shared.finished.store(result.is_ok(), Ordering::SeqCst);
    shared.stop.store(true, Ordering::SeqCst);
    let _ = heartbeat.join();
    result
}

/// `fut`'s output, or `None` once SIGTERM comes first (what `fut` was waiting for is dropped).
async fn until_sigterm<T>(fut: impl std::future::Future<Output = T>) -> Option<T> {
    let sigterm = async {
        while !TERMINATED.load(Ordering::SeqCst) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    tokio::select! {
        out = fut => Some(out),
        () = sigterm => None,
    }
}

/// Reaches the coordinator and registers with it, each retried for up to
/// `--coordinator-timeout-s`: the client, the run's id, the registration (repeated when
/// rejoining) and the coordinator's answer.
async fn join_and_register(
    args: &ActorArgs,
    tls: Option<&psqd_transport::tls::ClientTls>,
) -> Result<(
    CoordinatorClient<tonic::transport::Channel>,
    String,
    RegisterActorRequest,
    pb::RegisterActorResponse,
)> {
    let (mut client, run_id) = join_run(
        &args.coordinator,
        tls,
        args.insecure,
        args.run_id.as_deref(),
        args.coordinator_timeout,
    )
    .await?;
    let request = RegisterActorRequest {
        run_id: run_id.clone(),
        token: args.token.expose().to_owned(),
        actor_id: args.actor_id,
        pid: std::process::id(),
        host: hostname(),
        transports: vec![
            pb::TransportKind::Shm as i32,
            pb::TransportKind::Grpc as i32,
        ],
        actor_credential: args
            .ticket
            .as_ref()
            .map(|t| t.expose().to_owned())
            .unwrap_or_default(),
    };
    let reg = register(&mut client, request.clone(), args.coordinator_timeout)
        .await
        .context("the coordinator refused to register this actor")?;
    Ok((client, run_id, request, reg))
}

/// Registers with the coordinator. A refusal that says "retry" (`UNAVAILABLE`: over gRPC the
/// learner, whose address the actor needs, has not registered yet) is retried with backoff until
/// `deadline` has passed; any other refusal is final.
async fn register(
    client: &mut CoordinatorClient<tonic::transport::Channel>,
    request: RegisterActorRequest,
    deadline: Duration,
) -> Result<pb::RegisterActorResponse, tonic::Status> {
    let started = Instant::now();
    let mut backoff = Duration::from_millis(20);
    loop {
        match client.register_actor(request.clone()).await {
            Ok(reply) => return Ok(reply.into_inner()),
            Err(status)
                if status.code() == tonic::Code::Unavailable && started.elapsed() < deadline =>
            {
                tracing::info!(%status, "registration refused for now; retrying");
                tokio::time::sleep(backoff.min(deadline.saturating_sub(started.elapsed()))).await;
                backoff = (backoff * 2).min(Duration::from_secs(1));
            }
            Err(status) => return Err(status),
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

/// Who the heartbeat speaks for.
struct Who {
    run_id: String,
    token: String,
    actor_id: u32,
    /// Its current credential, renewed when it joins again.
    credential: ActorCredential,
    /// The registration to repeat when the coordinator no longer knows this actor.
    rejoin: RegisterActorRequest,
}

/// This actor's report as of now; `recent_returns` drains the returns since the last one.
fn report(who: &Who, shared: &Shared) -> ActorReport {
    let recent_returns = {
        let mut r = shared.returns.lock().expect("returns lock");
        let (sums, count) = &mut *r;
        let out = if *count > 0 {
            sums.iter().map(|s| s / *count as f64).collect()
        } else {
            Vec::new()
        };
        sums.iter_mut().for_each(|s| *s = 0.0);
        *count = 0;
        out
    };
    ActorReport {
        run_id: who.run_id.clone(),
        token: who.token.clone(),
        actor_id: who.actor_id,
        actor_credential: who.credential.get().expose().to_owned(),
        progress: shared.progress.load(Ordering::Relaxed),
        waiting_on_learner: shared.waiting_on_learner.load(Ordering::Relaxed),
        env_steps: shared.env_steps.load(Ordering::Relaxed),
        episodes: shared.episodes.load(Ordering::Relaxed),
        weights_version: shared.weights_version.load(Ordering::Relaxed),
        recent_returns,
        finished: false,
    }
}

/// Reports to the coordinator every `period` and keeps the control it answers. While the
/// coordinator does not answer (a restart, a link down) it keeps trying, backing off to 2 s,
/// and the actor acts on with the last control; after `timeout` without an answer it stops the
/// actor. A coordinator that no longer knows this actor (it restarted) is joined again under the
/// same id. The last report, once the acting loop has finished, says so.
fn heartbeat_loop(
    rt: tokio::runtime::Runtime,
    mut client: CoordinatorClient<tonic::transport::Channel>,
    who: &Who,
    shared: &Shared,
    period: Duration,
    timeout: Duration,
) {
    let actor_id = who.actor_id;
    let call_timeout = period.max(Duration::from_secs(1));
    let mut last_ok = Instant::now();
    let mut pause = period;
    let mut lost = false;
    while !shared.stop.load(Ordering::SeqCst) {
        let report = report(who, shared);
        let answer = rt.block_on(async {
            tokio::time::timeout(call_timeout, client.actor_heartbeat(report)).await
        });
        match answer {
            Ok(Ok(reply)) => {
                if lost {
                    tracing::info!(actor_id, "the coordinator answers again");
                    lost = false;
                }
                last_ok = Instant::now();
                pause = period;
                *shared.control.lock().expect("control lock") = reply.into_inner();
            }
            Ok(Err(status)) if status.code() == tonic::Code::InvalidArgument => {
                // Unknown to the coordinator: join again under this id, or stop.
                let rejoin = RegisterActorRequest {
                    actor_credential: who.credential.get().expose().to_owned(),
                    ..who.rejoin.clone()
                };
                match rt.block_on(async {
                    tokio::time::timeout(call_timeout, client.register_actor(rejoin)).await
                }) {
                    Ok(Ok(reg)) if reg.get_ref().actor_id == actor_id => {
                        tracing::info!(actor_id, "joined the run again");
                        who.credential
                            .set(Secret::new(reg.into_inner().actor_credential));
                        last_ok = Instant::now();
                    }
                    other => {
                        let why = match other {
                            Ok(Err(s)) => s.to_string(),
                            _ => status.to_string(),
                        };
                        tracing::error!(actor_id, %why, "the coordinator rejected this actor; stopping");
                        shared.control.lock().expect("control lock").stop = true;
                    }
                }
            }
            Ok(Err(status))
                if matches!(
                    status.code(),
                    tonic::Code::Unauthenticated | tonic::Code::PermissionDenied
                ) =>
            {
                tracing::error!(actor_id, %status, "the coordinator rejected this actor; stopping");
                shared.control.lock().expect("control lock").stop = true;
            }
            _ => {
                if !lost {
                    tracing::warn!(actor_id, "no answer from the coordinator; retrying");
                    lost = true;
                }
                pause = (pause * 2).min(Duration::from_secs(2)).max(period);
            }
        }
        if last_ok.elapsed() > timeout {
            tracing::error!(actor_id, "no coordinator for {timeout:?}; stopping");
            shared.control.lock().expect("control lock").stop = true;
        }
        std::thread::sleep(pause);
    }
    if shared.finished.load(Ordering::SeqCst) {
        let mut last = report(who, shared);
        last.finished = true;
        let _ = rt.block_on(async {
            tokio::time::timeout(call_timeout, client.actor_heartbeat(last)).await
        });
    }
}

/// What the actor acts with right now.
#[derive(Debug, Clone, PartialEq)]
enum Acting {
    Uniform,
    /// Subtask indices whose nets form the arbiter (`[j]` or `[0, …, k−1]`).
    Levels(Vec<usize>),
}

/// Which policy acts this step, and which subtask's terminal ends the episode
/// (`docs/algorithm.md`, "Phases"), for a run of `n` subtasks: uniform in the warm-up (or when
/// told); in pre-training the arbiter over all `n` in an arbiter episode, else the subtask the
/// coordinator assigned; in adaptation the arbiter of the current level.
fn choose_acting(
    control: &ActorControl,
    n: usize,
    warmup: bool,
    arbiter_episode: bool,
) -> (Acting, usize) {
    let pretrain = control.phase == pb::Phase::Pretrain as i32;
    if control.uniform_random || warmup {
        let j = control.acting_subtask.map_or(0, |j| j as usize).min(n - 1);
        (Acting::Uniform, j)
    } else if arbiter_episode && pretrain {
        (Acting::Levels((0..n).collect()), 0)
    } else if let Some(j) = control.acting_subtask {
        let j = (j as usize).min(n - 1);
        (Acting::Levels(vec![j]), j)
    } else {
        (
            Acting::Levels((0..(control.level as usize).clamp(1, n)).collect()),
            0,
        )
    }
}

struct ActorLoop<'a> {
    actor_id: u32,
    env: &'a mut dyn VecEnv,
    dims: WireDims,
    rewards: Vec<Reward>,
    recipe: PolicyRecipe,
    warmup_episodes: u64,
    /// The fraction of episodes that start uniformly over the free state space.
    exploring_starts: f64,
    /// The fraction of pre-training episodes after the warm-up played with the level-`n`
    /// arbiter (the zero-shot agent) rather than this actor's subtask.
    pretrain_arbiter_share: f64,
    /// Training episodes end (truncated, not terminal) after this many steps; 0: at the
    /// environment's horizon.
    train_episode_steps: u32,
    rng: Rng,
    seed: u64,
    batch: Vec<Transition>,
    batch_size: usize,
    /// A deterministic run's schedule and where this actor is in it; `None`: free-running.
    scheduled: Option<Scheduled>,
}

/// Where an actor of a deterministic run is in its schedule (`psqd_run::schedule`).
struct Scheduled {
    schedule: Schedule,
    cfg: RunConfig,
    /// The training phase whose share is being played.
    phase: Option<Phase>,
    /// Global index of that phase's first round.
    base: u64,
    /// Its round being played (or next), counted from the phase's start.
    round: u64,
    /// Vector steps left in that round's chunk (0: the chunk is not begun).
    left: u64,
    /// The run was seen off its schedule (said once).
    slipped: bool,
}

/// What a deterministic actor does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Turn {
    /// Step on in the current chunk.
    Step,
    /// Begin a chunk of global round `global`, acted with the weights trained through
    /// `weights` rounds (`None`: no weights, uniform actions).
    Begin { global: u64, weights: Option<u64> },
    /// The phase's share is played: send what is left, then wait for the next phase.
    Done,
}

impl Scheduled {
    /// The turn in training phase `phase`, moving to it first if it is new.
    fn turn(&mut self, phase: Phase, actor: u32) -> Turn {
        if self.phase != Some(phase) {
            if let Some(old) = self.phase {
                let rounds = self.schedule.rounds(self.cfg.env_step_budget(old));
                if self.round < rounds || self.left > 0 {
                    tracing::warn!(
                        actor,
                        from = %old,
                        to = %phase,
                        "the phase changed before this actor played its share: the run is off \
                         its schedule and no longer a function of its seed"
                    );
                }
            }
            // From the config, not counted along: an actor that joins mid-run (a restart) asks
            // for the weights its rounds name, not for none.
            self.base = self.first_round(phase);
            (self.phase, self.round, self.left) = (Some(phase), 0, 0);
        }
        if self.left > 0 {
            return Turn::Step;
        }
        let budget = self.cfg.env_step_budget(phase);
        // Empty chunks (a share that ran out before the phase's last round) are passed over.
        while self.round < self.schedule.rounds(budget) {
            let steps = self.schedule.take(budget, actor, self.round);
            if steps > 0 {
                self.left = steps;
                let global = self.base + self.round;
                return Turn::Begin {
                    global,
                    weights: Schedule::weights_for(global),
                };
            }
            self.round += 1;
        }
        Turn::Done
    }

    /// Global index of `phase`'s first round: the rounds of every training phase before it, in
    /// the run's order (offline phases have none).
    fn first_round(&self, phase: Phase) -> u64 {
        let n = self.cfg.n();
        let mut at = Phase::Pretrain;
        let mut rounds = 0;
        while at != phase && at.ordinal() < phase.ordinal() {
            rounds += self.schedule.rounds(self.cfg.env_step_budget(at));
            at = psqd_run::phase::successor(at, n);
        }
        rounds
    }

    /// One vector step of the chunk was played; true when that ended the chunk.
    fn stepped(&mut self) -> bool {
        self.left = self.left.saturating_sub(1);
        if self.left == 0 {
            self.round += 1;
            true
        } else {
            false
        }
    }
}

/// One environment instance's episode in flight.
struct Slot {
    obs: Vec<f32>,
    returns: Vec<f64>,
    /// The actor's count of episodes begun when this one began: its id and its seed.
    episode: u64,
    started: bool,
    /// This episode acts with the level-`n` arbiter although the phase is pre-training.
    arbiter: bool,
}

impl ActorLoop<'_> {
    fn run(
        &mut self,
        mut sink: Box<dyn TransitionSink>,
        mut weights: Box<dyn WeightsSubscriber>,
        shared: &Shared,
    ) -> Result<()> {
        let n = self.recipe.subtasks.len();
        let obs_dim = self.dims.obs_dim();
        let action_dim = self.dims.action_dim();
        let num_envs = self.env.num_envs();
        let mut snapshot: Option<WeightsSnapshot> = None;
        // The policies built from `snapshot`, one per way of acting in use.
        let mut policies: Vec<(Acting, ArbiterPolicy)> = Vec::new();
        let mut slots: Vec<Slot> = (0..num_envs)
            .map(|_| Slot {
                obs: vec![0.0f32; obs_dim],
                returns: vec![0.0f64; n],
                episode: 0,
                started: false,
                arbiter: false,
            })
            .collect();
        let mut actions = vec![0.0f32; num_envs * action_dim];
        let mut end_on = vec![0usize; num_envs];
        // The instances that begin an episode this step, and how: reset in one call.
        let mut starts: Vec<(usize, Start)> = Vec::with_capacity(num_envs);
        let mut rewards = vec![0.0f32; n];
        let mut terminals = vec![false; n];
        let mut begun: u64 = 0;
        let mut finished: u64 = 0;
        let mut arbiter_episodes = 0u64;
        let mut env_steps = 0u64;
        loop {
            shared.progress.fetch_add(1, Ordering::Relaxed);
            let control = *shared.control.lock().expect("control lock");
            if control.stop || TERMINATED.load(Ordering::Relaxed) {
                break;
            }
            // A deterministic run takes weights only where a chunk begins (below).
            if self.scheduled.is_none()
                && let Some(snap) = self.decoded(weights.try_latest()?, shared)
            {
                snapshot = Some(snap);
                policies.clear();
            }
            let training = matches!(
                pb::Phase::try_from(control.phase),
                Ok(pb::Phase::Pretrain | pb::Phase::Adapt)
            );
            if !training || control.paused {
                // Whatever was collected belongs to the phase that is ending: deliver it now.
                self.flush(sink.as_mut(), shared)?;
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
            let scheduled_phase = match self.scheduled {
                Some(_) => Phase::from_pb(control.phase, control.level),
                None => None,
            };
            if let Some(phase) = scheduled_phase {
                let sched = self.scheduled.as_mut().expect("scheduled");
                match sched.turn(phase, self.actor_id) {
                    Turn::Step => {}
                    Turn::Done => {
                        self.flush(sink.as_mut(), shared)?;
                        // Weights without a round say the learner runs free (one took over
                        // from another, which lost what it had staged): leave the schedule, or
                        // the phase would wait for transitions nobody sends.
                        if let Some(snap) = self.decoded(weights.try_latest()?, shared) {
                            self.leave_schedule_if_free(&snap);
                            snapshot = Some(snap);
                            policies.clear();
                        }
                        if self.scheduled.is_some() {
                            std::thread::sleep(Duration::from_millis(5));
                        }
                        continue;
                    }
                    Turn::Begin {
                        global,
                        weights: want,
                    } => {
                        let got =
                            self.scheduled_weights(weights.as_mut(), &mut snapshot, want, shared)?;
                        match got {
                            Some(true) => policies.clear(),
                            Some(false) => {}
                            // Stopping while waiting.
                            None => break,
                        }
                        if self.scheduled.is_none() {
                            // Weights without a round: the learner runs free; so does this actor
                            // from the next pass on.
                            continue;
                        }
                        tracing::trace!(actor_id = self.actor_id, global, "chunk begins");
                    }
                }
            }
            let pretrain = control.phase == pb::Phase::Pretrain as i32;
            let version = snapshot.as_ref().map_or(0, |s| s.version);
            // The episodes that begin now: each one's draws (the arbiter's share, then exploring
            // starts) in instance order, then one reset for them all. With one instance the
            // draws come in the order they always have: this episode's, then its first action's.
            starts.clear();
            for (i, slot) in slots.iter_mut().enumerate().filter(|(_, s)| !s.started) {
                slot.episode = begun + starts.len() as u64;
                // Drawn only when asked for, so that runs without it keep their random stream.
                slot.arbiter = pretrain
                    && slot.episode >= self.warmup_episodes
                    && self.pretrain_arbiter_share > 0.0
                    && self.rng.uniform_f64() < self.pretrain_arbiter_share;
                let seed = self.seed ^ (u64::from(self.actor_id) << 40) ^ slot.episode;
                let start = if self.exploring_starts > 0.0
                    && self.rng.uniform_f64() < self.exploring_starts
                {
                    Start::Uniform(seed)
                } else {
                    Start::Seed(seed)
                };
                starts.push((i, start));
            }
            let mut lost = None;
            if !starts.is_empty() {
                let reset = self.env.reset_many(&starts, &mut |i, first| {
                    slots[i].obs.copy_from_slice(first);
                });
                match reset {
                    Ok(()) => {
                        for &(i, _) in &starts {
                            let slot = &mut slots[i];
                            slot.returns.iter_mut().for_each(|r| *r = 0.0);
                            slot.started = true;
                            arbiter_episodes += u64::from(slot.arbiter);
                        }
                        begun += starts.len() as u64;
                    }
                    Err(EnvError::Restarted(why)) => lost = Some(why),
                    Err(e) => return Err(e.into()),
                }
            }
            for (i, slot) in slots.iter_mut().enumerate() {
                if lost.is_some() {
                    break;
                }
                let warmup = pretrain && slot.episode < self.warmup_episodes;
                let (acting, ends) = choose_acting(&control, n, warmup, slot.arbiter);
                end_on[i] = ends;
                let action = &mut actions[i * action_dim..(i + 1) * action_dim];
                match (&acting, &snapshot) {
                    (Acting::Levels(levels), Some(snap)) => {
                        let k = match policies.iter().position(|(a, _)| a == &acting) {
                            Some(k) => k,
                            None => {
                                policies.push((acting.clone(), self.recipe.build(snap, levels)?));
                                policies.len() - 1
                            }
                        };
                        policies[k].1.act(&slot.obs, &mut self.rng, action)?;
                    }
                    // No weights yet (or warm-up): uniform over the action box.
                    _ => action
                        .iter_mut()
                        .for_each(|a| *a = self.rng.uniform_range(-1.0, 1.0)),
                }
            }
            let stepped = match lost {
                Some(why) => Err(EnvError::Restarted(why)),
                None => self.env.step(&actions),
            };
            match stepped {
                Ok(()) => {}
                Err(EnvError::Restarted(why)) => {
                    // The episodes in flight are gone; what they sent before stands.
                    tracing::warn!(actor_id = self.actor_id, %why, "every episode starts afresh");
                    slots.iter_mut().for_each(|s| s.started = false);
                    continue;
                }
                Err(e) => return Err(e.into()),
            }
            for (i, slot) in slots.iter_mut().enumerate() {
                let step_index = self.env.t_before(i);
                let step = self.env.outcome(i);
                for (j, r) in self.rewards.iter().enumerate() {
                    rewards[j] = r.of(step.rewards);
                    terminals[j] = r.terminal(step.terminals);
                    slot.returns[j] += f64::from(rewards[j]);
                }
                // A training episode cut short is truncated like one at the horizon: the
                // learner bootstraps through its last transition, and the next episode starts
                // afresh.
                let truncated = step.truncated
                    || self.train_episode_steps > 0 && step_index + 1 >= self.train_episode_steps;
                let t = Transition::new(
                    self.dims,
                    TransitionParts {
                        obs: &slot.obs,
                        next_obs: step.obs,
                        action: &actions[i * action_dim..(i + 1) * action_dim],
                        rewards: &rewards,
                        terminals: &terminals,
                        truncated,
                        actor_id: self.actor_id,
                        episode_id: slot.episode,
                        step: step_index,
                        weights_version: version,
                    },
                )?;
                slot.obs.copy_from_slice(step.obs);
                self.batch.push(t);
                env_steps += 1;
                shared.env_steps.store(env_steps, Ordering::Relaxed);
                if truncated || terminals[end_on[i]] || self.env.is_over(i) {
                    slot.started = false;
                    finished += 1;
                    shared.episodes.store(finished, Ordering::Relaxed);
                    let mut r = shared.returns.lock().expect("returns lock");
                    if r.0.len() != n {
                        r.0 = vec![0.0; n];
                    }
                    r.0.iter_mut().zip(&slot.returns).for_each(|(s, x)| *s += x);
                    r.1 += 1;
                }
                if self.batch.len() >= self.batch_size {
                    self.flush(sink.as_mut(), shared)?;
                }
            }
            // A chunk of the schedule goes out whole as soon as it is played: the learner's next
            // round waits for it.
            if let Some(sched) = self.scheduled.as_mut()
                && sched.stepped()
            {
                self.flush(sink.as_mut(), shared)?;
            }
        }
        self.flush(sink.as_mut(), shared)?;
        let stats = sink.close()?;
        tracing::info!(
            actor_id = self.actor_id,
            batches = stats.batches,
            transitions = stats.transitions,
            undelivered = stats.undelivered,
            reconnects = stats.reconnects,
            resent_batches = stats.resent_batches,
            pretrain_arbiter_episodes = arbiter_episodes,
            "actor stopped"
        );
        Ok(())
    }

    /// Makes `snapshot` the weights trained through `want` rounds (none: no weights), waiting
    /// for the learner to publish them. `Some(true)`: `snapshot` changed; `None`: the actor is
    /// stopping. Weights without a round mean the learner runs free (it took over from
    /// another): the actor then leaves its schedule too.
    fn scheduled_weights(
        &mut self,
        weights: &mut dyn WeightsSubscriber,
        snapshot: &mut Option<WeightsSnapshot>,
        want: Option<u64>,
        shared: &Shared,
    ) -> Result<Option<bool>> {
        let Some(want) = want else {
            return Ok(Some(false));
        };
        if let Some(held) = snapshot.as_ref().and_then(|s| s.trained_rounds)
            && held >= want
        {
            self.newer_than_scheduled(held, want);
            return Ok(Some(false));
        }
        loop {
            shared.progress.fetch_add(1, Ordering::Relaxed);
            let control = *shared.control.lock().expect("control lock");
            if control.stop || TERMINATED.load(Ordering::Relaxed) {
                return Ok(None);
            }
            let Some(snap) = self.decoded(weights.wait_newer(Duration::from_millis(50))?, shared)
            else {
                continue;
            };
            let free = self.leave_schedule_if_free(&snap);
            let rounds = snap.trained_rounds;
            *snapshot = Some(snap);
            if let Some(r) = rounds
                && r >= want
            {
                self.newer_than_scheduled(r, want);
                return Ok(Some(true));
            }
            if free {
                return Ok(Some(true));
            }
        }
    }

    /// Weights trained through more rounds than the chunk names: the learner cannot publish
    /// them on the schedule, so this actor (restarted) or the transport (a batch taken twice)
    /// is off it. Said once; the actor acts on with them.
    fn newer_than_scheduled(&mut self, rounds: u64, want: u64) {
        if rounds > want
            && let Some(sched) = self.scheduled.as_mut()
            && !std::mem::replace(&mut sched.slipped, true)
        {
            tracing::warn!(
                actor_id = self.actor_id,
                rounds,
                want,
                "weights trained through more rounds than this chunk names: the run is off its \
                 schedule and no longer a function of its seed"
            );
        }
    }

    /// The weights that came, decoded, their version reported; a corrupt blob is said and
    /// passed over.
    fn decoded(
        &self,
        got: Option<psqd_transport::WeightsSnapshot>,
        shared: &Shared,
    ) -> Option<WeightsSnapshot> {
        match WeightsSnapshot::decode(&got?.payload) {
            Ok(snap) => {
                shared
                    .weights_version
                    .store(snap.version, Ordering::Relaxed);
                Some(snap)
            }
            Err(e) => {
                tracing::warn!(actor_id = self.actor_id, error = %e, "ignoring a corrupt weights snapshot");
                None
            }
        }
    }

    /// Weights without a round say the learner runs free (it took over from another and
    /// cannot know what that one had staged): this actor leaves its schedule too. True when it
    /// did.
    fn leave_schedule_if_free(&mut self, snap: &WeightsSnapshot) -> bool {
        if self.scheduled.is_none() || snap.trained_rounds.is_some() {
            return false;
        }
        tracing::warn!(
            actor_id = self.actor_id,
            "the learner publishes weights off the schedule (it took over from another): this \
             actor runs free from here on"
        );
        self.scheduled = None;
        true
    }

    fn flush(&mut self, sink: &mut dyn TransitionSink, shared: &Shared) -> Result<()> {
        if !self.batch.is_empty() {
            // A send blocks while the learner's queue is full (its update ratio paces us).
            shared.waiting_on_learner.store(true, Ordering::Relaxed);
            let sent = sink.send(&self.batch);
            shared.waiting_on_learner.store(false, Ordering::Relaxed);
            shared.progress.fetch_add(1, Ordering::Relaxed);
            sent.context("sending transitions to the learner")?;
            self.batch.clear();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Actors act in adaptation under each constraint's `adapt_epsilon` where it has one, under
    /// its ε where not; the last subtask has no slack.
    #[test]
    fn actors_train_under_each_constraints_adaptation_slack() {
        let cfg = RunConfig::from_toml(
            r#"
            [[subtasks]]
            name = "obstacle"
            epsilon = 0.5
            adapt_epsilon = 0.75
            [[subtasks]]
            name = "top_reach"
            epsilon = 1.0
            [[subtasks]]
            name = "side_reach"
            "#,
            &[],
        )
        .unwrap();
        assert_eq!(recipe(&cfg, Slack::Training).eps, [0.75, 1.0]);
    }

    /// A deterministic actor plays its share of each phase chunk by chunk, passes over empty
    /// chunks, counts rounds across phases, and asks for the weights two rounds behind.
    #[test]
    fn a_scheduled_actor_plays_its_share_in_rounds_across_phases() {
        // 2 actors, chunks of 2 steps; pre-training 5 steps (shares 3, 2: two rounds), each
        // adaptation 3 (shares 2, 1: one round).
        let cfg = RunConfig::default_with(&[
            "deterministic=true".into(),
            "actor.batch_size=2".into(),
            "budgets.pretrain_env_steps=5".into(),
            "budgets.adapt_env_steps=3".into(),
        ])
        .unwrap();
        let mut a1 = Scheduled {
            schedule: cfg.schedule().unwrap(),
            cfg,
            phase: None,
            base: 0,
            round: 0,
            left: 0,
            slipped: false,
        };
        let begin = |global, weights| Turn::Begin { global, weights };
        assert_eq!(a1.turn(Phase::Pretrain, 1), begin(0, None));
        assert!(!a1.stepped());
        assert_eq!(a1.turn(Phase::Pretrain, 1), Turn::Step);
        assert!(a1.stepped(), "a chunk of two steps");
        // Actor 1's share of 2 is one chunk: round 1 is empty for it.
        assert_eq!(a1.turn(Phase::Pretrain, 1), Turn::Done);
        assert_eq!(a1.turn(Phase::Adapt(2), 1), begin(2, Some(1)));
        assert!(a1.stepped());
        assert_eq!(a1.turn(Phase::Adapt(2), 1), Turn::Done);
        assert_eq!(a1.turn(Phase::Adapt(3), 1), begin(3, Some(2)));
        // An actor that joins in adapt[3] (a restart) starts at that phase's first round, as
        // the learner counts them, and so asks for trained weights.
        let mut late = Scheduled {
            phase: None,
            base: 0,
            round: 0,
            left: 0,
            ..a1
        };
        assert_eq!(late.turn(Phase::Adapt(3), 0), begin(3, Some(2)));
        assert_eq!(late.first_round(Phase::Pretrain), 0);
        assert_eq!(late.first_round(Phase::Adapt(2)), 2);
        assert_eq!(late.first_round(Phase::Eval(2)), 3);
    }

    /// Pre-training acts with the assigned subtask, or with the arbiter over every subtask in
    /// an arbiter episode; the warm-up stays uniform, and adaptation acts with its level's
    /// arbiter whatever the episode began as.
    #[test]
    fn pretraining_acts_with_the_arbiter_only_in_arbiter_episodes() {
        let pretrain = ActorControl {
            phase: pb::Phase::Pretrain as i32,
            acting_subtask: Some(1),
            ..Default::default()
        };
        let levels = |v: &[usize]| Acting::Levels(v.to_vec());
        assert_eq!(choose_acting(&pretrain, 3, false, false), (levels(&[1]), 1));
        assert_eq!(
            choose_acting(&pretrain, 3, false, true),
            (levels(&[0, 1, 2]), 0)
        );
        assert_eq!(
            choose_acting(&pretrain, 3, true, true),
            (Acting::Uniform, 1)
        );
        let adapt = ActorControl {
            phase: pb::Phase::Adapt as i32,
            level: 2,
            ..Default::default()
        };
        assert_eq!(choose_acting(&adapt, 3, false, true), (levels(&[0, 1]), 0));
        assert_eq!(choose_acting(&adapt, 3, false, false), (levels(&[0, 1]), 0));
    }
}
