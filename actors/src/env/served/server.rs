//! Serving a Rust [`Env`] over `psqd.v1.EnvServer`, so that an environment of one's own runs
//! in psqd without being compiled into it: `examples/` has one. [`main`] is the whole server
//! process: it reads `--listen ADDR --num-envs N` (`ADDR` is `HOST:PORT` for gRPC or
//! `unix:PATH` for the local socket, [`super::frame`]), binds, prints the listening line and
//! serves until SIGTERM or SIGINT.
//!
//! The server passes on what its environments return, unchecked: the client checks every
//! answer.

use super::super::{Env, EnvError};
use super::process::LISTENING;
use psqd_proto::v1::env_server_server::{EnvServer, EnvServerServer};
use psqd_proto::v1::{self as pb, ResetMode};
use std::sync::Mutex;
use tonic::{Request, Response, Status};

/// `num_envs` instances of one environment behind the service.
pub struct EnvService {
    envs: Mutex<Instances>,
    spec: pb::EnvSpecReply,
}

impl std::fmt::Debug for EnvService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvService")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

struct Instances {
    envs: Vec<Box<dyn Env>>,
    /// Instance `i` needs a reset before it steps.
    over: Vec<bool>,
}

impl EnvService {
    /// Serves `num_envs ≥ 1` instances made by `make`.
    pub fn new(num_envs: usize, mut make: impl FnMut() -> Box<dyn Env>) -> Self {
        let envs: Vec<Box<dyn Env>> = (0..num_envs.max(1)).map(|_| make()).collect();
        let e = &envs[0];
        let s = e.spec();
        let spec = pb::EnvSpecReply {
            name: s.name.clone(),
            obs_dim: s.obs_dim as u32,
            action_dim: s.action_dim as u32,
            num_envs: envs.len() as u32,
            rewards: s.subtasks.clone(),
            signals: e.signal_names(),
            horizon: s.horizon,
            state_dim: e.state_dim() as u32,
            uniform_reset: true,
            fixed_starts: e.fixed_starts().concat(),
            action_low: vec![-1.0; s.action_dim],
            action_high: vec![1.0; s.action_dim],
        };
        let over = vec![true; envs.len()];
        Self {
            envs: Mutex::new(Instances { envs, over }),
            spec,
        }
    }
}

fn refused(e: impl std::fmt::Display) -> Status {
    Status::invalid_argument(e.to_string())
}

#[tonic::async_trait]
impl EnvServer for EnvService {
    async fn get_spec(
        &self,
        _: Request<pb::GetSpecRequest>,
    ) -> Result<Response<pb::EnvSpecReply>, Status> {
        Ok(Response::new(self.spec.clone()))
    }

