//! Environments served by another process over `psqd.v1.EnvServer`
//! (`proto/psqd/v1/env.proto`): only reset and step cross the boundary, and one round trip steps
//! every instance the server holds.
//!
//! The server is supervised like any child: each [`ServedEnvs`] starts its own (or reaches the
//! one at `env_server.address`), a call that fails or outlasts `env_server.timeout_ms` loses it,
//! and a lost server is started again, up to `env_server.max_restarts` times. A restart ends
//! every episode in flight ([`EnvError::Restarted`]): nothing of the failed call is returned, so
//! nothing of it reaches the replay. An answer of the wrong size or with non-finite values is
//! dropped whole ([`EnvError::BadReply`]).

mod conn;
pub mod frame;
pub mod process;
pub mod server;
#[cfg(test)]
mod tests;

use super::vec_env::{Start, VecEnv};
use super::{Env, EnvError, EnvSpec, Step};
use conn::{CallError, Conn};
use process::ServerProcess;
use psqd_proto::v1::{self as pb, ResetMode};
use psqd_run::config::{EnvServerConfig, ServedSpec};
use std::time::{Duration, Instant};

/// Asks the configured server what it serves (starting one for the question), with the
/// horizon psqd truncates at.
pub fn fetch_spec(cfg: &EnvServerConfig) -> Result<ServedSpec, EnvError> {
    let (mut conn, _process) = open(cfg, 1)?;
    let reply = get_spec(&mut conn, cfg)?;
    Ok(served_spec(reply, cfg.horizon))
}

/// The run's view of a server's spec: a server that truncates no episode gets psqd's horizon.
pub fn served_spec(r: pb::EnvSpecReply, horizon: u32) -> ServedSpec {
    let chunks = |v: &[f32], d: usize| -> Vec<Vec<f32>> {
        if d == 0 {
            Vec::new()
        } else {
            v.chunks(d).map(<[f32]>::to_vec).collect()
        }
    };
    ServedSpec {
        name: r.name,
        obs_dim: r.obs_dim as usize,
        action_dim: r.action_dim as usize,
        rewards: r.rewards,
        signals: r.signals,
        horizon: if horizon > 0 { horizon } else { r.horizon },
        state_dim: r.state_dim as usize,
        uniform_reset: r.uniform_reset,
        fixed_starts: chunks(&r.fixed_starts, r.state_dim as usize),
        action_low: r.action_low,
        action_high: r.action_high,
    }
}

/// A connection to the configured server: a fresh child from `command`, or the server at
/// `address` (retried until `start_timeout_ms`, since such a server may still be starting).
fn open(cfg: &EnvServerConfig, num_envs: u32) -> Result<(Conn, Option<ServerProcess>), EnvError> {
    let start_timeout = Duration::from_millis(cfg.start_timeout_ms);
    let (addr, process) = if cfg.command.is_empty() {
        (cfg.address.clone(), None)
    } else {
        let p = ServerProcess::start(&cfg.command, num_envs, cfg.protocol, start_timeout)?;
        (p.addr.clone(), Some(p))
    };
    let started = Instant::now();
    loop {
        match Conn::connect(cfg.protocol, &addr, Duration::from_millis(cfg.timeout_ms)) {
            Ok(conn) => return Ok((conn, process)),
            Err(e) if started.elapsed() < start_timeout && process.is_none() => {
                tracing::info!(%addr, error = %e, "env server not reachable yet; retrying");
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => {
                let tail = process.as_ref().map_or(String::new(), ServerProcess::tail);
                return Err(EnvError::Server(format!(
                    "cannot reach the env server at {addr}: {e}{tail}"
                )));
            }
        }
    }
}

fn get_spec(conn: &mut Conn, cfg: &EnvServerConfig) -> Result<pb::EnvSpecReply, EnvError> {
    let timeout = Duration::from_millis(cfg.start_timeout_ms);
    conn.get_spec(timeout).map_err(|e| match e {
        CallError::Refused(m) | CallError::Lost(m) => {
            EnvError::Server(format!("GetSpec failed: {m}"))
        }
    })
}

/// The `num_envs` instances of one env server, stepped in lockstep.
pub struct ServedEnvs {
    cfg: EnvServerConfig,
    served: ServedSpec,
    spec: EnvSpec,
    n: usize,
    conn: Option<Conn>,
    process: Option<ServerProcess>,
    /// The last Step's answer; its buffers are reused.
    reply: pb::StepReply,
    restarts: u32,
    obs: Vec<f32>,
    rewards: Vec<f32>,
    signals: Vec<f32>,
    terminals: Vec<bool>,
    truncated: Vec<bool>,
    t: Vec<u32>,
    t_before: Vec<u32>,
    /// Instance `i` needs a reset before the next step.
    over: Vec<bool>,
}

impl std::fmt::Debug for ServedEnvs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServedEnvs")
            .field("n", &self.n)
            .field("restarts", &self.restarts)
            .finish_non_exhaustive()
    }
}

