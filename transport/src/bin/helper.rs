//! A real actor or weights-subscriber process for the conformance suite (SIGKILL and restart)
//! and the benchmarks (several processes). Not a user tool: flags are `--key value` pairs.
//!
//! `psqd-transport-helper actor --kind shm --run R [--addr URL] --actor 0 --generation 1
//!     --batches 100 (0 = until killed) [--seconds 0] --batch-size 64 [--pause-us 0] [--stamp]
//!     [--arrivals fixed | poisson]`
//! `psqd-transport-helper weights --kind shm --run R [--addr URL] --until-version 50 [--hold]`
//! `psqd-transport-helper learner --kind shm --run R`: receives until killed, printing
//! `{"received":N}` (transitions so far) after every batch that arrives. With
//! `--hold-ms H [--ingest-bytes B]` it first prints `{"listening":ADDR}`, takes nothing for H
//! ms (its senders fill whatever it lets them), then prints its memory as
//! `{"rss_kb":R,"hwm_kb":P}` (from /proc/self/status) and receives as above.
//!
//! gRPC over TLS: the learner takes `--listen ADDR --tls-cert PEM --tls-key PEM`, actors and
//! subscribers `--ca PEM` (with `--addr HOST:PORT`).
//!
//! `--arrivals fixed` (default) sleeps `--pause-us` after each send; `poisson` sends on an
//! open-loop schedule with exponential gaps of mean `--pause-us` (benchmarks: independent
//! senders, so the actors' batches collide only as often as chance has them).
//! `--hold`: after the last version, stay connected until stdin closes (benchmarks: a
//! subscriber that is done must not tear down while the others still receive).
//!
//! Prints one JSON line with what it did on stdout, and `ready` on stderr once connected.

use std::collections::HashMap;
use std::process::ExitCode;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use psqd_core::EnvSpec;
use psqd_transport::{TransportConfig, TransportError, TransportKind};
use psqd_transport_testkit as testing;

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("psqd-transport-helper: {err}");
            ExitCode::FAILURE
        }
    }
}

struct Args {
    mode: String,
    flags: HashMap<String, String>,
}

impl Args {
    fn parse() -> Result<Self, String> {
        let mut it = std::env::args().skip(1);
        let mode = it
            .next()
            .ok_or("missing mode (actor | weights | learner)")?;
        let mut flags = HashMap::new();
        while let Some(key) = it.next() {
            let key = key
                .strip_prefix("--")
                .ok_or_else(|| format!("expected --flag, got {key:?}"))?
                .to_string();
            if key == "stamp" || key == "hold" {
                flags.insert(key, "1".into());
                continue;
            }
            let value = it.next().ok_or_else(|| format!("--{key} needs a value"))?;
            flags.insert(key, value);
        }
        Ok(Self { mode, flags })
    }

    fn get<T: std::str::FromStr>(&self, key: &str, default: Option<T>) -> Result<T, String> {
        match self.flags.get(key) {
            Some(v) => v
                .parse()
                .map_err(|_| format!("--{key}: cannot parse {v:?}")),
            None => default.ok_or_else(|| format!("--{key} is required")),
        }
    }