    async fn reset(
        &self,
        request: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetReply>, Status> {
        let r = request.into_inner();
        let mut inst = self.envs.lock().expect("env lock");
        let n = inst.envs.len();
        let mode = ResetMode::try_from(r.mode).map_err(|_| refused("unknown reset mode"))?;
        let d = self.spec.state_dim as usize;
        if r.seeds.len() != r.envs.len() {
            return Err(refused(format!(
                "{} seeds for {} instances",
                r.seeds.len(),
                r.envs.len()
            )));
        }
        if mode == ResetMode::State && r.states.len() != r.envs.len() * d {
            return Err(refused(format!(
                "{} state values for {} instances of state_dim {d}",
                r.states.len(),
                r.envs.len()
            )));
        }
        for (j, &i) in r.envs.iter().enumerate() {
            if i as usize >= n || r.envs[..j].contains(&i) {
                return Err(refused(format!(
                    "instance {i} is not one of 0..{n}, or is named twice"
                )));
            }
        }
        let mut obs = Vec::with_capacity(r.envs.len() * self.spec.obs_dim as usize);
        for (j, &i) in r.envs.iter().enumerate() {
            let env = &mut inst.envs[i as usize];
            let first = match mode {
                ResetMode::Start => env.reset(r.seeds[j]),
                ResetMode::Uniform => env.reset_uniform(r.seeds[j]),
                ResetMode::State => env.reset_to(&r.states[j * d..(j + 1) * d]),
            }
            .map_err(refused)?;
            obs.extend_from_slice(first);
            inst.over[i as usize] = false;
        }
        Ok(Response::new(pb::ResetReply { obs }))
    }

    async fn step(
        &self,
        request: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepReply>, Status> {
        let r = request.into_inner();
        let mut inst = self.envs.lock().expect("env lock");
        let (n, a) = (inst.envs.len(), self.spec.action_dim as usize);
        if r.actions.len() != n * a {
            return Err(refused(format!(
                "{} action values for {n} instances of action_dim {a}",
                r.actions.len()
            )));
        }
        if let Some(i) = inst.over.iter().position(|&o| o) {
            return Err(refused(format!(
                "instance {i}'s episode is over (or never began): reset it first"
            )));
        }
        let k = self.spec.rewards.len();
        let mut reply = pb::StepReply {
            obs: Vec::with_capacity(n * self.spec.obs_dim as usize),
            rewards: Vec::with_capacity(n * k),
            signals: Vec::new(),
            terminated: Vec::with_capacity(n * k),
            truncated: Vec::with_capacity(n),
        };
        let Instances { envs, over } = &mut *inst;
        for (i, env) in envs.iter_mut().enumerate() {
            let s = env
                .step(&r.actions[i * a..(i + 1) * a])
                .map_err(|e: EnvError| refused(format!("instance {i}: {e}")))?;
            reply.obs.extend_from_slice(s.obs);
            reply.rewards.extend_from_slice(s.rewards);
            reply.signals.extend_from_slice(s.signals);
            reply.terminated.extend_from_slice(s.terminals);
            reply.truncated.push(s.truncated);
            over[i] = s.truncated || s.terminals.iter().all(|&t| t) || env.is_over();
        }
        Ok(Response::new(reply))
    }
}

/// Where a server listens.
#[derive(Debug, Clone, PartialEq)]
pub enum Listen {
    /// gRPC on `HOST:PORT`.
    Tcp(std::net::SocketAddr),
    /// The local socket at a path.
    Unix(std::path::PathBuf),
}

/// The flags psqd appends to a server's command.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerArgs {
    pub listen: Listen,
    pub num_envs: usize,
}

impl ServerArgs {
    /// `--listen ADDR` and `--num-envs N` from `args`; other arguments are the caller's.
    pub fn parse(args: &[String]) -> Result<Self, String> {
        let mut out = Self {
            listen: Listen::Tcp(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
            num_envs: 1,
        };
        let mut it = args.iter();
        while let Some(a) = it.next() {
            let mut value = || it.next().ok_or_else(|| format!("{a} needs a value"));
            match a.as_str() {
                "--listen" => {
                    let v = value()?;
                    out.listen = match v.strip_prefix("unix:") {
                        Some("") => return Err("--listen unix: needs the socket's path".into()),
                        Some(path) => Listen::Unix(path.into()),
                        None => Listen::Tcp(v.parse().map_err(|e| {
                            format!("--listen {v:?} is not HOST:PORT or unix:PATH ({e})")
                        })?),
                    };
                }
                "--num-envs" => {
                    let v = value()?;
                    out.num_envs = v
                        .parse()
                        .ok()
                        .filter(|&n| n >= 1)
                        .ok_or_else(|| format!("--num-envs {v:?} is not a count ≥ 1"))?;
                }
                _ => {}
            }
        }
        Ok(out)
    }
}

/// Binds `args.listen`, prints the listening line and serves `service` until SIGTERM or
/// SIGINT.
pub fn serve(args: &ServerArgs, service: EnvService) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let stop = async move {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        };
        let listening = |addr: &dyn std::fmt::Display| -> std::io::Result<()> {
            println!("{LISTENING}{addr}");
            use std::io::Write as _;
            std::io::stdout().flush()
        };
        match &args.listen {
            Listen::Tcp(addr) => {
                let listener = tokio::net::TcpListener::bind(addr).await?;
                listening(&listener.local_addr()?)?;
                tonic::transport::Server::builder()
                    .add_service(EnvServerServer::new(service))
                    .serve_with_incoming_shutdown(
                        tokio_stream::wrappers::TcpListenerStream::new(listener),
                        stop,
                    )
                    .await?;
            }
            Listen::Unix(path) => {
                if path.exists() {
                    anyhow::bail!(
                        "cannot listen on unix:{}: it exists (a socket of another server, or a \
                         stale one to remove)",
                        path.display()
                    );
                }
                let listener = tokio::net::UnixListener::bind(path)?;
                listening(&format_args!("unix:{}", path.display()))?;
                let service = std::sync::Arc::new(service);
                tokio::select! {
                    _ = stop => {}
                    r = accept_unix(listener, service) => r?,
                }
                let _ = std::fs::remove_file(path);
            }
        }
        anyhow::Ok(())
    })
}