impl ServedEnvs {
    /// Connects to a server of `cfg` with `num_envs` instances (a server at an address serves
    /// as many as it was started with) and checks that it serves the run's spec.
    pub fn connect(cfg: &EnvServerConfig, env_name: &str, num_envs: u32) -> Result<Self, EnvError> {
        let served = cfg
            .spec
            .clone()
            .ok_or_else(|| EnvError::Server("the run's config has no env_server.spec".into()))?;
        let spec = EnvSpec {
            name: env_name.to_owned(),
            obs_dim: served.obs_dim,
            action_dim: served.action_dim,
            subtasks: served.rewards.clone(),
            horizon: served.horizon,
        };
        let mut envs = Self {
            cfg: cfg.clone(),
            served,
            spec,
            n: 0,
            conn: None,
            process: None,
            reply: pb::StepReply::default(),
            restarts: 0,
            obs: Vec::new(),
            rewards: Vec::new(),
            signals: Vec::new(),
            terminals: Vec::new(),
            truncated: Vec::new(),
            t: Vec::new(),
            t_before: Vec::new(),
            over: Vec::new(),
        };
        envs.open(num_envs)?;
        Ok(envs)
    }

    /// (Re)opens the server and sizes the buffers to the instances it serves.
    fn open(&mut self, num_envs: u32) -> Result<(), EnvError> {
        self.conn = None;
        self.process = None;
        let (mut conn, process) = open(&self.cfg, num_envs)?;
        let tail = || process.as_ref().map_or(String::new(), ServerProcess::tail);
        let reply = get_spec(&mut conn, &self.cfg)
            .map_err(|e| EnvError::Server(format!("{e}{}", tail())))?;
        let n = reply.num_envs as usize;
        if n == 0 || process.is_some() && n != num_envs as usize {
            return Err(EnvError::Server(format!(
                "asked for {num_envs} instances, the server serves {n}"
            )));
        }
        if let Some(m) = self
            .served
            .mismatch(&served_spec(reply, self.served.horizon))
        {
            return Err(EnvError::Server(m));
        }
        let (o, k, s) = (
            self.served.obs_dim,
            self.served.rewards.len(),
            self.served.signals.len(),
        );
        self.n = n;
        self.obs = vec![0.0; n * o];
        self.rewards = vec![0.0; n * k];
        self.signals = vec![0.0; n * s];
        self.terminals = vec![false; n * k];
        self.truncated = vec![false; n];
        self.t = vec![0; n];
        self.t_before = vec![0; n];
        self.over = vec![true; n];
        self.conn = Some(conn);
        self.process = process;
        Ok(())
    }

    /// What `cfg` is served by now: the child's pid, if psqd started it.
    pub fn server_pid(&self) -> Option<u32> {
        self.process.as_ref().map(ServerProcess::pid)
    }

    /// Times the server was lost and started again.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    /// The server was lost: start it again (or give up) and say so.
    fn lose(&mut self, why: String) -> EnvError {
        let tail = self.process.as_mut().map_or(String::new(), |p| {
            let status = p.exited().map_or(String::new(), |s| format!(" ({s})"));
            format!("{status}{}", p.tail())
        });
        self.conn = None;
        self.process = None;
        self.over.iter_mut().for_each(|o| *o = true);
        if self.restarts >= self.cfg.max_restarts {
            return EnvError::Server(format!(
                "lost {} times, more than env_server.max_restarts = {}; the last time: \
                 {why}{tail}",
                self.restarts + 1,
                self.cfg.max_restarts
            ));
        }
        self.restarts += 1;
        tracing::warn!(restarts = self.restarts, reason = %why, "env server lost; starting it again");
        match self.open(self.n as u32) {
            Ok(()) => EnvError::Restarted(format!("{why}{tail}")),
            Err(e) => EnvError::Server(format!("lost ({why}{tail}) and not started again: {e}")),
        }
    }

    /// The connection and the calls' deadline; no connection is a lost server.
    fn conn(&mut self) -> Result<(&mut Conn, Duration), CallError> {
        let timeout = Duration::from_millis(self.cfg.timeout_ms);
        match self.conn.as_mut() {
            Some(c) => Ok((c, timeout)),
            None => Err(CallError::Lost("no connection".into())),
        }
    }