    fn config(&self) -> Result<TransportConfig, String> {
        let kind: TransportKind = self.get("kind", None)?;
        let spec = EnvSpec {
            name: "helper".into(),
            obs_dim: self.get("obs", Some(2))?,
            action_dim: self.get("act", Some(2))?,
            subtasks: (0..self.get("subtasks", Some(3usize))?)
                .map(|i| format!("s{i}"))
                .collect(),
            horizon: 101,
        };
        let run: String = self.get("run", None)?;
        let mut cfg = TransportConfig::new(&run, &spec, kind).map_err(|e| e.to_string())?;
        cfg.limits.max_actors = self.get("max-actors", Some(cfg.limits.max_actors))?;
        cfg.limits.max_batch = self.get("max-batch", Some(cfg.limits.max_batch))?;
        cfg.limits.ingest_bytes = self.get("ingest-bytes", Some(cfg.limits.ingest_bytes))?;
        cfg.limits.max_weights_bytes =
            self.get("max-weights-bytes", Some(cfg.limits.max_weights_bytes))?;
        cfg.shm.buffer_batches = self.get("buffer-batches", Some(cfg.shm.buffer_batches))?;
        cfg.grpc.queue_batches = self.get("queue-batches", Some(cfg.grpc.queue_batches))?;
        cfg.grpc.learner_addr = self.get("addr", Some(String::new()))?;
        if let Some(listen) = self.flags.get("listen") {
            cfg.grpc.listen = listen
                .parse()
                .map_err(|e| format!("--listen {listen:?}: {e}"))?;
        }
        if let (Some(cert), Some(key)) = (self.flags.get("tls-cert"), self.flags.get("tls-key")) {
            cfg.grpc.server_tls = Some(
                psqd_transport::tls::ServerTls::read(cert.as_ref(), key.as_ref())
                    .map_err(|e| e.to_string())?,
            );
        }
        if let Some(ca) = self.flags.get("ca") {
            cfg.grpc.client_tls =
                Some(psqd_transport::tls::ClientTls::read(ca.as_ref()).map_err(|e| e.to_string())?);
        }
        Ok(cfg)
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn run() -> Result<(), String> {
    let args = Args::parse()?;
    let cfg = args.config()?;
    match args.mode.as_str() {
        "actor" => actor(&args, &cfg).map_err(|e| e.to_string()),
        "weights" => weights(&args, &cfg).map_err(|e| e.to_string()),
        "learner" => learner(&args, &cfg).map_err(|e| e.to_string()),
        other => Err(format!("unknown mode {other:?}")),
    }
}

fn actor(args: &Args, cfg: &TransportConfig) -> Result<(), TransportError> {
    let flag = |k: &str, d: u64| args.get(k, Some(d)).map_err(config_err);
    let actor_id = flag("actor", 0)? as u32;
    let generation = flag("generation", 0)?;
    let batches = flag("batches", 0)?;
    let seconds = flag("seconds", 0)?;
    let batch_size = flag("batch-size", 64)? as usize;
    let pause = Duration::from_micros(flag("pause-us", 0)?);
    let stamp = args.flags.contains_key("stamp");
    let poisson = match args
        .get("arrivals", Some("fixed".to_string()))
        .map_err(config_err)?
        .as_str()
    {
        "fixed" => false,
        "poisson" => true,
        other => {
            return Err(config_err(format!(
                "--arrivals: {other:?} is not fixed | poisson"
            )));
        }
    };
    let mut arrivals = Arrivals::new(pause, poisson, actor_id);
    let mut sink = psqd_transport::open_sink(cfg, actor_id)?;
    eprintln!("ready");
    let started = std::time::Instant::now();
    let mut batch = Vec::with_capacity(batch_size);
    let mut sent = 0u64;
    while (batches == 0 || sent < batches)
        && (seconds == 0 || started.elapsed() < Duration::from_secs(seconds))
    {
        if stamp {
            // Benchmarks: one batch made once and resent (building records is the actor's
            // cost, not the transport's); the send time rides in the first record.
            if batch.is_empty() {
                testing::fill_batch(cfg.dims, actor_id, generation, 0, batch_size, &mut batch);
            }
            batch[0].episode_id = now_ns();
        } else {
            testing::fill_batch(
                cfg.dims,
                actor_id,
                generation,
                sent * batch_size as u64,
                batch_size,
                &mut batch,
            );
        }
        sink.send(&batch)?;
        sent += 1;
        arrivals.wait_next();
    }
    let stats = sink.close()?;
    println!(
        "{{\"actor\":{actor_id},\"batches\":{},\"transitions\":{}}}",
        stats.batches, stats.transitions
    );
    Ok(())
}

fn weights(args: &Args, cfg: &TransportConfig) -> Result<(), TransportError> {
    let until: u64 = args.get("until-version", None).map_err(config_err)?;
    let mut sub = psqd_transport::open_weights_subscriber(cfg, 0)?;
    eprintln!("ready");
    let mut last = 0;
    while last < until {
        if let Some(snapshot) = sub.wait_newer(Duration::from_secs(30))? {
            // Benchmarks: the publish time rides in the payload's first 8 bytes.
            let mut sent = [0u8; 8];
            let n = snapshot.payload.len().min(8);
            sent[..n].copy_from_slice(&snapshot.payload[..n]);
            let latency_ns = now_ns().saturating_sub(u64::from_le_bytes(sent));
            println!(
                "{{\"version\":{},\"bytes\":{},\"latency_ns\":{latency_ns}}}",
                snapshot.version,
                snapshot.payload.len()
            );
            last = snapshot.version;
        } else {
            return Err(TransportError::NotReady {
                what: "weights snapshot",
                waited_ms: 30_000,
            });
        }
    }
    if args.flags.contains_key("hold") {
        use std::io::{Read, Write};
        std::io::stdout()
            .flush()
            .map_err(|e| config_err(e.to_string()))?;
        let mut rest = Vec::new();
        let _ = std::io::stdin().read_to_end(&mut rest);
    }
    Ok(())
}

/// A learner process to kill: receives forever, reporting its running total.
fn learner(args: &Args, cfg: &TransportConfig) -> Result<(), TransportError> {
    use std::io::Write;
    let mut ports = psqd_transport::open_learner(cfg)?;
    let hold = args.flags.get("hold-ms").map(|ms| ms.parse::<u64>());
    let mut stdout = std::io::stdout().lock();
    let print = |out: &mut std::io::StdoutLock, line: String| {
        writeln!(out, "{line}")
            .and_then(|()| out.flush())
            .map_err(|e| config_err(format!("stdout: {e}")))
    };
    if let Some(hold) = hold {
        let hold = hold.map_err(|e| config_err(format!("--hold-ms: {e}")))?;
        let addr = ports.grpc_addr.map(|a| a.to_string()).unwrap_or_default();
        print(&mut stdout, format!("{{\"listening\":\"{addr}\"}}"))?;
        eprintln!("ready");
        std::thread::sleep(Duration::from_millis(hold));
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let kb = |key: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|v| v.trim().trim_end_matches(" kB").trim().parse::<u64>().ok())
                .unwrap_or(0)
        };
        print(
            &mut stdout,
            format!(
                "{{\"rss_kb\":{},\"hwm_kb\":{}}}",
                kb("VmRSS:"),
                kb("VmHWM:")
            ),
        )?;
    } else {
        eprintln!("ready");
    }
    let (mut out, mut total) = (Vec::new(), 0usize);
    loop {
        out.clear();
        let n = ports
            .source
            .recv(&mut out, usize::MAX, Duration::from_millis(100))?;
        if n > 0 {
            total += n;
            print(&mut stdout, format!("{{\"received\":{total}}}"))?;
        }
    }
}

