//! Learner checkpoints on disk: one directory per checkpoint with the nets (`weights.psqw`, the
//! checksummed weights format), the replay buffer (`replay.bin`) and where the run was
//! (`state.json`), and the complete training state (`learner_state.bin`, see
//! [`Learner::save_state`](crate::trainer::Learner::save_state): targets, optimisers, counters,
//! RNG streams, constraints) so a killed learner resumes exactly where it was. A checkpoint is written to a temporary directory and renamed into place, so a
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
    /// `learner_state.bin`, for `Learner::restore_state`; `None` in checkpoints written before
    /// the file existed (they resume from the nets alone).
    pub learner_state: Option<Vec<u8>>,
}

/// The file holding the complete training state in a checkpoint directory.
pub const LEARNER_STATE_FILE: &str = "learner_state.bin";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Writes checkpoint `name` under `root` and points `LATEST` at it; returns its directory.
/// `learner_state` is the blob of `Learner::save_state`.
pub fn write(
    root: &Path,
    name: &str,
    state: &CheckpointState,
    weights: &WeightsSnapshot,
    replay: &ReplayBuffer,
    learner_state: &[u8],
) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let dir = root.join(name);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    std::fs::write(tmp.join("weights.psqw"), weights.encode()).map_err(io(&tmp))?;
    std::fs::write(tmp.join(LEARNER_STATE_FILE), learner_state).map_err(io(&tmp))?;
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

/// Reads the checkpoint in `dir`, checking every part (`learner_state.bin` is checked when it is
/// restored, against the learner it goes into).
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
    let state_path = dir.join(LEARNER_STATE_FILE);
    let learner_state = match std::fs::read(&state_path) {
        Ok(bytes) => Some(bytes),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(io(&state_path)(e)),
    };
    Ok(Checkpoint {
        dir: dir.to_owned(),
        state,
        weights,
        replay,
        learner_state,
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
        let learner_state = b"opaque learner state".to_vec();
        assert_eq!(latest(&root), None);
        let w = |name: &str| {
            write(&root, name, &state(name), &weights, &replay, &learner_state).unwrap()
        };
        let dir = w("pretrain");
        let older = w("adapt[2]");
        assert_eq!(latest(&root), Some(root.join("adapt[2]")));
        let back = read(&dir).unwrap();
        assert_eq!(back.state, state("pretrain"));
        assert_eq!(back.weights, weights);
        assert_eq!(back.replay.len(), 1);
        assert_eq!(back.learner_state.as_deref(), Some(&learner_state[..]));
        // A checkpoint from before `learner_state.bin` existed still reads, without it.
        std::fs::remove_file(older.join(LEARNER_STATE_FILE)).unwrap();
        let old = read(&older).unwrap();
        assert_eq!(old.learner_state, None);
        assert_eq!(old.weights, weights);
        // A flipped byte in the nets is caught by the checksum.
        let path = dir.join("weights.psqw");
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0xFF;
        std::fs::write(&path, bytes).unwrap();
        assert!(matches!(read(&dir), Err(CheckpointError::Corrupt { .. })));
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A real learner's state goes through a checkpoint on disk and restores exactly.
    #[test]
    fn learner_state_round_trips_through_a_checkpoint() {
        use crate::config::LearnerConfig;
        use crate::trainer::Learner;
        let root = std::env::temp_dir().join(format!("psqd-ckpt-state-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let spec = psqd_core::EnvSpec {
            name: "toy".into(),
            obs_dim: 1,
            action_dim: 2,
            subtasks: vec!["a".into(), "b".into()],
            horizon: 10,
        };
        let mut cfg = LearnerConfig {
            hidden: vec![8],
            batch_size: 4,
            eps: vec![1.0],
            ..LearnerConfig::default()
        };
        cfg.sampler.grid.side = 4;
        let mut replay = ReplayBuffer::new(1, 2, 2, 10).unwrap();
        for i in 0..6 {
            let x = i as f32 * 0.1;
            replay
                .push(&[x], &[x, -x], &[-1.0, x], &[false, false], &[x + 0.1])
                .unwrap();
        }
        let mut l = Learner::new(cfg.clone(), spec.clone()).unwrap();
        l.train(&replay, 3)
            .into_iter()
            .for_each(|r| assert!(r.is_ok()));
        l.begin_adaptation(2).unwrap();
        l.train(&replay, 2)
            .into_iter()
            .for_each(|r| assert!(r.is_ok()));
        let dir = write(
            &root,
            "adapt[2]",
            &state("adapt[2]"),
            &l.snapshot(3),
            &replay,
            &l.save_state(),
        )
        .unwrap();
        let back = read(&dir).unwrap();
        let mut fresh = Learner::new(cfg, spec).unwrap();
        fresh
            .restore_state(back.learner_state.as_deref().unwrap())
            .unwrap();
        assert_eq!(fresh.save_state(), l.save_state());
        assert_eq!(fresh.active(), vec![1]);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