    /// Resets instance `i` with `mode` (and a start `state`, for mode STATE).
    fn reset_with(
        &mut self,
        i: usize,
        seed: u64,
        mode: ResetMode,
        state: &[f32],
    ) -> Result<&[f32], EnvError> {
        self.reset_group(vec![i as u32], vec![seed], mode, state)?;
        let o = self.served.obs_dim;
        Ok(&self.obs[i * o..(i + 1) * o])
    }

    /// Resets the instances `envs` (distinct) with `seeds` in one round trip; their first
    /// observations go into `obs`. Nothing is taken of an answer that fails its checks.
    fn reset_group(
        &mut self,
        envs: Vec<u32>,
        seeds: Vec<u64>,
        mode: ResetMode,
        state: &[f32],
    ) -> Result<(), EnvError> {
        if let Some(&i) = envs.iter().find(|&&i| i as usize >= self.n) {
            return Err(EnvError::Server(format!(
                "instance {i} of {} does not exist",
                self.n
            )));
        }
        let request = pb::ResetRequest {
            envs: envs.clone(),
            seeds,
            mode: mode as i32,
            states: state.to_vec(),
        };
        let reply = match self.conn().and_then(|(c, t)| c.reset(request, t)) {
            Ok(r) => r,
            Err(CallError::Refused(m)) if mode == ResetMode::State => {
                return Err(EnvError::InvalidStart {
                    start: state.to_vec(),
                    reason: m,
                });
            }
            Err(CallError::Refused(m)) => {
                return Err(EnvError::Server(format!("the server refused a reset: {m}")));
            }
            Err(CallError::Lost(why)) => return Err(self.lose(why)),
        };
        let o = self.served.obs_dim;
        check_values("obs", &reply.obs, envs.len() * o)?;
        for (k, &i) in envs.iter().enumerate() {
            let i = i as usize;
            self.obs[i * o..(i + 1) * o].copy_from_slice(&reply.obs[k * o..(k + 1) * o]);
            self.t[i] = 0;
            self.over[i] = false;
        }
        Ok(())
    }

    /// Checks a step's answer whole before any of it is taken.
    fn check_step(&self, r: &pb::StepReply) -> Result<(), EnvError> {
        let (n, o, k, s) = (
            self.n,
            self.served.obs_dim,
            self.served.rewards.len(),
            self.served.signals.len(),
        );
        check_values("obs", &r.obs, n * o)?;
        check_values("rewards", &r.rewards, n * k)?;
        check_values("signals", &r.signals, n * s)?;
        if r.truncated.len() != n {
            return Err(EnvError::BadReply(format!(
                "{} truncated flags for {n} instances",
                r.truncated.len()
            )));
        }
        if r.terminated.len() != n && r.terminated.len() != n * k {
            return Err(EnvError::BadReply(format!(
                "{} terminated flags: expected {n} (one per instance) or {} (one per instance \
                 and reward component)",
                r.terminated.len(),
                n * k
            )));
        }
        Ok(())
    }
}

/// `values` has `expected` entries, all finite.
fn check_values(what: &str, values: &[f32], expected: usize) -> Result<(), EnvError> {
    if values.len() != expected {
        return Err(EnvError::BadReply(format!(
            "{} {what} values, expected {expected}",
            values.len()
        )));
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(EnvError::BadReply(format!(
            "{what}[{i}] is {} (not finite)",
            values[i]
        ))),
        None => Ok(()),
    }
}

