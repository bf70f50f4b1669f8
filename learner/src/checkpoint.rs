//! Learner checkpoints on disk: one directory per checkpoint with the nets (`weights.psqw`, the
//! checksummed weights format), the replay buffer (`replay.bin`; while an adaptation refines
//! its constraints on the data before the filter, that one too, `replay_unfiltered.bin`), where
//! the run was
//! (`state.json`), the complete training state (`learner_state.bin`, see
//! [`Learner::save_state`](crate::trainer::Learner::save_state): targets, optimisers, counters,
//! RNG streams, constraints) so a killed learner resumes exactly where it was, and a manifest
//! (`MANIFEST.json`) with every file's size and checksum.
//!
//! ```text
//! checkpoints/LATEST                      names the newest checkpoint (for people and tools)
//! checkpoints/000003-pretrain/            a checkpoint: never changed once it has its name
//! checkpoints/000004-periodic/            (`<seq>-<tag>`, seq increasing)
//! checkpoints/.000005-periodic.tmp-PID/   one being written
//! checkpoints/000002-periodic.corrupt/    one that failed verification, kept to be looked at
//! ```
//!
//! Crash safety, step by step ([`write`]): the files go into a temporary directory, each
//! `fsync`ed, the manifest last; the directory is `fsync`ed and renamed to its final name, and
//! the root `fsync`ed — from here on the checkpoint is complete. Then `LATEST` is switched to it
//! by an atomic rename of a `fsync`ed file, and only then are superseded checkpoints removed
//! ([`prune`]). A crash at any step leaves every earlier checkpoint intact. On start,
//! [`recover`] removes what crashed writers left, and a resume takes the newest checkpoint that
//! verifies ([`newest_valid`]): a corrupt one is skipped (and said so), never used.

use crate::replay::ReplayBuffer;
use psqd_core::durable;
use psqd_core::weights::{WeightsSnapshot, fnv1a64};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Bumped when the content of `state.json` changes.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// The file naming the newest checkpoint directory.
pub const LATEST_FILE: &str = "LATEST";
/// The file holding the complete training state in a checkpoint directory.
pub const LEARNER_STATE_FILE: &str = "learner_state.bin";
/// Sizes and checksums of a checkpoint's files, written last.
pub const MANIFEST_FILE: &str = "MANIFEST.json";
const WEIGHTS_FILE: &str = "weights.psqw";
const REPLAY_FILE: &str = "replay.bin";
const UNFILTERED_REPLAY_FILE: &str = "replay_unfiltered.bin";
const STATE_FILE: &str = "state.json";
/// Suffix given to a checkpoint directory that failed verification.
pub const CORRUPT_SUFFIX: &str = ".corrupt";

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
    /// Sound, but not what the caller can continue from (e.g. a mid-phase checkpoint of
    /// another phase).
    #[error("checkpoint {path}: {message}")]
    Unsuitable { path: PathBuf, message: String },
    #[error("checkpoint tag {0:?} cannot name a directory")]
    BadTag(String),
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
    /// `replay_unfiltered.bin`: the replay the refined constraints train on, when the phase
    /// keeps one (`None` otherwise, and in checkpoints written before the file existed).
    pub unfiltered_replay: Option<ReplayBuffer>,
    /// `learner_state.bin`, for `Learner::restore_state`; `None` in checkpoints written before
    /// the file existed (they resume from the nets alone).
    pub learner_state: Option<Vec<u8>>,
}

/// One file's entry in `MANIFEST.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestEntry {
    name: String,
    bytes: u64,
    /// FNV-1a (64 bit) of the file's bytes, hex.
    fnv1a64: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    files: Vec<ManifestEntry>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    }
}

fn corrupt(dir: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Corrupt {
        path: dir.to_owned(),
        message: message.into(),
    }
}