/// When the next batch goes out (see `--arrivals`).
struct Arrivals {
    mean: Duration,
    poisson: Option<(psqd_core::rng::Rng, std::time::Instant)>,
}

impl Arrivals {
    fn new(mean: Duration, poisson: bool, actor_id: u32) -> Self {
        let poisson = (poisson && !mean.is_zero()).then(|| {
            // The kernel's default timer slack (50 µs) would bunch the senders' wake-ups.
            #[cfg(target_os = "linux")]
            // SAFETY: PR_SET_TIMERSLACK takes one integer argument and touches no memory.
            unsafe {
                libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
            }
            let rng = psqd_core::rng::Rng::derive(0x5eed, u64::from(actor_id));
            (rng, std::time::Instant::now())
        });
        Self { mean, poisson }
    }

    fn wait_next(&mut self) {
        match &mut self.poisson {
            None if self.mean.is_zero() => {}
            None => std::thread::sleep(self.mean),
            Some((rng, next)) => {
                let gap = -(1.0 - rng.uniform_f64()).ln() * self.mean.as_secs_f64();
                *next += Duration::from_secs_f64(gap);
                let now = std::time::Instant::now();
                if *next > now {
                    std::thread::sleep(*next - now);
                }
            }
        }
    }
}

fn config_err(detail: String) -> TransportError {
    TransportError::Config {
        key: "helper flag",
        detail,
    }
}
