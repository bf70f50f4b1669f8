//! The client against the Rust server, over gRPC on loopback and over the local socket: a
//! served environment steps as the same environment does in process, and bad answers, hangs
//! and bad requests are caught, whichever the protocol.

use super::server::EnvService;
use super::*;
use crate::env::{PointNav, make_env};
use psqd_run::config::EnvProtocol;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};

const PROTOCOLS: [EnvProtocol; 2] = [EnvProtocol::Grpc, EnvProtocol::Unix];

/// Serves `service` over `protocol` from a thread of its own; the config that reaches it.
fn serve_over(protocol: EnvProtocol, service: EnvService) -> EnvServerConfig {
    let address = match protocol {
        EnvProtocol::Grpc => serve(service),
        EnvProtocol::Unix => serve_unix(service),
    };
    EnvServerConfig {
        address,
        protocol,
        ..Default::default()
    }
}

/// The socket file of a test's server over the local socket, removed when the test ends.
struct SocketFile(Option<std::path::PathBuf>);

impl SocketFile {
    fn of(cfg: &EnvServerConfig) -> Self {
        Self((cfg.protocol == EnvProtocol::Unix).then(|| cfg.address.clone().into()))
    }
}

impl Drop for SocketFile {
    fn drop(&mut self) {
        if let Some(p) = &self.0 {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Serves `service` on a fresh Unix socket from a thread of its own; the socket's path.
fn serve_unix(service: EnvService) -> String {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let path = std::env::temp_dir().join(format!(
        "psqd-served-test-{}-{}.sock",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_file(&path);
    let listener = std::os::unix::net::UnixListener::bind(&path).unwrap();
    listener.set_nonblocking(true).unwrap();
    in_thread(async move {
        let listener = tokio::net::UnixListener::from_std(listener).unwrap();
        super::server::accept_unix(listener, Arc::new(service))
            .await
            .unwrap();
    });
    path.display().to_string()
}

/// Serves `service` on a free loopback port from a thread of its own; the address.
fn serve(service: EnvService) -> String {
    let (tx, rx) = std::sync::mpsc::channel();
    in_thread(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        tx.send(listener.local_addr().unwrap().to_string()).unwrap();
        tonic::transport::Server::builder()
            .add_service(psqd_proto::v1::env_server_server::EnvServerServer::new(
                service,
            ))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
            .unwrap();
    });
    rx.recv().unwrap()
}

/// Runs `serving` to its end on a runtime of its own, in a thread of its own.
fn in_thread(serving: impl std::future::Future<Output = ()> + Send + 'static) {
    std::thread::spawn(move || {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
            .block_on(serving);
    });
}

/// Short deadlines, for the faults.
fn impatient(cfg: EnvServerConfig) -> EnvServerConfig {
    EnvServerConfig {
        timeout_ms: 300,
        start_timeout_ms: 2_000,
        max_restarts: 2,
        ..cfg
    }
}

/// The spec as the coordinator would fetch and record it.
fn with_spec(mut cfg: EnvServerConfig) -> EnvServerConfig {
    cfg.spec = Some(fetch_spec(&cfg).unwrap());
    cfg
}

#[test]
fn a_served_point_nav_steps_exactly_as_point_nav_in_process() {
    for protocol in PROTOCOLS {
        steps_as_in_process(protocol);
    }
}

fn steps_as_in_process(protocol: EnvProtocol) {
    let service = EnvService::new(3, || make_env("point-nav").unwrap());
    let cfg = with_spec(serve_over(protocol, service));
    let _socket = SocketFile::of(&cfg);
    let spec = cfg.spec.clone().unwrap();
    assert_eq!((spec.obs_dim, spec.action_dim, spec.state_dim), (2, 2, 2));
    assert_eq!(spec.rewards, crate::env::point_nav::SUBTASKS);
    assert_eq!(spec.fixed_starts.len(), 10);
    let mut served = ServedEnvs::connect(&cfg, "served-point-nav", 3).unwrap();
    assert_eq!(served.num_envs(), 3);
    let mut local: Vec<PointNav> = (0..3).map(|_| PointNav::new()).collect();
    for (i, env) in local.iter_mut().enumerate() {
        let seed = 10 + i as u64;
        let first = VecEnv::reset(&mut served, i, Start::Uniform(seed))
            .unwrap()
            .to_vec();
        assert_eq!(first, env.reset_uniform(seed).unwrap());
    }
    let mut rng = psqd_core::Rng::new(1);
    for _ in 0..30 {
        let actions: Vec<f32> = (0..6).map(|_| rng.uniform_range(-1.0, 1.0)).collect();
        served.step(&actions).unwrap();
        for (i, env) in local.iter_mut().enumerate() {
            let own = env.step(&actions[2 * i..2 * i + 2]).unwrap();
            let got = served.outcome(i);
            assert_eq!(
                (got.obs, got.rewards, got.terminals, got.truncated),
                (own.obs, own.rewards, own.terminals, own.truncated)
            );
        }
    }
    // Bad actions are refused here, before anything crosses.
    assert!(matches!(
        served.step(&[0.0; 5]),
        Err(EnvError::ActionLength { .. })
    ));
    assert!(matches!(
        served.step(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0]),
        Err(EnvError::NonFiniteAction { .. })
    ));
    // One instance's start from a state, and one the server refuses (inside the obstacle).
    let mut one = ServedEnv::connect(&cfg, "served-point-nav", 3).unwrap();
    assert_eq!(one.reset_to(&[8.0, -9.0]).unwrap(), [8.0, -9.0]);
    let e = one.reset_to(&[4.0, 0.0]).unwrap_err();
    assert!(
        matches!(&e, EnvError::InvalidStart { reason, .. } if reason.contains("inside the obstacle")),
        "{e}"
    );
}

/// Several instances reset at once (one round trip per kind of start) start exactly as each
/// reset alone would; a repeated instance is refused by the server and starts none.
#[test]
fn instances_reset_together_start_as_each_alone_would() {
    for protocol in PROTOCOLS {
        reset_together(protocol);
    }
}

fn reset_together(protocol: EnvProtocol) {
    let service = EnvService::new(4, || make_env("point-nav").unwrap());
    let cfg = with_spec(serve_over(protocol, service));
    let _socket = SocketFile::of(&cfg);
    let mut served = ServedEnvs::connect(&cfg, "served-point-nav", 4).unwrap();
    let starts = [
        (3, Start::Uniform(7)),
        (0, Start::Seed(5)),
        (2, Start::Uniform(9)),
    ];
    let mut got = Vec::new();
    served
        .reset_many(&starts, &mut |i, obs| got.push((i, obs.to_vec())))
        .unwrap();
    let want: Vec<(usize, Vec<f32>)> = starts
        .iter()
        .map(|&(i, start)| {
            let mut env = PointNav::new();
            let obs = match start {
                Start::Seed(s) => env.reset(s).unwrap().to_vec(),
                Start::Uniform(s) => env.reset_uniform(s).unwrap().to_vec(),
            };
            (i, obs)
        })
        .collect();
    assert_eq!(got, want, "in starts' order, each as alone");
    for (i, obs) in &want {
        assert!(!served.is_over(*i));
        assert_eq!(served.outcome(*i).obs, &obs[..]);
    }
    assert!(served.is_over(1), "instance 1 was not reset");
    let e = served
        .reset_many(&[(1, Start::Seed(1)), (1, Start::Seed(2))], &mut |_, _| {})
        .unwrap_err();
    assert!(e.to_string().contains("refused a reset"), "{e}");
    assert!(served.is_over(1), "a refused reset starts nothing");
}

/// An environment that misbehaves on its `k`-th step: a NaN observation, or a hang.
struct Faulty {
    inner: PointNav,
    steps: Arc<AtomicU32>,
    nan_at: u32,
    hang_at: u32,
    short_at: u32,
    obs: [f32; 2],
}

impl Env for Faulty {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.inner.reset(seed)
    }
    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.inner.reset_uniform(seed)
    }
    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        self.inner.reset_to(start)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        let k = self.steps.fetch_add(1, Ordering::SeqCst) + 1;
        if k == self.hang_at {
            std::thread::sleep(Duration::from_millis(1_000));
        }
        let s = self.inner.step(action)?;
        self.obs.copy_from_slice(s.obs);
        if k == self.nan_at {
            self.obs[1] = f32::NAN;
        }
        let len = if k == self.short_at { 1 } else { 2 };
        Ok(Step {
            obs: &self.obs[..len],
            ..s
        })
    }
    fn t(&self) -> u32 {
        self.inner.t()
    }
    fn is_over(&self) -> bool {
        self.inner.is_over()
    }
    fn success(&self, level: usize) -> bool {
        self.inner.success(level)
    }
}