/// A committed checkpoint directory under a root, as its name says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    pub dir: PathBuf,
    /// Write order (0 for directories of the layout before sequence numbers).
    pub seq: u64,
    /// What it was written for: a phase name, `periodic` or `interrupted`.
    pub tag: String,
}

/// Tags of the checkpoints written inside a phase (the others end one).
const MID_PHASE_TAGS: [&str; 2] = ["periodic", "interrupted"];

/// Whether `tag` marks a checkpoint written mid-phase rather than at a phase's end.
pub fn is_mid_phase(tag: &str) -> bool {
    MID_PHASE_TAGS.contains(&tag)
}

/// `<seq>-<tag>` → (seq, tag); a plain tag is the layout before sequence numbers (seq 0).
/// Hidden names (temporaries) and quarantined ones are no checkpoints.
fn parse_name(name: &str) -> Option<(u64, String)> {
    if name.starts_with('.') || name.ends_with(CORRUPT_SUFFIX) || name == LATEST_FILE {
        return None;
    }
    let digits = name.bytes().take_while(u8::is_ascii_digit).count();
    if digits > 0
        && let Some(tag) = name[digits..].strip_prefix('-')
        && !tag.is_empty()
    {
        return Some((name[..digits].parse().ok()?, tag.to_owned()));
    }
    Some((0, name.to_owned()))
}

fn check_tag(tag: &str) -> Result<(), CheckpointError> {
    let ok = !tag.is_empty()
        && !tag.starts_with('.')
        && !tag.ends_with(CORRUPT_SUFFIX)
        && tag != LATEST_FILE
        && !tag.bytes().next().is_some_and(|b| b.is_ascii_digit())
        && tag
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_[]-".contains(&b));
    if ok {
        Ok(())
    } else {
        Err(CheckpointError::BadTag(tag.to_owned()))
    }
}

/// Every committed checkpoint under `root`, oldest first (a missing root has none).
pub fn list(root: &Path) -> Result<Vec<Entry>, CheckpointError> {
    let rd = match std::fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(root)(e)),
    };
    let mut out = Vec::new();
    for e in rd {
        let e = e.map_err(io(root))?;
        if !e.file_type().map_err(io(root))?.is_dir() {
            continue;
        }
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some((seq, tag)) = parse_name(&name) {
            out.push(Entry {
                dir: e.path(),
                seq,
                tag,
            });
        }
    }
    out.sort_by(|a, b| (a.seq, &a.dir).cmp(&(b.seq, &b.dir)));
    Ok(out)
}

fn next_seq(root: &Path) -> Result<u64, CheckpointError> {
    let mut max = 0;
    for e in std::fs::read_dir(root).map_err(io(root))? {
        let name = e.map_err(io(root))?.file_name();
        let name = name.to_string_lossy();
        // Temporaries (`.<seq>-…`) and quarantined directories count too: names never repeat.
        let digits: String = name
            .trim_start_matches('.')
            .chars()
            .take_while(char::is_ascii_digit)
            .collect();
        if let Ok(seq) = digits.parse::<u64>() {
            max = max.max(seq);
        }
    }
    Ok(max + 1)
}

/// Writes checkpoint `tag` under `root` as a new directory, makes `LATEST` name it, then removes
/// superseded checkpoints; returns its directory. `learner_state` is the blob of
/// `Learner::save_state`. Only one writer may use a root at a time (the run's learner).
pub fn write(
    root: &Path,
    tag: &str,
    state: &CheckpointState,
    weights: &WeightsSnapshot,
    replay: &ReplayBuffer,
    learner_state: &[u8],
) -> Result<PathBuf, CheckpointError> {
    write_with(root, tag, state, weights, replay, None, learner_state)
}

