//! Learner checkpoints on disk: one directory per checkpoint with the nets (`weights.psqw`, the
//! checksummed weights format), the replay buffer (`replay.bin`) and where the run was
//! (`state.json`). A checkpoint is written to a temporary directory and renamed into place, so a
//! crash mid-write never leaves a torn checkpoint behind; `LATEST` names the newest one.

use crate::replay::ReplayBuffer;
use psqd_core::weights::WeightsSnapshot;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Bumped when the layout of a checkpoint directory changes.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: {message}")]
    Corrupt { path: PathBuf, message: String },
}

/// Where the learner was when it wrote the checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub format: u32,
    /// Phase name (`pretrain`, `adapt[2]`, …) the learner was in.
    pub phase: String,
    /// The phase's budget was spent: a resume continues with the next phase.
    pub phase_complete: bool,
    pub phase_env_steps: u64,
    pub phase_updates: u64,
    /// Gradient steps per subtask (priority order).
    pub updates: Vec<u64>,
    pub weights_version: u64,
    pub unix_ms: u64,
}

/// A checkpoint read back.
#[derive(Debug)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub state: CheckpointState,
    pub weights: WeightsSnapshot,
    pub replay: ReplayBuffer,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Writes checkpoint `name` under `root` and points `LATEST` at it; returns its directory.
pub fn write(
    root: &Path,
    name: &str,
    state: &CheckpointState,
    weights: &WeightsSnapshot,
    replay: &ReplayBuffer,
) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let dir = root.join(name);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    std::fs::write(tmp.join("weights.psqw"), weights.encode()).map_err(io(&tmp))?;
    replay
        .save(&tmp.join("replay.bin"))
        .map_err(|e| CheckpointError::Corrupt {
            path: tmp.clone(),
            message: e.to_string(),
        })?;
    let json = serde_json::to_vec_pretty(state).expect("plain data serialises");
    std::fs::write(tmp.join("state.json"), json).map_err(io(&tmp))?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    std::fs::rename(&tmp, &dir).map_err(io(&dir))?;
    let latest_tmp = root.join(".LATEST.tmp");
    std::fs::write(&latest_tmp, name).map_err(io(&latest_tmp))?;
    std::fs::rename(&latest_tmp, root.join("LATEST")).map_err(io(root))?;
    Ok(dir)
}

/// Reads the checkpoint in `dir`, checking every part.
pub fn read(dir: &Path) -> Result<Checkpoint, CheckpointError> {
    let corrupt = |message: String| CheckpointError::Corrupt {
        path: dir.to_owned(),
        message,
    };
    let state: CheckpointState =
        serde_json::from_slice(&std::fs::read(dir.join("state.json")).map_err(io(dir))?)
            .map_err(|e| corrupt(format!("state.json: {e}")))?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(corrupt(format!(
            "format {} (this build reads {CHECKPOINT_FORMAT})",
            state.format
        )));
    }
    let weights =
        WeightsSnapshot::decode(&std::fs::read(dir.join("weights.psqw")).map_err(io(dir))?)
            .map_err(|e| corrupt(format!("weights.psqw: {e}")))?;
    let replay = ReplayBuffer::load(&dir.join("replay.bin"))
        .map_err(|e| corrupt(format!("replay.bin: {e}")))?;
    Ok(Checkpoint {
        dir: dir.to_owned(),
        state,
        weights,
        replay,
    })
}

/// The directory `LATEST` names under `root`, if any.
pub fn latest(root: &Path) -> Option<PathBuf> {
    let name = std::fs::read_to_string(root.join("LATEST")).ok()?;
    let dir = root.join(name.trim());
    dir.is_dir().then_some(dir)
}

/// Reads only the nets of the checkpoint in `dir` (evaluation needs nothing else).
pub fn read_weights(dir: &Path) -> Result<WeightsSnapshot, CheckpointError> {
    WeightsSnapshot::decode(&std::fs::read(dir.join("weights.psqw")).map_err(io(dir))?).map_err(
        |e| CheckpointError::Corrupt {
            path: dir.to_owned(),
            message: format!("weights.psqw: {e}"),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_core::Rng;
    use psqd_core::nn::{Activation, Mlp, MlpSpec};

    fn state(phase: &str) -> CheckpointState {
        CheckpointState {
            format: CHECKPOINT_FORMAT,
            phase: phase.into(),
            phase_complete: true,
            phase_env_steps: 10,
            phase_updates: 20,
            updates: vec![20, 20],
            weights_version: 3,
            unix_ms: 1,
        }
    }

    #[test]
    fn round_trip_latest_and_corruption() {
        let root = std::env::temp_dir().join(format!("psqd-ckpt-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let spec = MlpSpec {
            input_dim: 3,
            hidden: vec![4],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let weights = WeightsSnapshot {
            version: 3,
            nets: vec![("q/a".into(), Mlp::new(spec, &mut Rng::new(1)).unwrap())],
        };
        let mut replay = ReplayBuffer::new(1, 2, 2, 10).unwrap();
        replay
            .push(&[0.5], &[0.1, 0.2], &[-1.0, 0.0], &[false, true], &[0.6])
            .unwrap();
        assert_eq!(latest(&root), None);
        let dir = write(&root, "pretrain", &state("pretrain"), &weights, &replay).unwrap();
        write(&root, "adapt[2]", &state("adapt[2]"), &weights, &replay).unwrap();
        assert_eq!(latest(&root), Some(root.join("adapt[2]")));
        let back = read(&dir).unwrap();
        assert_eq!(back.state, state("pretrain"));
        assert_eq!(back.weights, weights);
        assert_eq!(back.replay.len(), 1);
        // A flipped byte in the nets is caught by the checksum.
        let path = dir.join("weights.psqw");
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0xFF;
        std::fs::write(&path, bytes).unwrap();
        assert!(matches!(read(&dir), Err(CheckpointError::Corrupt { .. })));
        std::fs::remove_dir_all(&root).unwrap();
    }
}