fn faulty(
    protocol: EnvProtocol,
    nan_at: u32,
    hang_at: u32,
    short_at: u32,
) -> (EnvServerConfig, Arc<AtomicU32>) {
    let steps = Arc::new(AtomicU32::new(0));
    let counter = steps.clone();
    let service = EnvService::new(1, move || {
        Box::new(Faulty {
            inner: PointNav::new(),
            steps: counter.clone(),
            nan_at,
            hang_at,
            short_at,
            obs: [0.0; 2],
        })
    });
    (impatient(serve_over(protocol, service)), steps)
}

#[test]
fn a_non_finite_observation_is_dropped_whole_with_a_clear_error() {
    for protocol in PROTOCOLS {
        non_finite_dropped(protocol);
    }
}

fn non_finite_dropped(protocol: EnvProtocol) {
    let (cfg, _) = faulty(protocol, 3, 0, 0);
    let cfg = with_spec(cfg);
    let _socket = SocketFile::of(&cfg);
    let mut env = ServedEnv::connect(&cfg, "faulty", 1).unwrap();
    env.reset(1).unwrap();
    let before = {
        env.step(&[0.1, 0.1]).unwrap();
        env.step(&[0.1, 0.1]).unwrap().obs.to_vec()
    };
    let e = env.step(&[0.1, 0.1]).unwrap_err();
    assert!(
        matches!(&e, EnvError::BadReply(m) if m.contains("obs[1] is NaN")),
        "{e}"
    );
    // Nothing of the bad answer was taken.
    assert_eq!(env.envs().outcome(0).obs, before);
    assert_eq!(env.t(), 2);
}