/// [`write`], with the unfiltered replay of a refining adaptation when there is one.
pub fn write_with(
    root: &Path,
    tag: &str,
    state: &CheckpointState,
    weights: &WeightsSnapshot,
    replay: &ReplayBuffer,
    unfiltered_replay: Option<&ReplayBuffer>,
    learner_state: &[u8],
) -> Result<PathBuf, CheckpointError> {
    check_tag(tag)?;
    std::fs::create_dir_all(root).map_err(io(root))?;
    let seq = next_seq(root)?;
    let name = format!("{seq:06}-{tag}");
    let dir = root.join(&name);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    let mut files: Vec<(&str, Vec<u8>)> = vec![
        (WEIGHTS_FILE, weights.encode()),
        (LEARNER_STATE_FILE, learner_state.to_vec()),
        (REPLAY_FILE, replay.to_bytes()),
        (
            STATE_FILE,
            serde_json::to_vec_pretty(state).expect("plain data serialises"),
        ),
    ];
    if let Some(r) = unfiltered_replay {
        files.push((UNFILTERED_REPLAY_FILE, r.to_bytes()));
    }
    let manifest = Manifest {
        files: files
            .iter()
            .map(|(name, bytes)| ManifestEntry {
                name: (*name).to_owned(),
                bytes: bytes.len() as u64,
                fnv1a64: format!("{:016x}", fnv1a64(bytes)),
            })
            .collect(),
    };
    let written = (|| -> std::io::Result<()> {
        // 1. Every file, synced, in a directory nobody reads.
        std::fs::create_dir(&tmp)?;
        for (file, bytes) in &files {
            durable::write_new_synced(&tmp.join(file), bytes)?;
            psqd_core::fault::point(&format!("checkpoint:wrote:{file}"));
        }
        // 2. The manifest last: its presence says the files before it are complete.
        let json = serde_json::to_vec_pretty(&manifest).expect("plain data serialises");
        durable::write_new_synced(&tmp.join(MANIFEST_FILE), &json)?;
        durable::sync_dir(&tmp)?;
        // 3. The final name, durably: the checkpoint exists from here on.
        std::fs::rename(&tmp, &dir)?;
        durable::sync_dir(root)?;
        psqd_core::fault::point("checkpoint:renamed");
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(io(&dir)(e));
    }
    // 4. LATEST names it (atomic rename of a synced file), 5. then the old ones go.
    durable::write_atomic(&root.join(LATEST_FILE), name.as_bytes()).map_err(io(root))?;
    prune(root, seq)?;
    Ok(dir)
}

/// Removes checkpoints superseded by the one with sequence number `newest`: of each phase-end
/// tag only the newest stays, of the mid-phase ones (`periodic`, `interrupted`) the newest one
/// before `newest` stays as a fallback. Nothing at or after `newest` is touched.
pub fn prune(root: &Path, newest: u64) -> Result<(), CheckpointError> {
    let entries = list(root)?;
    let mut keep_mid_fallback = true;
    let mut seen_tags = std::collections::HashSet::new();
    let mut removed = false;
    for e in entries.iter().rev() {
        let first_of_tag = seen_tags.insert(e.tag.clone());
        if e.seq >= newest {
            continue;
        }
        let keep = if is_mid_phase(&e.tag) {
            std::mem::replace(&mut keep_mid_fallback, false)
        } else {
            first_of_tag
        };
        if !keep {
            std::fs::remove_dir_all(&e.dir).map_err(io(&e.dir))?;
            removed = true;
        }
    }
    if removed {
        durable::sync_dir(root).map_err(io(root))?;
    }
    Ok(())
}

/// What [`recover`] removed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Recovered {
    /// Temporary checkpoint directories and `LATEST` files of writers that died mid-write.
    pub removed: Vec<PathBuf>,
}

