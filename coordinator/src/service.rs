//! The `psqd.v1.Coordinator` gRPC service: the status API for users and stock clients, and the
//! control plane through which actors and the learner join and heartbeat. Handlers only read
//! and update the [`Hub`]; the phase loop does the rest.

use crate::hub::{Access, Hub, HubError};
use psqd_core::WireDims;
use psqd_core::wire::PACKED_LAYOUT_VERSION;
use psqd_proto::v1 as pb;
use psqd_proto::v1::coordinator_server::Coordinator;
use psqd_run::RunDir;
use psqd_transport::TransportKind;
use std::sync::Arc;
use std::time::Duration;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

/// The one place hub errors become gRPC status codes.
fn to_status(e: HubError) -> Status {
    match e {
        HubError::BadToken => Status::unauthenticated(e.to_string()),
        HubError::Forbidden(_) | HubError::Spawned(_) | HubError::NotThisActor(_) => {
            Status::permission_denied(e.to_string())
        }
        HubError::SlotTaken { .. } => Status::already_exists(e.to_string()),
        HubError::UnknownRun(_)
        | HubError::UnknownActor(_)
        | HubError::ActorIdRange { .. }
        | HubError::Invalid(_) => Status::invalid_argument(e.to_string()),
    }
}

/// The service over a run's hub.
#[derive(Debug, Clone)]
pub struct CoordinatorService {
    hub: Arc<Hub>,
    /// One permit per open `WatchStatus` stream, of `max_watchers`.
    watchers: Arc<tokio::sync::Semaphore>,
    max_watchers: usize,
}

/// `WatchStatus` streams the coordinator serves at once; one more is refused with
/// `RESOURCE_EXHAUSTED` until one ends.
pub const MAX_WATCHERS: usize = 32;
/// Statuses a `WatchStatus` stream holds for a client that has not read them yet.
const WATCH_BUFFER: usize = 4;

/// How long a `WatchStatus` stream of interval `ms` waits for its client to read before it
/// ends, giving its slot back: twenty intervals, at least 1 s and at most a minute.
fn watch_stall(ms: u32) -> Duration {
    (Duration::from_millis(u64::from(ms)) * 20)
        .clamp(Duration::from_secs(1), Duration::from_secs(60))
}

impl CoordinatorService {
    pub fn new(hub: Arc<Hub>) -> Self {
        Self::with_watchers(hub, MAX_WATCHERS)
    }

    /// A service that serves at most `watchers` `WatchStatus` streams at once.
    pub fn with_watchers(hub: Arc<Hub>, watchers: usize) -> Self {
        Self {
            hub,
            watchers: Arc::new(tokio::sync::Semaphore::new(watchers)),
            max_watchers: watchers,
        }
    }

    /// The status as the caller of `metadata` may see it: whole for a holder of one of the
    /// run's tokens (`psqd-token`), else [`crate::hub::redacted`].
    fn status_for(hub: &Hub, metadata: &tonic::metadata::MetadataMap) -> pb::RunStatus {
        let token = metadata
            .get(psqd_transport::grpc::TOKEN_METADATA)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        let status = hub.status();
        if hub.holds_a_token(token) {
            status
        } else {
            crate::hub::redacted(status)
        }
    }

    fn env_spec(&self) -> pb::EnvSpec {
        let s = &self.hub.config.spec;
        pb::EnvSpec {
            name: s.name.clone(),
            obs_dim: s.obs_dim as u32,
            action_dim: s.action_dim as u32,
            subtasks: s.subtasks.clone(),
            horizon: s.horizon,
        }
    }

    fn layout(&self) -> Result<pb::TransitionLayout, Status> {
        let dims = WireDims::from_spec(&self.hub.config.spec)
            .map_err(|e| Status::internal(e.to_string()))?;
        Ok(pb::TransitionLayout {
            layout_version: PACKED_LAYOUT_VERSION,
            obs_dim: dims.obs_dim() as u32,
            action_dim: dims.action_dim() as u32,
            n_subtasks: dims.n_subtasks() as u32,
            record_bytes: dims.packed_record_bytes() as u32,
        })
    }

