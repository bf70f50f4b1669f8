//! `coordinator status`: asks a running coordinator for its status and prints it as a table or
//! as JSON (the same object `metrics.jsonl` holds).

use anyhow::{Context, Result};
use psqd_core::secret::Secret;
use psqd_proto::v1 as pb;
use psqd_proto::v1::coordinator_client::CoordinatorClient;
use psqd_run::metrics::status_json;
use psqd_transport::grpc::with_token;
use psqd_transport::tls::ClientTls;
use std::fmt::Write as _;
use std::time::Duration;

/// Writes `RUN_DIR/endpoint.json`: the run's id, the coordinator's pid and the address its
/// status API is bound to (atomically: a reader sees the old file or the new one).
pub fn write_endpoint(
    run_dir: &std::path::Path,
    run_id: &str,
    addr: std::net::SocketAddr,
    metrics: std::net::SocketAddr,
    tls: Option<&ClientTls>,
) -> std::io::Result<()> {
    let mut doc = serde_json::json!({
        "run_id": run_id,
        "pid": std::process::id(),
        "status_api": addr.to_string(),
        "metrics": format!("http://{metrics}/metrics"),
    });
    if let Some(tls) = tls {
        doc["tls_ca"] = tls.path().display().to_string().into();
    }
    psqd_core::durable::write_atomic(
        &psqd_run::RunDir::new(run_dir).endpoint(),
        format!("{doc:#}\n").as_bytes(),
    )
}

/// The status API address recorded in `RUN_DIR/endpoint.json`, and the CA to verify it with
/// when the run serves TLS.
pub fn endpoint_of(run_dir: &std::path::Path) -> Result<(String, Option<std::path::PathBuf>)> {
    let path = psqd_run::RunDir::new(run_dir).endpoint();
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{} not found: {} is not a run directory, or its run never got as far as listening",
            path.display(),
            run_dir.display()
        )
    })?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is corrupt", path.display()))?;
    let addr = doc["status_api"]
        .as_str()
        .map(str::to_owned)
        .with_context(|| format!("{} names no status_api", path.display()))?;
    Ok((addr, doc["tls_ca"].as_str().map(std::path::PathBuf::from)))
}

/// A channel to the coordinator at `addr` (`HOST:PORT` or a URL), over TLS with `tls`; each
/// call on it times out after `call_timeout` (none for streams).
async fn connect(
    addr: &str,
    tls: Option<&ClientTls>,
    token: Option<&Secret>,
    timeout: Duration,
    call_timeout: Option<Duration>,
) -> Result<tonic::transport::Channel> {
    // Without a token, the status API answers anyone: only http:// with a CA is refused. With
    // one, clear text beyond loopback is refused too, as for every other client.
    psqd_transport::clear_text::refuse_clear_text(
        "the coordinator",
        addr,
        tls.is_some(),
        token.is_none(),
    )
    .map_err(anyhow::Error::msg)?;
    let mut endpoint = psqd_transport::tls::endpoint(addr, tls)
        .with_context(|| format!("bad address {addr:?}"))?
        .connect_timeout(timeout);
    if let Some(t) = call_timeout {
        endpoint = endpoint.timeout(t);
    }
    endpoint
        .connect()
        .await
        .with_context(|| format!("no coordinator answers at {addr}"))
}

/// Streams `WatchStatus` from `addr`, calling `each` with every status (one per `interval`),
/// until the run ends its stream or `each` returns an error.
pub fn watch(
    addr: &str,
    tls: Option<&ClientTls>,
    token: Option<&Secret>,
    interval: Duration,
    mut each: impl FnMut(&pb::RunStatus) -> Result<()>,
) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let channel = connect(addr, tls, token, Duration::from_secs(5), None).await?;
        // With a token the coordinator shows the whole status, else the public part.
        let request = with_token(
            pb::WatchStatusRequest {
                interval_ms: interval.as_millis().clamp(1, u128::from(u32::MAX)) as u32,
            },
            &token.cloned(),
        )?;
        let mut stream = CoordinatorClient::new(channel)
            .watch_status(request)
            .await
            .with_context(|| format!("WatchStatus at {addr}"))?
            .into_inner();
        while let Some(status) = stream
            .message()
            .await
            .with_context(|| format!("the status stream from {addr} broke"))?
        {
            each(&status)?;
        }
        Ok(())
    })
}