/// Removes what writers that died mid-write left under `root`: temporary checkpoint
/// directories and temporary `LATEST` files. Call it only while no writer of this root runs
/// (the coordinator before it starts the learner, a learner as it starts).
pub fn recover(root: &Path) -> Result<Recovered, CheckpointError> {
    let mut out = Recovered::default();
    let rd = match std::fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(io(root)(e)),
    };
    for e in rd {
        let e = e.map_err(io(root))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let path = e.path();
        let is_dir = e.file_type().map_err(io(root))?.is_dir();
        if is_dir && name.starts_with('.') && name.contains(".tmp-") {
            std::fs::remove_dir_all(&path).map_err(io(&path))?;
            out.removed.push(path);
        } else if !is_dir && (durable::is_tmp_of(&name, LATEST_FILE) || name == ".LATEST.tmp") {
            std::fs::remove_file(&path).map_err(io(&path))?;
            out.removed.push(path);
        }
    }
    if !out.removed.is_empty() {
        durable::sync_dir(root).map_err(io(root))?;
    }
    out.removed.sort();
    Ok(out)
}

/// The directory `LATEST` names under `root`, if it exists.
pub fn latest(root: &Path) -> Option<PathBuf> {
    let name = std::fs::read_to_string(root.join(LATEST_FILE)).ok()?;
    let name = name.trim();
    parse_name(name)?;
    let dir = root.join(name);
    dir.is_dir().then_some(dir)
}

/// Makes `LATEST` name `dir` (a checkpoint under `root`), unless it already does.
pub fn point_latest_at(root: &Path, dir: &Path) -> Result<(), CheckpointError> {
    if latest(root).as_deref() == Some(dir) {
        return Ok(());
    }
    let name = dir
        .file_name()
        .ok_or_else(|| corrupt(dir, "not a checkpoint directory"))?;
    durable::write_atomic(&root.join(LATEST_FILE), name.as_encoded_bytes()).map_err(io(root))
}

/// The newest checkpoint written for `tag` (e.g. a phase's end), unverified.
pub fn find(root: &Path, tag: &str) -> Result<Option<PathBuf>, CheckpointError> {
    Ok(list(root)?
        .into_iter()
        .rev()
        .find(|e| e.tag == tag)
        .map(|e| e.dir))
}

/// The outcome of looking for the newest usable checkpoint.
#[derive(Debug)]
pub struct Selection<T> {
    /// The newest checkpoint that passed the check, with what the check returned.
    pub chosen: Option<(PathBuf, T)>,
    /// Newer checkpoints that failed it, newest first, with why.
    pub skipped: Vec<(PathBuf, CheckpointError)>,
}

/// Tries the checkpoints under `root` from the newest down (at equal sequence numbers, the
/// one `LATEST` names first) and returns the first that `check` accepts, with the ones it
/// refused on the way.
pub fn newest_valid<T>(
    root: &Path,
    mut check: impl FnMut(&Entry) -> Result<T, CheckpointError>,
) -> Result<Selection<T>, CheckpointError> {
    let latest = latest(root);
    let mut entries = list(root)?;
    entries.sort_by_key(|e| (e.seq, Some(&e.dir) == latest.as_ref()));
    let mut skipped = Vec::new();
    for e in entries.into_iter().rev() {
        match check(&e) {
            Ok(v) => {
                return Ok(Selection {
                    chosen: Some((e.dir, v)),
                    skipped,
                });
            }
            Err(err) => skipped.push((e.dir, err)),
        }
    }
    Ok(Selection {
        chosen: None,
        skipped,
    })
}

/// Renames a checkpoint that failed verification to `<name>.corrupt`, so that no resume tries
/// it again and it stays for a look; returns the new path.
pub fn quarantine(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let mut name = dir
        .file_name()
        .ok_or_else(|| corrupt(dir, "not a checkpoint directory"))?
        .to_os_string();
    name.push(CORRUPT_SUFFIX);
    let to = dir.with_file_name(name);
    std::fs::rename(dir, &to).map_err(io(dir))?;
    durable::sync_dir(durable::parent_of(dir)).map_err(io(dir))?;
    Ok(to)
}

fn read_manifest(dir: &Path) -> Result<Option<Manifest>, CheckpointError> {
    match std::fs::read(dir.join(MANIFEST_FILE)) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| corrupt(dir, format!("{MANIFEST_FILE}: {e}"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(dir)(e)),
    }
}