    fn transport(&self) -> pb::TransportKind {
        match self.hub.config.file.transport {
            TransportKind::Shm => pb::TransportKind::Shm,
            TransportKind::Grpc => pb::TransportKind::Grpc,
        }
    }
}

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn get_status(
        &self,
        request: Request<pb::GetStatusRequest>,
    ) -> Result<Response<pb::RunStatus>, Status> {
        Ok(Response::new(Self::status_for(
            &self.hub,
            request.metadata(),
        )))
    }

    type WatchStatusStream = ReceiverStream<Result<pb::RunStatus, Status>>;

    async fn watch_status(
        &self,
        request: Request<pb::WatchStatusRequest>,
    ) -> Result<Response<Self::WatchStatusStream>, Status> {
        let metadata = request.metadata().clone();
        let ms = match request.into_inner().interval_ms {
            0 => 1000,
            ms => ms.clamp(50, 60_000),
        };
        let permit = Arc::clone(&self.watchers)
            .try_acquire_owned()
            .map_err(|_| {
                Status::resource_exhausted(format!(
                    "this coordinator already serves {} status streams; retry later or poll \
                 GetStatus",
                    self.max_watchers
                ))
            })?;
        let (tx, rx) = tokio::sync::mpsc::channel(WATCH_BUFFER);
        let hub = self.hub.clone();
        let stall = watch_stall(ms);
        tokio::spawn(async move {
            // Held for as long as the stream is served.
            let _permit = permit;
            let mut last_phase = None;
            let mut tick = tokio::time::interval(Duration::from_millis(u64::from(ms)));
            loop {
                tick.tick().await;
                let status = Self::status_for(&hub, &metadata);
                let done = status.phase == pb::Phase::Done as i32
                    || status.phase == pb::Phase::Failed as i32;
                let changed = last_phase != Some(status.phase_name.clone());
                last_phase = Some(status.phase_name.clone());
                if changed || !done {
                    match tokio::time::timeout(stall, tx.send(Ok(status))).await {
                        Ok(Ok(())) => {}
                        // The client went away.
                        Ok(Err(_)) => break,
                        // A client that stops reading holds its slot no longer.
                        Err(_) => {
                            tracing::info!(
                                stalled_ms = stall.as_millis() as u64,
                                "a status watcher read nothing for a while; its stream ends"
                            );
                            break;
                        }
                    }
                }
                if done {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn register_actor(
        &self,
        request: Request<pb::RegisterActorRequest>,
    ) -> Result<Response<pb::RegisterActorResponse>, Status> {
        let r = request.into_inner();
        self.hub
            .authorize(&r.run_id, &r.token, Access::Actor)
            .map_err(to_status)?;
        let wanted = self.transport();
        if !r.transports.is_empty() && !r.transports.contains(&(wanted as i32)) {
            return Err(Status::failed_precondition(format!(
                "the run uses transport {}, which this actor does not offer",
                self.hub.config.file.transport
            )));
        }
        let learner_addr = self.hub.learner_addr();
        // Refused before anything is recorded, so the actor's retry registers it once.
        if wanted == pb::TransportKind::Grpc && learner_addr.is_empty() {
            return Err(Status::unavailable(
                "the learner has not registered yet; retry shortly",
            ));
        }
        let (actor_id, credential) = self
            .hub
            .register_actor(r.actor_id, r.pid, r.host, &r.actor_credential)
            .map_err(to_status)?;
        let control = self.hub.control_for_actor(actor_id);
        tracing::info!(actor_id, pid = r.pid, "actor registered");
        Ok(Response::new(pb::RegisterActorResponse {
            actor_id,
            env: Some(self.env_spec()),
            layout: Some(self.layout()?),
            transport: wanted as i32,
            learner_addr,
            shm_prefix: psqd_transport::shm::run_prefix(&self.hub.run_id),
            seed: self.hub.config.file.seed,
            config_toml: self.hub.config_toml.clone(),
            batch_size: self.hub.config.file.actor.batch_size as u32,
            control: Some(control),
            actor_credential: credential.expose().to_owned(),
        }))
    }

    async fn register_learner(
        &self,
        request: Request<pb::RegisterLearnerRequest>,
    ) -> Result<Response<pb::RegisterLearnerResponse>, Status> {
        let r = request.into_inner();
        self.hub
            .authorize(&r.run_id, &r.token, Access::Control("register a learner"))
            .map_err(to_status)?;
        // Actors dial what the learner registers: it must be an address.
        if !r.listen_addr.is_empty() {
            psqd_run::config::network::check_dial_addr(&r.listen_addr)
                .map_err(|e| Status::invalid_argument(format!("the learner's listen_addr: {e}")))?;
        }
        // The newest checkpoint on disk (a phase end, or a periodic one mid-phase) once the run
        // has one; the learner verifies it and falls back past a corrupt one.
        let on_disk =
            psqd_learner::checkpoint::latest(&RunDir::new(&self.hub.run_dir).checkpoints())
                .map(|p| p.display().to_string());
        let join = self.hub.register_learner(r.pid, &r.listen_addr, on_disk);
        tracing::info!(pid = r.pid, listen = r.listen_addr, "learner registered");
        Ok(Response::new(pb::RegisterLearnerResponse {
            env: Some(self.env_spec()),
            layout: Some(self.layout()?),
            transport: self.transport() as i32,
            shm_prefix: psqd_transport::shm::run_prefix(&self.hub.run_id),
            config_toml: self.hub.config_toml.clone(),
            resume_checkpoint: join.resume_checkpoint,
            control: Some(join.control),
            min_weights_version: join.min_weights_version,
            learners_before: join.learners_before,
        }))
    }

    async fn actor_heartbeat(
        &self,
        request: Request<pb::ActorReport>,
    ) -> Result<Response<pb::ActorControl>, Status> {
        let r = request.into_inner();
        self.hub
            .authorize(&r.run_id, &r.token, Access::Actor)
            .map_err(to_status)?;
        Ok(Response::new(
            self.hub.actor_heartbeat(&r).map_err(to_status)?,
        ))
    }

    async fn learner_heartbeat(
        &self,
        request: Request<pb::LearnerReport>,
    ) -> Result<Response<pb::LearnerControl>, Status> {
        let r = request.into_inner();
        self.hub
            .authorize(
                &r.run_id,
                &r.token,
                Access::Control("send the learner's heartbeat"),
            )
            .map_err(to_status)?;
        Ok(Response::new(self.hub.learner_heartbeat(r)))
    }

    async fn stop_run(
        &self,
        request: Request<pb::StopRunRequest>,
    ) -> Result<Response<pb::StopRunResponse>, Status> {
        let r = request.into_inner();
        self.hub
            .authorize(&r.run_id, &r.token, Access::Control("stop the run"))
            .map_err(to_status)?;
        self.hub.request_stop();
        Ok(Response::new(pb::StopRunResponse {}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phase::RunState;
    use psqd_run::Phase;
    use psqd_run::RunConfig;
    use tokio_stream::StreamExt;

    fn service() -> (CoordinatorService, Arc<Hub>) {
        service_with(&[])
    }

    /// A service over a fresh hub of the default run with `--set` overrides.
    fn service_with(overrides: &[String]) -> (CoordinatorService, Arc<Hub>) {
        let cfg = RunConfig::default_with(overrides).unwrap();
        let hub = Arc::new(Hub::new(
            "r1".into(),
            "tok".into(),
            cfg,
            "/tmp/x".into(),
            RunState::start(),
        ));
        (CoordinatorService::new(hub.clone()), hub)
    }

    #[tokio::test]
    async fn watch_status_streams_until_the_run_is_done() {
        let (svc, hub) = service();
        let mut stream = svc
            .watch_status(Request::new(pb::WatchStatusRequest { interval_ms: 50 }))
            .await
            .unwrap()
            .into_inner();
        let first = stream.next().await.unwrap().unwrap();
        assert_eq!(first.phase_name, "pretrain");
        assert_eq!(first.subtasks.len(), 3);
        hub.set_phase(RunState {
            phase: Phase::Done,
            awaiting_checkpoint: false,
        });
        let mut last = first;
        while let Some(s) = stream.next().await {
            last = s.unwrap();
        }
        assert_eq!(
            last.phase,
            pb::Phase::Done as i32,
            "the stream ends after reporting done"
        );
    }

    #[tokio::test]
    async fn a_grpc_actor_early_for_the_learner_is_told_to_retry_and_recorded_once() {
        let (svc, hub) = service_with(&["transport=\"grpc\"".into()]);
        let actor = || pb::RegisterActorRequest {
            run_id: "r1".into(),
            token: "tok".into(),
            ..Default::default()
        };
        let e = svc.register_actor(Request::new(actor())).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unavailable, "{e:?}");
        assert!(hub.actor_count() == 0, "a refused actor is not recorded");
        svc.register_learner(Request::new(pb::RegisterLearnerRequest {
            run_id: "r1".into(),
            token: "tok".into(),
            pid: 7,
            listen_addr: "127.0.0.1:5".into(),
            ..Default::default()
        }))
        .await
        .unwrap();
        // An address actors could not dial is refused, and the one registered stands.
        for bad in ["0.0.0.0:5", "learner", "h:x"] {
            let e = svc
                .register_learner(Request::new(pb::RegisterLearnerRequest {
                    run_id: "r1".into(),
                    token: "tok".into(),
                    pid: 7,
                    listen_addr: bad.into(),
                    ..Default::default()
                }))
                .await
                .unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad}: {e:?}");
            assert!(e.message().contains("listen_addr"), "{e:?}");
        }
        let ok = svc
            .register_actor(Request::new(actor()))
            .await
            .unwrap()
            .into_inner();
        // The first id past the two the coordinator's own actors use.
        assert_eq!((ok.actor_id, ok.learner_addr.as_str()), (2, "127.0.0.1:5"));
        assert_eq!(hub.actor_count(), 1);
    }

    #[tokio::test]
    async fn joins_with_a_wrong_token_or_run_are_refused_with_the_right_codes() {
        let (svc, _) = service();
        let req = |run: &str, token: &str| pb::RegisterActorRequest {
            run_id: run.into(),
            token: token.into(),
            ..Default::default()
        };
        let e = svc
            .register_actor(Request::new(req("r1", "bad")))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = svc
            .register_actor(Request::new(req("r9", "tok")))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        let ok = svc
            .register_actor(Request::new(req("r1", "tok")))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(ok.actor_id, 2);
        assert_eq!(
            ok.env.unwrap().subtasks,
            ["obstacle", "top_reach", "side_reach"]
        );
        let hb = pb::ActorReport {
            run_id: "r1".into(),
            token: "tok".into(),
            actor_id: 7,
            ..Default::default()
        };
        let e = svc.actor_heartbeat(Request::new(hb)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "unknown actor");
    }

    /// The actors' token registers actors and nothing else: the learner's calls and StopRun
    /// refuse it with PERMISSION_DENIED and change nothing; the control token makes every call.
    #[tokio::test]
    async fn the_actors_token_cannot_speak_for_the_learner_or_stop_the_run() {
        let cfg = RunConfig::default_with(&["transport=\"shm\"".into()]).unwrap();
        let hub = Arc::new(
            Hub::new(
                "r1".into(),
                "tok".into(),
                cfg,
                "/tmp/x".into(),
                RunState::start(),
            )
            .with_control_token("ctl".into()),
        );
        let svc = CoordinatorService::new(hub.clone());
        let learner = |token: &str| pb::RegisterLearnerRequest {
            run_id: "r1".into(),
            token: token.into(),
            pid: 42,
            ..Default::default()
        };
        let beat = |token: &str| pb::LearnerReport {
            run_id: "r1".into(),
            token: token.into(),
            ..Default::default()
        };
        let stop = |token: &str| pb::StopRunRequest {
            run_id: "r1".into(),
            token: token.into(),
        };
        for (token, code) in [
            ("tok", tonic::Code::PermissionDenied),
            ("bad", tonic::Code::Unauthenticated),
        ] {
            let e = svc
                .register_learner(Request::new(learner(token)))
                .await
                .unwrap_err();
            assert_eq!(e.code(), code, "register_learner with {token:?}");
            let e = svc
                .learner_heartbeat(Request::new(beat(token)))
                .await
                .unwrap_err();
            assert_eq!(e.code(), code, "learner_heartbeat with {token:?}");
            let e = svc.stop_run(Request::new(stop(token))).await.unwrap_err();
            assert_eq!(e.code(), code, "stop_run with {token:?}");
        }
        assert!(hub.learner_report().is_none(), "no learner was registered");
        assert!(!hub.stop_requested(), "the run was not stopped");
        let actor = pb::RegisterActorRequest {
            run_id: "r1".into(),
            token: "tok".into(),
            ..Default::default()
        };
        assert_eq!(
            svc.register_actor(Request::new(actor))
                .await
                .unwrap()
                .into_inner()
                .actor_id,
            2
        );
        svc.register_learner(Request::new(learner("ctl")))
            .await
            .unwrap();
        svc.stop_run(Request::new(stop("ctl"))).await.unwrap();
        assert!(hub.stop_requested());
    }

    /// A coordinator serves a bounded number of status streams: one more is refused with
    /// RESOURCE_EXHAUSTED, and a stream's slot comes back once its client goes away.
    #[tokio::test]
    async fn status_streams_are_limited_and_their_slots_come_back() {
        let (_, hub) = service();
        let svc = CoordinatorService::with_watchers(hub, 2);
        let watch = || Request::new(pb::WatchStatusRequest { interval_ms: 50 });
        let first = svc.watch_status(watch()).await.unwrap();
        let _second = svc.watch_status(watch()).await.unwrap();
        let e = svc.watch_status(watch()).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("2 status streams"), "{}", e.message());
        drop(first);
        // The dropped stream's task sees its client gone at its next tick (50 ms) and ends.
        let mut again = None;
        for _ in 0..100 {
            tokio::time::sleep(Duration::from_millis(20)).await;
            if let Ok(s) = svc.watch_status(watch()).await {
                again = Some(s);
                break;
            }
        }
        assert!(again.is_some(), "the dropped stream's slot never came back");
    }

    /// Clients that open status streams and never read them do not keep the slots: once a
    /// stream's buffer is full and stays full for its stall time, it ends.
    #[tokio::test]
    async fn status_streams_nobody_reads_give_their_slots_back() {
        let (_, hub) = service();
        let svc = CoordinatorService::with_watchers(hub, 2);
        let watch = || Request::new(pb::WatchStatusRequest { interval_ms: 50 });
        // Held, never read.
        let _a = svc.watch_status(watch()).await.unwrap();
        let _b = svc.watch_status(watch()).await.unwrap();
        assert!(
            svc.watch_status(watch()).await.is_err(),
            "both slots are taken"
        );
        assert_eq!(watch_stall(50), Duration::from_secs(1));
        // The buffer fills in 4 ticks (200 ms), then 1 s of stall ends each stream.
        let started = std::time::Instant::now();
        let mut again = None;
        while again.is_none() && started.elapsed() < Duration::from_secs(10) {
            tokio::time::sleep(Duration::from_millis(50)).await;
            again = svc.watch_status(watch()).await.ok();
        }
        assert!(again.is_some(), "a stream nobody reads kept its slot");
        assert!(
            started.elapsed() >= Duration::from_secs(1),
            "{:?}",
            started.elapsed()
        );
        assert_eq!(watch_stall(60_000), Duration::from_secs(60));
    }
}
