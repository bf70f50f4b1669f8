//! The `psqd.v1.Policy` gRPC service: a run's agent answering `Act` and `GetPolicyInfo`. The
//! acting is `psqd_analysis::serve`'s; here are only the proto forms and the status codes.

use psqd_analysis::serve::{Agent, Mode};
use psqd_core::policy::PolicyError;
use psqd_proto::v1 as pb;
use psqd_proto::v1::policy_server::Policy;
use std::path::Path;
use std::sync::{Arc, Mutex, PoisonError};
use tonic::{Request, Response, Status};

/// The one place acting errors become gRPC status codes: what is wrong with the request is
/// `INVALID_ARGUMENT`, anything else `INTERNAL`.
fn to_status(e: PolicyError) -> Status {
    match e {
        PolicyError::ObsDim { .. } | PolicyError::ObsNotFinite(_) => {
            Status::invalid_argument(e.to_string())
        }
        other => Status::internal(other.to_string()),
    }
}

/// The request's mode; a value the proto does not name is `INVALID_ARGUMENT`.
fn mode_of(mode: i32) -> Result<Mode, Status> {
    match pb::ActMode::try_from(mode) {
        Ok(pb::ActMode::Sample) => Ok(Mode::Sample),
        Ok(pb::ActMode::Greedy) => Ok(Mode::Greedy),
        Err(_) => Err(Status::invalid_argument(format!(
            "mode {mode} is not an ActMode (0: ACT_MODE_SAMPLE, 1: ACT_MODE_GREEDY)"
        ))),
    }
}

/// The service over one agent. Requests act one at a time (the arbiter reuses its buffers); one
/// action of the default point-nav agent takes under 0.1 ms (BENCHMARKS.md).
#[derive(Debug, Clone)]
pub struct PolicyService {
    agent: Arc<Mutex<Agent>>,
    info: pb::PolicyInfo,
}

impl PolicyService {
    /// Serves `agent`, loaded from the run in `run_dir`.
    pub fn new(agent: Agent, run_dir: &Path) -> Self {
        let a = agent.about();
        let info = pb::PolicyInfo {
            env: a.env.clone(),
            obs_dim: a.obs_dim as u32,
            action_dim: a.action_dim as u32,
            subtasks: a.subtasks.clone(),
            levels: a.subtasks.len() as u32,
            epsilon: a.epsilon.clone(),
            phase: a.phase.clone(),
            weights_version: a.weights_version,
            proposals: a.proposals.to_owned(),
            run_dir: run_dir.display().to_string(),
        };
        Self {
            agent: Arc::new(Mutex::new(agent)),
            info,
        }
    }

    /// What `GetPolicyInfo` answers.
    pub fn info(&self) -> &pb::PolicyInfo {
        &self.info
    }

    /// `Act` without the transport.
    pub fn act(&self, req: &pb::ActRequest) -> Result<pb::ActReply, Status> {
        let mode = mode_of(req.mode)?;
        // A panic inside `act` leaves nothing half-done that the next request could see: the
        // arbiter's buffers are rewritten by every call.
        let mut agent = self.agent.lock().unwrap_or_else(PoisonError::into_inner);
        let acted = agent
            .act(&req.observation, mode, req.seed)
            .map_err(to_status)?;
        Ok(pb::ActReply {
            action: acted.action,
            level: acted.level as u32,
            allowed_fraction: acted.allowed_fraction,
            candidates: acted.candidates as u32,
            weights_version: self.info.weights_version,
        })
    }
}

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActReply>, Status> {
        PolicyService::act(self, req.get_ref()).map(Response::new)
    }

    async fn get_policy_info(
        &self,
        _: Request<pb::GetPolicyInfoRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        Ok(Response::new(self.info.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_run::RunConfig;

    /// The default point-nav agent with untrained nets of its shapes.
    fn service() -> PolicyService {
        let cfg = RunConfig::default_with(&[]).unwrap();
        let policy = psqd_analysis::export::untrained(&cfg, 2).unwrap();
        PolicyService::new(Agent::new(&policy, 0).unwrap(), Path::new("runs/x"))
    }

    fn request(observation: Vec<f32>, mode: i32, seed: Option<u64>) -> pb::ActRequest {
        pb::ActRequest {
            observation,
            mode,
            seed,
        }
    }

    #[test]
    fn info_describes_the_agent_and_a_reply_carries_its_level_and_share() {
        let svc = service();
        let info = svc.info();
        assert_eq!(info.subtasks, ["obstacle", "top_reach", "side_reach"]);
        assert_eq!((info.obs_dim, info.action_dim, info.levels), (2, 2, 3));
        assert_eq!(info.epsilon.len(), 2);
        assert_eq!(
            (info.phase.as_str(), info.weights_version),
            ("untrained", 0)
        );
        assert_eq!(
            (info.proposals.as_str(), info.run_dir.as_str()),
            ("grid", "runs/x")
        );
        for mode in [pb::ActMode::Sample, pb::ActMode::Greedy] {
            let r = svc
                .act(&request(vec![0.0, -3.0], mode as i32, Some(4)))
                .unwrap();
            assert_eq!(r.action.len(), 2);
            assert!(r.action.iter().all(|v| (-1.0..=1.0).contains(v)), "{r:?}");
            assert!((1..=3).contains(&r.level), "{r:?}");
            assert!(
                r.allowed_fraction > 0.0 && r.allowed_fraction <= 1.0,
                "{r:?}"
            );
            assert_eq!((r.candidates, r.weights_version), (100, 0));
        }
    }

    #[test]
    fn a_bad_request_is_invalid_argument_naming_what_is_wrong() {
        let svc = service();
        for (req, says) in [
            (
                request(vec![0.0], 0, None),
                "observation has 1 values, expected 2",
            ),
            (request(vec![f32::NAN, 0.0], 0, None), "non-finite"),
            (request(vec![0.0, 0.0], 7, None), "mode 7 is not an ActMode"),
        ] {
            let e = svc.act(&req).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
            assert!(e.message().contains(says), "{e:?}");
        }
        assert!(svc.act(&request(vec![0.0, 0.0], 0, None)).is_ok());
    }
}