/// The bytes of `file` in `dir`, checked against the manifest when there is one. Directories
/// of the layout before sequence numbers have none; every later one must.
fn read_checked(
    dir: &Path,
    manifest: Option<&Manifest>,
    file: &str,
) -> Result<Option<Vec<u8>>, CheckpointError> {
    let bytes = match std::fs::read(dir.join(file)) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if manifest.is_some_and(|m| m.files.iter().any(|f| f.name == file)) {
                return Err(corrupt(dir, format!("{file} is missing")));
            }
            return Ok(None);
        }
        Err(e) => return Err(io(dir)(e)),
    };
    if let Some(m) = manifest {
        let entry = m
            .files
            .iter()
            .find(|f| f.name == file)
            .ok_or_else(|| corrupt(dir, format!("{file} is not in {MANIFEST_FILE}")))?;
        if bytes.len() as u64 != entry.bytes {
            return Err(corrupt(
                dir,
                format!(
                    "{file} has {} bytes, the manifest says {}",
                    bytes.len(),
                    entry.bytes
                ),
            ));
        }
        let sum = format!("{:016x}", fnv1a64(&bytes));
        if sum != entry.fnv1a64 {
            return Err(corrupt(
                dir,
                format!(
                    "{file}: checksum {sum}, the manifest says {}",
                    entry.fnv1a64
                ),
            ));
        }
    }
    Ok(Some(bytes))
}

fn manifest_of(dir: &Path) -> Result<Option<Manifest>, CheckpointError> {
    let manifest = read_manifest(dir)?;
    let numbered = dir
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(parse_name)
        .is_some_and(|(seq, _)| seq > 0);
    if manifest.is_none() && numbered {
        return Err(corrupt(
            dir,
            format!("no {MANIFEST_FILE}: the checkpoint was never completed"),
        ));
    }
    Ok(manifest)
}

fn required(dir: &Path, file: &str, bytes: Option<Vec<u8>>) -> Result<Vec<u8>, CheckpointError> {
    bytes.ok_or_else(|| corrupt(dir, format!("{file} is missing")))
}

fn parse_state(dir: &Path, bytes: &[u8]) -> Result<CheckpointState, CheckpointError> {
    let state: CheckpointState =
        serde_json::from_slice(bytes).map_err(|e| corrupt(dir, format!("{STATE_FILE}: {e}")))?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(corrupt(
            dir,
            format!(
                "format {} (this build reads {CHECKPOINT_FORMAT})",
                state.format
            ),
        ));
    }
    Ok(state)
}

/// Checks every file of the checkpoint in `dir` against its manifest and returns its state
/// (what a resume decision needs, without decoding the replay).
pub fn verify(dir: &Path) -> Result<CheckpointState, CheckpointError> {
    let manifest = manifest_of(dir)?;
    for file in [
        WEIGHTS_FILE,
        REPLAY_FILE,
        UNFILTERED_REPLAY_FILE,
        LEARNER_STATE_FILE,
    ] {
        read_checked(dir, manifest.as_ref(), file)?;
    }
    let state = read_checked(dir, manifest.as_ref(), STATE_FILE)?;
    parse_state(dir, &required(dir, STATE_FILE, state)?)
}

/// The state of the checkpoint in `dir` alone (what it took in, its updates), checked against
/// its manifest; the nets and the replay are neither read nor checked.
pub fn read_state(dir: &Path) -> Result<CheckpointState, CheckpointError> {
    let manifest = manifest_of(dir)?;
    let state = read_checked(dir, manifest.as_ref(), STATE_FILE)?;
    parse_state(dir, &required(dir, STATE_FILE, state)?)
}