#[test]
fn a_hung_server_is_lost_and_reached_again_and_every_episode_starts_afresh() {
    for protocol in PROTOCOLS {
        hung_is_lost(protocol);
    }
}

fn hung_is_lost(protocol: EnvProtocol) {
    let (cfg, steps) = faulty(protocol, 0, 2, 0);
    let cfg = with_spec(cfg);
    let _socket = SocketFile::of(&cfg);
    let mut env = ServedEnv::connect(&cfg, "hangs", 1).unwrap();
    env.reset(1).unwrap();
    env.step(&[0.1, 0.1]).unwrap();
    let e = env.step(&[0.1, 0.1]).unwrap_err();
    assert!(
        matches!(&e, EnvError::Restarted(m) if m.contains("hung")),
        "{e}"
    );
    assert_eq!(env.envs().restarts(), 1);
    // After a restart every instance must be reset first.
    assert!(matches!(env.step(&[0.1, 0.1]), Err(EnvError::EpisodeOver)));
    env.reset(2).unwrap();
    env.step(&[0.1, 0.1]).unwrap();
    assert!(steps.load(Ordering::SeqCst) >= 3);
}

#[test]
fn a_server_serving_another_environment_is_refused_by_what_differs() {
    let arm = serve(EnvService::new(1, || make_env("planar-arm").unwrap()));
    let nav = serve(EnvService::new(1, || make_env("point-nav").unwrap()));
    let mut cfg = with_spec(EnvServerConfig {
        address: nav,
        ..Default::default()
    });
    cfg.address = arm;
    let e = ServedEnvs::connect(&cfg, "x", 1).err().unwrap().to_string();
    assert!(
        e.contains("another environment") && e.contains("obs_dim 6 ≠ 2"),
        "{e}"
    );
}

#[test]
fn an_answer_of_the_wrong_size_is_dropped_whole_with_a_clear_error() {
    for protocol in PROTOCOLS {
        wrong_size_dropped(protocol);
    }
}

fn wrong_size_dropped(protocol: EnvProtocol) {
    let (cfg, _) = faulty(protocol, 0, 0, 2);
    let cfg = with_spec(cfg);
    let _socket = SocketFile::of(&cfg);
    let mut env = ServedEnv::connect(&cfg, "short", 1).unwrap();
    env.reset(1).unwrap();
    let before = env.step(&[0.1, 0.1]).unwrap().obs.to_vec();
    let e = env.step(&[0.1, 0.1]).unwrap_err();
    assert!(
        matches!(&e, EnvError::BadReply(m) if m.contains("1 obs values, expected 2")),
        "{e}"
    );
    assert_eq!(env.envs().outcome(0).obs, before);
}

/// A local-socket server that closes the connection in the middle of a step is lost: the
/// client reconnects and every episode starts afresh; refusals keep the connection.
#[test]
fn over_the_local_socket_a_closed_connection_is_lost_and_a_refusal_is_not() {
    let cfg = impatient(serve_over(
        EnvProtocol::Unix,
        EnvService::new(2, || make_env("point-nav").unwrap()),
    ));
    let cfg = with_spec(cfg);
    let _socket = SocketFile::of(&cfg);
    let mut envs = ServedEnvs::connect(&cfg, "local", 2).unwrap();
    // A repeated instance is refused by the server: the connection stays.
    let e = envs
        .reset_many(&[(0, Start::Seed(1)), (0, Start::Seed(2))], &mut |_, _| {})
        .unwrap_err();
    assert!(e.to_string().contains("refused a reset"), "{e}");
    envs.reset_many(&[(0, Start::Seed(1)), (1, Start::Seed(2))], &mut |_, _| {})
        .unwrap();
    envs.step(&[0.1; 4]).unwrap();
    assert_eq!(envs.restarts(), 0);
    // The connection closes under the client: the next call finds the server lost and
    // reaches it again.
    if let Some(Conn::Unix(c)) = envs.conn.as_mut() {
        c.shutdown();
    }
    let e = envs.step(&[0.1; 4]).unwrap_err();
    assert!(matches!(&e, EnvError::Restarted(_)), "{e}");
    assert_eq!(envs.restarts(), 1);
    assert!(matches!(envs.step(&[0.1; 4]), Err(EnvError::EpisodeOver)));
}