/// Fetches the status from `addr` (`HOST:PORT` or a URL).
pub fn fetch(
    addr: &str,
    tls: Option<&ClientTls>,
    token: Option<&Secret>,
    timeout: Duration,
) -> Result<pb::RunStatus> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let channel = connect(addr, tls, token, timeout, Some(timeout)).await?;
        let status = CoordinatorClient::new(channel)
            .get_status(with_token(pb::GetStatusRequest {}, &token.cloned())?)
            .await
            .with_context(|| format!("GetStatus at {addr}"))?;
        Ok(status.into_inner())
    })
}

/// The status as JSON text.
pub fn to_json(s: &pb::RunStatus) -> String {
    serde_json::to_string_pretty(&status_json(s)).expect("json values serialise")
}

/// The status as one line of JSON (`status --watch --json`: JSON lines).
pub fn to_json_line(s: &pb::RunStatus) -> String {
    serde_json::to_string(&status_json(s)).expect("json values serialise")
}

/// The status as a table for people.
pub fn to_table(s: &pb::RunStatus) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "run {}   phase {}   {:.0} s   dir {}",
        s.run_id, s.phase_name, s.wall_seconds, s.run_dir
    );
    let _ = writeln!(
        out,
        "env {:.0} steps/s   learner {:.0} updates/s   replay {}   weights v{}{}",
        s.env_steps_per_sec,
        s.learner_updates_per_sec,
        s.replay_size,
        s.weights_version,
        s.phase_eta_seconds
            .map_or(String::new(), |e| format!("   phase ETA {e:.0} s"))
    );
    let _ = writeln!(
        out,
        "\n{:<12} {:>4} {:>6} {:>10} {:>10} {:>10} {:>12} {:>10} {:>7}",
        "subtask",
        "prio",
        "eps",
        "env steps",
        "updates",
        "loss",
        "eval return",
        "fallbacks",
        "frozen"
    );
    for t in &s.subtasks {
        let _ = writeln!(
            out,
            "{:<12} {:>4} {:>6} {:>10} {:>10} {:>10} {:>12} {:>10} {:>7}",
            t.name,
            t.priority + 1,
            t.epsilon.map_or("-".into(), |e| format!("{e}")),
            t.env_steps,
            t.updates,
            t.loss.map_or("-".into(), |l| format!("{l:.4}")),
            t.last_eval_return.map_or("-".into(), |r| format!("{r:.2}")),
            t.last_eval_fallback_steps
                .map_or("-".into(), |f| f.to_string()),
            if t.frozen { "yes" } else { "" }
        );
    }
    let _ = writeln!(
        out,
        "\n{:<6} {:>6} {:>8} {:>10} {:>9} {:>8} {:>9}",
        "actor", "alive", "pid", "env steps", "episodes", "lag", "restarts"
    );
    for a in &s.actors {
        let _ = writeln!(
            out,
            "{:<6} {:>6} {:>8} {:>10} {:>9} {:>8} {:>9}",
            a.actor_id,
            if a.alive { "yes" } else { "no" },
            a.pid,
            a.env_steps,
            a.episodes,
            a.weights_lag,
            a.restarts
        );
    }
    if s.rejected_batches > 0 {
        let _ = writeln!(
            out,
            "\nrejected batches: {} (latest: {})",
            s.rejected_batches,
            s.last_rejection.as_deref().unwrap_or("-")
        );
    }
    if let Some(c) = &s.last_checkpoint {
        let _ = writeln!(
            out,
            "\nlast checkpoint: {} at {} (weights v{})",
            c.phase_name, c.path, c.weights_version
        );
    }
    out
}