/// Reads the checkpoint in `dir`, checking every part (`learner_state.bin` is also checked when
/// it is restored, against the learner it goes into).
pub fn read(dir: &Path) -> Result<Checkpoint, CheckpointError> {
    let manifest = manifest_of(dir)?;
    let m = manifest.as_ref();
    let state = parse_state(
        dir,
        &required(dir, STATE_FILE, read_checked(dir, m, STATE_FILE)?)?,
    )?;
    let weights = WeightsSnapshot::decode(&required(
        dir,
        WEIGHTS_FILE,
        read_checked(dir, m, WEIGHTS_FILE)?,
    )?)
    .map_err(|e| corrupt(dir, format!("{WEIGHTS_FILE}: {e}")))?;
    let replay = ReplayBuffer::from_bytes(&required(
        dir,
        REPLAY_FILE,
        read_checked(dir, m, REPLAY_FILE)?,
    )?)
    .map_err(|e| corrupt(dir, format!("{REPLAY_FILE}: {e}")))?;
    let unfiltered_replay = read_checked(dir, m, UNFILTERED_REPLAY_FILE)?
        .map(|bytes| ReplayBuffer::from_bytes(&bytes))
        .transpose()
        .map_err(|e| corrupt(dir, format!("{UNFILTERED_REPLAY_FILE}: {e}")))?;
    let learner_state = read_checked(dir, m, LEARNER_STATE_FILE)?;
    Ok(Checkpoint {
        dir: dir.to_owned(),
        state,
        weights,
        replay,
        unfiltered_replay,
        learner_state,
    })
}