impl VecEnv for ServedEnvs {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.n
    }

    fn reset(&mut self, i: usize, start: Start) -> Result<&[f32], EnvError> {
        match start {
            Start::Seed(s) => self.reset_with(i, s, ResetMode::Start, &[]),
            Start::Uniform(s) if self.served.uniform_reset => {
                self.reset_with(i, s, ResetMode::Uniform, &[])
            }
            Start::Uniform(s) => self.reset_with(i, s, ResetMode::Start, &[]),
        }
    }

    /// One Reset call for the instances that start from the start distribution, one for those
    /// that start uniformly (where the server can; otherwise they join the first).
    fn reset_many(
        &mut self,
        starts: &[(usize, Start)],
        first: &mut dyn FnMut(usize, &[f32]),
    ) -> Result<(), EnvError> {
        let uniform = self.served.uniform_reset;
        let group = |want_uniform: bool| {
            starts
                .iter()
                .filter_map(|&(i, start)| match start {
                    Start::Uniform(s) if uniform => want_uniform.then_some((i as u32, s)),
                    Start::Seed(s) | Start::Uniform(s) => (!want_uniform).then_some((i as u32, s)),
                })
                .unzip::<_, _, Vec<u32>, Vec<u64>>()
        };
        for (mode, (envs, seeds)) in [
            (ResetMode::Start, group(false)),
            (ResetMode::Uniform, group(true)),
        ] {
            if !envs.is_empty() {
                self.reset_group(envs, seeds, mode, &[])?;
            }
        }
        let o = self.served.obs_dim;
        for &(i, _) in starts {
            first(i, &self.obs[i * o..(i + 1) * o]);
        }
        Ok(())
    }

    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        let (n, a) = (self.n, self.served.action_dim);
        if actions.len() != n * a {
            return Err(EnvError::ActionLength {
                expected: n * a,
                got: actions.len(),
            });
        }
        for chunk in actions.chunks(a) {
            super::check_action(chunk, a)?;
        }
        if self.over.iter().any(|&o| o) {
            return Err(EnvError::EpisodeOver);
        }
        let mut reply = std::mem::take(&mut self.reply);
        let stepped = self
            .conn()
            .and_then(|(c, t)| c.step(actions, t, &mut reply));
        self.reply = reply;
        match stepped {
            Ok(()) => {}
            Err(CallError::Refused(m)) => {
                return Err(EnvError::Server(format!("the server refused a step: {m}")));
            }
            Err(CallError::Lost(why)) => return Err(self.lose(why)),
        }
        let reply = &self.reply;
        self.check_step(reply)?;
        let k = self.served.rewards.len();
        self.obs.copy_from_slice(&reply.obs);
        self.rewards.copy_from_slice(&reply.rewards);
        self.signals.copy_from_slice(&reply.signals);
        let per_component = reply.terminated.len() == n * k;
        for i in 0..n {
            for c in 0..k {
                self.terminals[i * k + c] = if per_component {
                    reply.terminated[i * k + c]
                } else {
                    reply.terminated[i]
                };
            }
            self.t_before[i] = self.t[i];
            self.t[i] += 1;
            self.truncated[i] = reply.truncated[i] || self.t[i] >= self.served.horizon;
            self.over[i] =
                self.truncated[i] || self.terminals[i * k..(i + 1) * k].iter().all(|&t| t);
        }
        Ok(())
    }

    fn outcome(&self, i: usize) -> Step<'_> {
        let (o, k, s) = (
            self.served.obs_dim,
            self.served.rewards.len(),
            self.served.signals.len(),
        );
        Step {
            obs: &self.obs[i * o..(i + 1) * o],
            rewards: &self.rewards[i * k..(i + 1) * k],
            terminals: &self.terminals[i * k..(i + 1) * k],
            truncated: self.truncated[i],
            // The task's tests decide (`TaskEnv`); the server has no verdict of its own.
            violation: false,
            signals: &self.signals[i * s..(i + 1) * s],
        }
    }

    fn t_before(&self, i: usize) -> u32 {
        self.t_before[i]
    }

    fn is_over(&self, i: usize) -> bool {
        self.over[i]
    }
}

/// One instance of a served environment, as an [`Env`] (evaluation, baselines, rollouts).
#[derive(Debug)]
pub struct ServedEnv(ServedEnvs);

impl ServedEnv {
    /// Connects to a server of `cfg` with `num_envs` instances and uses the first.
    pub fn connect(cfg: &EnvServerConfig, env_name: &str, num_envs: u32) -> Result<Self, EnvError> {
        Ok(Self(ServedEnvs::connect(cfg, env_name, num_envs)?))
    }

    /// The instances behind it.
    pub fn envs(&self) -> &ServedEnvs {
        &self.0
    }
}

impl Env for ServedEnv {
    fn spec(&self) -> &EnvSpec {
        self.0.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        VecEnv::reset(&mut self.0, 0, Start::Seed(seed))
    }

    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        VecEnv::reset(&mut self.0, 0, Start::Uniform(seed))
    }

    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        let d = self.0.served.state_dim;
        if d == 0 {
            return Err(EnvError::Unsupported(
                "start an episode from a given state (the server's state_dim is 0)",
            ));
        }
        super::check_start(start, d)?;
        self.0.reset_with(0, 0, ResetMode::State, start)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        VecEnv::step(&mut self.0, action)?;
        Ok(self.0.outcome(0))
    }

    fn t(&self) -> u32 {
        self.0.t[0]
    }

    fn is_over(&self) -> bool {
        self.0.over[0]
    }

    /// A served environment has no verdict of its own: the task's goals decide (level 1, the
    /// top constraint alone, has none besides avoiding violations).
    fn success(&self, level: usize) -> bool {
        level <= 1
    }
}
