//! `[limits]`: bounds on what the learner accepts, and on a run's size.

use super::{ConfigError, TransportKind, invalid};
use psqd_core::EnvSpec;
use psqd_core::wire::{MAX_ACTION_DIM, MAX_OBS_DIM, MAX_SUBTASKS, WireDims, WireError};
use serde::{Deserialize, Serialize};

/// Bounds on the values the learner accepts, beyond finiteness: a record outside them is
/// refused whole (a finite reward of 3e38 overflows the loss as surely as a NaN), counted in the
/// status with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Largest |value| of an observation component.
    pub max_abs_obs: f32,
    /// Half-width of the action box the recorded actions must lie in: the environments' box is
    /// [−1, 1]^d, and the grid sampler's jitter may reach a little beyond it.
    pub max_abs_action: f32,
    /// Largest |reward| of any subtask.
    pub max_abs_reward: f32,
    /// Most actors one run takes, spawned and joined: the coordinator's slots, the learner's
    /// streams and the shared memory's publishers are all sized by it.
    pub max_actors: usize,
    /// Bytes the learner's gRPC ingest may hold across all streams and connections: batches
    /// read and not yet trained on, and the HTTP/2 windows (see docs/operations.md, "Memory").
    pub ingest_bytes: u64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_abs_obs: 1e4,
            max_abs_action: 2.0,
            max_abs_reward: 1e4,
            max_actors: DEFAULT_MAX_ACTORS,
            ingest_bytes: DEFAULT_INGEST_BYTES,
        }
    }
}

/// The default of `limits.max_actors`.
pub const DEFAULT_MAX_ACTORS: usize = 16;
/// The largest `limits.max_actors`: an actor id must fit the shared-memory record's 12 bits.
pub const MAX_ACTORS_LIMIT: usize = 4095;
/// The default of `limits.ingest_bytes`, 256 MiB: with the replay and the nets it fits the
/// 2 GiB the Kubernetes manifests give the learner's pod.
pub const DEFAULT_INGEST_BYTES: u64 = 256 << 20;
/// The smallest `limits.ingest_bytes`: room for the HTTP/2 windows of every stream at their
/// smallest (32 MiB) and as much again for batches.
pub const MIN_INGEST_BYTES: u64 = 64 << 20;

impl LimitsConfig {
    /// The same bounds as the wire check takes them.
    pub fn values(&self) -> psqd_core::wire::ValueLimits {
        psqd_core::wire::ValueLimits {
            max_abs_obs: self.max_abs_obs,
            max_abs_action: self.max_abs_action,
            max_abs_reward: self.max_abs_reward,
        }
    }
}

impl LimitsConfig {
    /// Every bound positive and finite, the run's size within what the transport holds.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_ACTORS_LIMIT).contains(&self.max_actors) {
            return Err(invalid(
                "limits.max_actors",
                format!("{} is not in 1..={MAX_ACTORS_LIMIT}", self.max_actors),
            ));
        }
        if self.ingest_bytes < MIN_INGEST_BYTES {
            return Err(invalid(
                "limits.ingest_bytes",
                format!(
                    "{} is below the smallest budget, {MIN_INGEST_BYTES} (64 MiB)",
                    self.ingest_bytes
                ),
            ));
        }
        self.values().validate().map_err(|e| match e {
            psqd_core::wire::WireError::BadLimit { key, value } => {
                invalid(key, format!("{value} must be positive and finite"))
            }
            other => invalid("limits", other.to_string()),
        })
    }
}

/// Local actors within `limits.max_actors`; none only when actors join over gRPC.
pub(super) fn validate_actors(
    actors: usize,
    transport: TransportKind,
    max_actors: usize,
) -> Result<(), ConfigError> {
    if actors > max_actors {
        return Err(invalid(
            "actors",
            format!("{actors} is not in 0..={max_actors} (limits.max_actors)"),
        ));
    }
    if actors == 0 && transport != TransportKind::Grpc {
        return Err(invalid(
            "actors",
            "0 (only actors joining from other hosts) needs transport = \"grpc\": over shm \
             actors run on the learner's host",
        ));
    }
    Ok(())
}

/// The run's dimensions within what one transition record holds: observations of 1 to
/// [`MAX_OBS_DIM`] values, actions of 1 to [`MAX_ACTION_DIM`], 1 to [`MAX_SUBTASKS`] subtasks.
/// The shared-memory record has fixed arrays of those sizes, and the gRPC transport checks the
/// same bounds on connect and on every batch, so a larger environment could not send a single
/// transition; it is refused here, before anything starts, instead of by every actor.
pub(super) fn validate_dims(spec: &EnvSpec) -> Result<(), ConfigError> {
    let Err(e) = WireDims::from_spec(spec) else {
        return Ok(());
    };
    let (key, what, max, limit) = match e {
        WireError::DimTooLarge {
            what: "n_subtasks",
            value,
            ..
        } => (
            "subtasks",
            format!("{value} subtasks"),
            MAX_SUBTASKS,
            "MAX_SUBTASKS",
        ),
        WireError::DimTooLarge {
            what: "action_dim",
            value,
            ..
        } => (
            "env",
            format!("{}'s actions have {value} dimensions", spec.name),
            MAX_ACTION_DIM,
            "MAX_ACTION_DIM",
        ),
        WireError::DimTooLarge {
            what: "obs_dim",
            value,
            ..
        } => (
            "env",
            format!("{}'s observations have {value} values", spec.name),
            MAX_OBS_DIM,
            "MAX_OBS_DIM",
        ),
        other => return Err(invalid("env", other.to_string())),
    };
    Err(invalid(
        key,
        format!(
            "{what}, but a transition record holds 1 to {max} (psqd_core::wire::{limit}, the \
             shared-memory record's fixed size; gRPC checks the same bound)"
        ),
    ))
}