/// Serves every connection to `listener`, each in a task of its own.
pub(crate) async fn accept_unix(
    listener: tokio::net::UnixListener,
    service: std::sync::Arc<EnvService>,
) -> std::io::Result<()> {
    loop {
        let (stream, _) = listener.accept().await?;
        let service = service.clone();
        tokio::spawn(async move {
            if let Err(e) = serve_unix(stream, &service).await {
                tracing::debug!(error = %e, "an env client's connection ended");
            }
        });
    }
}

/// Answers the calls of one connection in order, until it closes.
async fn serve_unix(
    mut stream: tokio::net::UnixStream,
    service: &EnvService,
) -> std::io::Result<()> {
    use super::frame::{self, Method};
    use prost::Message as _;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = Vec::new();
    let mut out = Vec::new();
    loop {
        let mut header = [0u8; 4];
        match stream.read_exact(&mut header).await {
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(()),
            Err(e) => return Err(e),
        }
        let len = match frame::length(header) {
            Ok(len) => len,
            Err(m) => {
                answer(&mut out, 13, m.as_bytes());
                return stream.write_all(&out).await;
            }
        };
        buf.resize(len, 0);
        stream.read_exact(&mut buf).await?;
        let message = &buf[1..];
        fn reply<M: prost::Message>(r: Result<Response<M>, Status>) -> (u8, Vec<u8>) {
            match r {
                Ok(r) => (frame::OK, r.into_inner().encode_to_vec()),
                Err(s) => (s.code() as u8, s.message().as_bytes().to_vec()),
            }
        }
        fn undecodable(e: prost::DecodeError) -> (u8, Vec<u8>) {
            (
                frame::REFUSED,
                format!("an undecodable request: {e}").into_bytes(),
            )
        }
        let (status, payload) = match buf[0] {
            m if m == Method::GetSpec as u8 => {
                reply(service.get_spec(Request::new(pb::GetSpecRequest {})).await)
            }
            m if m == Method::Reset as u8 => match pb::ResetRequest::decode(message) {
                Ok(r) => reply(service.reset(Request::new(r)).await),
                Err(e) => undecodable(e),
            },
            m if m == Method::Step as u8 => match pb::StepRequest::decode(message) {
                Ok(r) => reply(service.step(Request::new(r)).await),
                Err(e) => undecodable(e),
            },
            m => (12, format!("unknown method {m}").into_bytes()),
        };
        answer(&mut out, status, &payload);
        stream.write_all(&out).await?;
    }
}

/// One answer frame into `out` (cleared); a payload too large for a frame is answered as the
/// server's failure.
fn answer(out: &mut Vec<u8>, status: u8, payload: &[u8]) {
    use super::frame;
    frame::begin(out, status);
    out.extend_from_slice(payload);
    if let Err(m) = frame::finish(out) {
        frame::begin(out, 13);
        out.extend_from_slice(m.as_bytes());
        frame::finish(out).expect("a short text fits a frame");
    }
}

/// The whole server process for an environment made by `make`: flags from the command line,
/// errors on stderr as `psqd-env-server: error: …` with exit status 2.
pub fn main(make: impl FnMut() -> Box<dyn Env>) -> ! {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = ServerArgs::parse(&args)
        .map_err(anyhow::Error::msg)
        .and_then(|a| serve(&a, EnvService::new(a.num_envs, make)));
    match result {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            eprintln!("psqd-env-server: error: {e:#}");
            std::process::exit(2)
        }
    }
}