/// Reads only the nets of the checkpoint in `dir` (evaluation needs nothing else).
pub fn read_weights(dir: &Path) -> Result<WeightsSnapshot, CheckpointError> {
    let manifest = manifest_of(dir)?;
    let bytes = required(
        dir,
        WEIGHTS_FILE,
        read_checked(dir, manifest.as_ref(), WEIGHTS_FILE)?,
    )?;
    WeightsSnapshot::decode(&bytes).map_err(|e| corrupt(dir, format!("{WEIGHTS_FILE}: {e}")))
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

    fn fixture() -> (WeightsSnapshot, ReplayBuffer) {
        let spec = MlpSpec {
            input_dim: 3,
            hidden: vec![4],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let weights = WeightsSnapshot::of_nets(
            3,
            vec![("q/a".into(), Mlp::new(spec, &mut Rng::new(1)).unwrap())],
        );
        let mut replay = ReplayBuffer::new(1, 2, 2, 10).unwrap();
        replay
            .push(&[0.5], &[0.1, 0.2], &[-1.0, 0.0], &[false, true], &[0.6])
            .unwrap();
        (weights, replay)
    }

    /// Writes checkpoint `tag` of phase `phase` with the fixture's nets and replay.
    fn put(root: &Path, tag: &str, phase: &str) -> PathBuf {
        let (weights, replay) = fixture();
        write(root, tag, &state(phase), &weights, &replay, b"s").unwrap()
    }

    fn root(tag: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!("psqd-ckpt-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        root
    }

    fn names(root: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(root)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    fn flip_byte(path: &Path) {
        let mut bytes = std::fs::read(path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0xFF;
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn the_unfiltered_replay_round_trips_and_is_checked_like_the_rest() {
        let root = root("unfiltered");
        let (weights, replay) = fixture();
        let mut unfiltered = replay.clone();
        unfiltered
            .push(&[1.5], &[0.9, -0.9], &[-10.0, 0.0], &[false, false], &[1.6])
            .unwrap();
        let dir = write_with(
            &root,
            "adapt[2]",
            &state("adapt[2]"),
            &weights,
            &replay,
            Some(&unfiltered),
            b"s",
        )
        .unwrap();
        let back = read(&dir).unwrap();
        assert_eq!(back.replay.len(), 1);
        let u = back.unfiltered_replay.expect("written");
        assert_eq!(u.to_bytes(), unfiltered.to_bytes());
        // Without one, none comes back.
        assert!(
            read(&put(&root, "pretrain", "pretrain"))
                .unwrap()
                .unfiltered_replay
                .is_none()
        );
        // A flipped byte in it fails verification; a deleted one is missing, not absent.
        flip_byte(&dir.join(UNFILTERED_REPLAY_FILE));
        assert!(verify(&dir).is_err());
        assert!(read(&dir).is_err());
        std::fs::remove_file(dir.join(UNFILTERED_REPLAY_FILE)).unwrap();
        let err = read(&dir).unwrap_err().to_string();
        assert!(err.contains("missing"), "{err}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn round_trip_latest_and_corruption() {
        let root = root("rt");
        let (weights, replay) = fixture();
        let learner_state = b"opaque learner state".to_vec();
        assert_eq!(latest(&root), None);
        let w = |name: &str| {
            write(&root, name, &state(name), &weights, &replay, &learner_state).unwrap()
        };
        let dir = w("pretrain");
        let newer = w("adapt[2]");
        assert_eq!(latest(&root), Some(newer.clone()));
        assert_eq!(find(&root, "pretrain").unwrap(), Some(dir.clone()));
        let back = read(&dir).unwrap();
        assert_eq!(back.state, state("pretrain"));
        assert_eq!(back.weights, weights);
        assert_eq!(back.replay.len(), 1);
        assert_eq!(back.learner_state.as_deref(), Some(&learner_state[..]));
        assert_eq!(verify(&newer).unwrap(), state("adapt[2]"));
        // A flipped byte anywhere is caught by the manifest, in the nets and in the replay.
        flip_byte(&dir.join("weights.psqw"));
        let e = read_weights(&dir).unwrap_err().to_string();
        assert!(e.contains("weights.psqw: checksum"), "{e}");
        flip_byte(&newer.join("replay.bin"));
        assert!(matches!(
            verify(&newer),
            Err(CheckpointError::Corrupt { .. })
        ));
        assert!(matches!(read(&newer), Err(CheckpointError::Corrupt { .. })));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn every_checkpoint_is_a_new_directory_and_superseded_ones_go_after_the_switch() {
        let root = root("prune");
        let (weights, replay) = fixture();
        let w = |tag: &str| write(&root, tag, &state(tag), &weights, &replay, b"s").unwrap();
        let pretrain = w("pretrain");
        let p1 = w("periodic");
        let p2 = w("periodic");
        assert_ne!(p1, p2, "a periodic checkpoint never replaces one in place");
        assert!(p1.is_dir(), "the previous one stays as a fallback");
        let p3 = w("periodic");
        assert!(!p1.exists() && p2.is_dir() && p3.is_dir());
        // The same phase's end written again (a resume that repeated it): the older goes, and
        // one mid-phase checkpoint stays as the fallback.
        let pretrain2 = w("pretrain");
        assert!(!pretrain.exists() && pretrain2.is_dir());
        assert_eq!(
            names(&root),
            ["000004-periodic", "000005-pretrain", "LATEST"]
        );
        assert_eq!(latest(&root), Some(pretrain2));
        assert!(matches!(
            write(&root, "../x", &state("x"), &weights, &replay, b""),
            Err(CheckpointError::BadTag(_))
        ));
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// The states a crash can leave between the steps of `write`, made by hand: every one
    /// leaves the last complete checkpoint usable, and `recover` removes the debris.
    #[test]
    fn a_crash_between_any_two_steps_leaves_the_previous_checkpoint() {
        let root = root("crash");
        let good = put(&root, "pretrain", "pretrain");
        // Step 1 cut short: a temporary directory with half a file, no manifest.
        let tmp = root.join(".000002-periodic.tmp-999999");
        std::fs::create_dir(&tmp).unwrap();
        std::fs::write(tmp.join("weights.psqw"), b"half").unwrap();
        // Step 4 cut short: a temporary LATEST naming nothing real.
        std::fs::write(root.join("LATEST.999999.tmp"), b"000002-periodic").unwrap();
        // Step 3 done but the manifest was never written (a directory renamed by hand, or a
        // copy of a torn write): not a checkpoint.
        let torn = root.join("000003-periodic");
        std::fs::create_dir(&torn).unwrap();
        std::fs::copy(good.join("weights.psqw"), torn.join("weights.psqw")).unwrap();
        let sel = newest_valid(&root, |e| verify(&e.dir)).unwrap();
        assert_eq!(sel.chosen.as_ref().map(|c| &c.0), Some(&good));
        assert_eq!(sel.skipped.len(), 1);
        assert!(
            sel.skipped[0].1.to_string().contains("never completed"),
            "{}",
            sel.skipped[0].1
        );
        let rec = recover(&root).unwrap();
        assert_eq!(
            rec.removed,
            [
                root.join(".000002-periodic.tmp-999999"),
                root.join("LATEST.999999.tmp")
            ]
        );
        quarantine(&torn).unwrap();
        assert_eq!(
            names(&root),
            ["000001-pretrain", "000003-periodic.corrupt", "LATEST"]
        );
        // Renamed into place but LATEST not yet switched: complete, so it is the newest.
        let next = put(&root, "periodic", "pretrain");
        std::fs::write(root.join("LATEST"), "000001-pretrain").unwrap();
        let sel = newest_valid(&root, |e| verify(&e.dir)).unwrap();
        assert_eq!(sel.chosen.map(|c| c.0), Some(next.clone()));
        point_latest_at(&root, &next).unwrap();
        assert_eq!(latest(&root), Some(next));
        // LATEST naming a directory that is gone still finds the newest valid one.
        std::fs::write(root.join("LATEST"), "000009-periodic").unwrap();
        assert_eq!(latest(&root), None);
        assert!(
            newest_valid(&root, |e| verify(&e.dir))
                .unwrap()
                .chosen
                .is_some()
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_corrupt_newest_checkpoint_is_skipped_with_its_reason() {
        let root = root("fallback");
        let (weights, _) = fixture();
        let older = put(&root, "periodic", "pretrain");
        let newest = put(&root, "interrupted", "pretrain");
        flip_byte(&newest.join("learner_state.bin"));
        let sel = newest_valid(&root, |e| read(&e.dir)).unwrap();
        let (chosen, ck) = sel.chosen.unwrap();
        assert_eq!((chosen, ck.weights), (older, weights));
        assert_eq!(sel.skipped.len(), 1);
        assert_eq!(sel.skipped[0].0, newest);
        assert!(
            sel.skipped[0]
                .1
                .to_string()
                .contains("learner_state.bin: checksum")
        );
        // Nothing valid at all: none chosen, every one named.
        flip_byte(&root.join("000001-periodic/state.json"));
        let sel = newest_valid(&root, |e| verify(&e.dir)).unwrap();
        assert!(sel.chosen.is_none());
        assert_eq!(sel.skipped.len(), 2);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn checkpoints_of_the_layout_before_sequence_numbers_still_read() {
        let root = root("legacy");
        let (weights, _) = fixture();
        let dir = put(&root, "pretrain", "pretrain");
        let legacy = root.join("pretrain");
        std::fs::rename(&dir, &legacy).unwrap();
        std::fs::remove_file(legacy.join(MANIFEST_FILE)).unwrap();
        std::fs::remove_file(legacy.join(LEARNER_STATE_FILE)).unwrap();
        std::fs::write(root.join("LATEST"), "pretrain").unwrap();
        assert_eq!(latest(&root), Some(legacy.clone()));
        let back = read(&legacy).unwrap();
        assert_eq!(back.learner_state, None);
        assert_eq!(back.weights, weights);
        assert_eq!(find(&root, "pretrain").unwrap(), Some(legacy));
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A real learner's state goes through a checkpoint on disk and restores exactly.
    #[test]
    fn learner_state_round_trips_through_a_checkpoint() {
        use crate::trainer::Learner;
        use psqd_run::config::learner::LearnerConfig;
        let root = root("state");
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
