//! `coordinator serve`: a run's agent over gRPC (`psqd.v1.Policy`, with `grpc.health.v1` and
//! server reflection, as every psqd server) until SIGINT or SIGTERM. What it serves is loaded
//! by `psqd_analysis::serve`; the service is [`crate::policy_service`].

use crate::policy_service::PolicyService;
use anyhow::{Context, Result};
use psqd_analysis::serve::{Agent, load};
use psqd_proto::v1::policy_server::PolicyServer;
use std::net::SocketAddr;
use std::path::PathBuf;

/// Where `coordinator serve` listens unless `--listen` says otherwise: beside the coordinator's
/// status API (50051) and the port the deployment's learner takes (50052).
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50053";

/// What `coordinator serve` was asked.
#[derive(Debug, Clone)]
pub struct ServeArgs {
    /// The run whose agent is served.
    pub run_dir: PathBuf,
    pub listen: SocketAddr,
    /// An earlier phase's agent instead of the final one (`pretrain`, `adapt[2]`, `eval[2]`, …).
    pub phase: Option<String>,
    /// The server's certificate chain and key (PEM), to serve TLS.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Serve clear text beyond loopback.
    pub insecure: bool,
    /// The stream of requests that bring no seed (default: from the OS's random source).
    pub seed: Option<u64>,
}

/// The rule of a run's `listen` (`psqd_run::config`): loopback may be served in clear text,
/// another address only with TLS or when clear text is accepted (`--insecure`).
pub fn check_listen(addr: SocketAddr, tls: bool, insecure: bool) -> Result<(), String> {
    if addr.ip().is_loopback() || tls || insecure {
        return Ok(());
    }
    Err(format!(
        "--listen {addr} is not a loopback address, and without TLS the observations and actions \
         would cross the network in clear text. Give --tls-cert and --tls-key (`coordinator \
         certs` makes them), or bind loopback and tunnel the port, or pass --insecure to accept \
         clear text"
    ))
}

/// Serves until SIGINT or SIGTERM. Prints `serving the policy of RUN_DIR on ADDR` to stdout
/// once the address is bound (ADDR: the bound one, so port 0 shows the port it took).
pub fn serve(args: ServeArgs) -> Result<()> {
    check_listen(args.listen, args.tls.is_some(), args.insecure).map_err(anyhow::Error::msg)?;
    let tls = match &args.tls {
        Some((cert, key)) => Some(psqd_transport::tls::ServerTls::read(cert, key)?),
        None => None,
    };
    let loaded = load(&args.run_dir, args.phase.as_deref())?;
    let seed = match args.seed {
        Some(s) => s,
        None => getrandom::u64().context("seeding the server's random stream")?,
    };
    let agent = Agent::new(&loaded.policy, seed)
        .with_context(|| format!("building the agent of {}", loaded.checkpoint.display()))?;
    let p = &loaded.policy;
    eprintln!(
        "psqd: level {} ({}) from {} (weights version {})",
        p.level(),
        p.recipe.subtasks.join(" ≻ "),
        loaded.checkpoint.display(),
        p.snapshot.version
    );
    let service = PolicyService::new(agent, &args.run_dir);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        use tokio::signal::unix::{SignalKind, signal};
        // Installed before the address is announced: a signal right after it still stops us.
        let mut interrupt = signal(SignalKind::interrupt()).context("handling SIGINT")?;
        let mut terminate = signal(SignalKind::terminate()).context("handling SIGTERM")?;
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("cannot listen on {} (--listen)", args.listen))?;
        println!(
            "serving the policy of {} on {}",
            args.run_dir.display(),
            listener.local_addr()?
        );
        std::io::Write::flush(&mut std::io::stdout())?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let tls = tls.clone();
        let mut server = tokio::spawn(async move {
            serve_on(listener, service, tls.as_ref(), async {
                let _ = stopped.await;
            })
            .await
        });
        tokio::select! {
            _ = interrupt.recv() => {}
            _ = terminate.recv() => {}
            done = &mut server => return done.context("the policy's gRPC server")?,
        }
        // The server stops taking connections and tells the open ones to go; a client that
        // keeps its connection open does not keep the process.
        let _ = stop.send(());
        match tokio::time::timeout(SHUTDOWN_GRACE, server).await {
            Ok(done) => done.context("the policy's gRPC server")?,
            Err(_) => {
                eprintln!(
                    "psqd: connections still open {} s after the signal; stopping anyway",
                    SHUTDOWN_GRACE.as_secs()
                );
                Ok(())
            }
        }
    })?;
    eprintln!("psqd: stopped serving");
    Ok(())
}

/// How long requests in flight get to finish after SIGINT or SIGTERM (an action takes under a
/// millisecond).
pub const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(2);

/// Serves `service` on `listener` (TLS with `tls`), with health (`psqd.v1.Policy` and the
/// server SERVING) and reflection, under the limits of every psqd server, until `shutdown`.
pub async fn serve_on(
    listener: tokio::net::TcpListener,
    service: PolicyService,
    tls: Option<&psqd_transport::tls::ServerTls>,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<()> {
    let mut builder = psqd_transport::serve::limited_server(tls)?;
    // An observation is a few floats: 1 MiB is far above any request.
    let router = builder.add_service(PolicyServer::new(service).max_decoding_message_size(1 << 20));
    let (router, _health) =
        psqd_transport::add_health_and_reflection(router, &[psqd_proto::POLICY_SERVICE]).await?;
    router
        .serve_with_incoming_shutdown(
            psqd_transport::serve::limit_connections(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                psqd_transport::serve::MAX_CONNECTIONS,
            ),
            shutdown,
        )
        .await
        .context("the policy's gRPC server failed")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beyond_loopback_needs_tls_or_insecure() {
        let at = |s: &str| s.parse::<SocketAddr>().unwrap();
        for local in ["127.0.0.1:0", "[::1]:50053", DEFAULT_LISTEN] {
            assert_eq!(check_listen(at(local), false, false), Ok(()));
        }
        let e = check_listen(at("0.0.0.0:50053"), false, false).unwrap_err();
        assert!(
            e.contains("0.0.0.0:50053") && e.contains("--tls-cert") && e.contains("--insecure"),
            "{e}"
        );
        assert!(check_listen(at("10.1.2.3:7"), false, false).is_err());
        assert_eq!(check_listen(at("10.1.2.3:7"), true, false), Ok(()));
        assert_eq!(check_listen(at("10.1.2.3:7"), false, true), Ok(()));
    }
}
