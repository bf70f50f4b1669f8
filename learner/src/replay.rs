//! The replay buffer shared by every subtask: whole reward vectors and per-subtask terminal
//! flags, fixed capacity (a ring: O(1) insert, the oldest transition is overwritten), uniform
//! sampling without replacement inside a batch, and a checked snapshot to disk and back.
//!
//! Truncation at the horizon is not stored: it is not a terminal (`docs/algorithm.md`, "The TD target"), so a truncated
//! transition bootstraps like any other.

use psqd_core::Rng;
use psqd_core::weights::fnv1a64;
use std::io::{Read, Write};
use std::path::Path;

const MAGIC: &[u8; 8] = b"PSQDRPL1";
const FORMAT_VERSION: u32 = 1;

/// Errors at the replay boundary, with the offending value.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{field} has {got} values, expected {expected}")]
    Dim {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field} contains a non-finite value ({value})")]
    NotFinite { field: &'static str, value: f32 },
    #[error("cannot sample a batch of {batch} from {len} transitions")]
    TooFew { batch: usize, len: usize },
    #[error("replay capacity must be positive")]
    ZeroCapacity,
    #[error("replay snapshot: {0}")]
    Corrupt(String),
    #[error("replay snapshot i/o: {0}")]
    Io(#[from] std::io::Error),
}

/// One sampled mini-batch, row-major, reused between updates.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    /// `size × n_subtasks`.
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// `size × n_subtasks`, 1.0 where that subtask's terminal fired.
    pub terminals: Vec<f32>,
    /// Per subtask, the largest reward in the buffer the batch came from (empty: unknown).
    pub max_rewards: Vec<f32>,
}

/// Fixed-capacity ring of transitions.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayBuffer {
    obs_dim: usize,
    action_dim: usize,
    n_subtasks: usize,
    capacity: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    terminals: Vec<u8>,
    /// Per subtask, the largest reward pushed since the buffer was made or loaded.
    max_rewards: Vec<f32>,
}

/// Per subtask, the largest of `rewards` (`n` per row); `−∞` where there are none.
fn column_max(rewards: &[f32], n: usize) -> Vec<f32> {
    let mut out = vec![f32::NEG_INFINITY; n];
    for row in rewards.chunks_exact(n.max(1)) {
        for (m, &r) in out.iter_mut().zip(row) {
            *m = m.max(r);
        }
    }
    out
}

fn check_finite(field: &'static str, xs: &[f32]) -> Result<(), ReplayError> {
    match xs.iter().find(|x| !x.is_finite()) {
        Some(&value) => Err(ReplayError::NotFinite { field, value }),
        None => Ok(()),
    }
}

impl ReplayBuffer {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        n_subtasks: usize,
        capacity: usize,
    ) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        Ok(Self {
            obs_dim,
            action_dim,
            n_subtasks,
            capacity,
            len: 0,
            head: 0,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            terminals: Vec::new(),
            max_rewards: vec![f32::NEG_INFINITY; n_subtasks],
        })
    }

    /// The largest reward of `subtask` pushed so far (`−∞` before the first push). Bounds what
    /// any return of that subtask can be, and so its values (`learner.bound_values`).
    pub fn max_reward(&self, subtask: usize) -> f32 {
        self.max_rewards
            .get(subtask)
            .copied()
            .unwrap_or(f32::NEG_INFINITY)
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.obs_dim, self.action_dim, self.n_subtasks)
    }

    /// Appends one transition (checked for shape and finiteness); overwrites the oldest when full.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        rewards: &[f32],
        terminals: &[bool],
        next_obs: &[f32],
    ) -> Result<(), ReplayError> {
        let dims = [
            ("obs", self.obs_dim, obs.len()),
            ("action", self.action_dim, action.len()),
            ("rewards", self.n_subtasks, rewards.len()),
            ("terminals", self.n_subtasks, terminals.len()),
            ("next_obs", self.obs_dim, next_obs.len()),
        ];
        if let Some(&(field, expected, got)) = dims.iter().find(|(_, e, g)| e != g) {
            return Err(ReplayError::Dim {
                field,
                expected,
                got,
            });
        }
        check_finite("obs", obs)?;
        check_finite("action", action)?;
        check_finite("rewards", rewards)?;
        check_finite("next_obs", next_obs)?;
        for (m, &r) in self.max_rewards.iter_mut().zip(rewards) {
            *m = m.max(r);
        }
        let i = self.head;
        if self.len < self.capacity {
            // Growing phase: the ring's storage is appended to until it reaches capacity.
            self.obs.extend_from_slice(obs);
            self.actions.extend_from_slice(action);
            self.rewards.extend_from_slice(rewards);
            self.next_obs.extend_from_slice(next_obs);
            self.terminals.extend(terminals.iter().map(|&t| t as u8));
            self.len += 1;
        } else {
            let (o, a, n) = (self.obs_dim, self.action_dim, self.n_subtasks);
            self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
            self.actions[i * a..(i + 1) * a].copy_from_slice(action);
            self.rewards[i * n..(i + 1) * n].copy_from_slice(rewards);
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
            for (d, &t) in self.terminals[i * n..(i + 1) * n].iter_mut().zip(terminals) {
                *d = t as u8;
            }
        }
        self.head = (i + 1) % self.capacity;
        Ok(())
    }

    /// `batch` distinct indices drawn uniformly (Floyd's algorithm), into `out`.
    pub fn sample_indices(
        &self,
        batch: usize,
        rng: &mut Rng,
        out: &mut Vec<usize>,
    ) -> Result<(), ReplayError> {
        if batch > self.len || batch == 0 {
            return Err(ReplayError::TooFew {
                batch,
                len: self.len,
            });
        }
        out.clear();
        for j in self.len - batch..self.len {
            let t = rng.below(j + 1);
            out.push(if out.contains(&t) { j } else { t });
        }
        Ok(())
    }

    /// Copies the transitions at `idx` into `out`.
    pub fn gather(&self, idx: &[usize], out: &mut Batch) {
        let (o, a, n) = (self.obs_dim, self.action_dim, self.n_subtasks);
        out.size = idx.len();
        for v in [&mut out.obs, &mut out.next_obs] {
            v.clear();
        }
        out.actions.clear();
        out.rewards.clear();
        out.terminals.clear();
        for &i in idx {
            out.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            out.actions
                .extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            out.rewards
                .extend_from_slice(&self.rewards[i * n..(i + 1) * n]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            out.terminals
                .extend(self.terminals[i * n..(i + 1) * n].iter().map(|&t| t as f32));
        }
        out.max_rewards.clear();
        out.max_rewards.extend_from_slice(&self.max_rewards);
    }

    /// Samples a batch without replacement.
    pub fn sample(
        &self,
        batch: usize,
        rng: &mut Rng,
        idx: &mut Vec<usize>,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        self.sample_indices(batch, rng, idx)?;
        self.gather(idx, out);
        Ok(())
    }

    /// `(obs, action)` of transition `i` (storage order).
    pub fn obs_action(&self, i: usize) -> (&[f32], &[f32]) {
        let (o, a) = (self.obs_dim, self.action_dim);
        (
            &self.obs[i * o..(i + 1) * o],
            &self.actions[i * a..(i + 1) * a],
        )
    }

    /// A new buffer (same capacity) holding only the transitions at `keep`, in that order.
    pub fn retain(&self, keep: &[usize]) -> Self {
        let mut b = self.clone_empty();
        let (o, a, n) = (self.obs_dim, self.action_dim, self.n_subtasks);
        for &i in keep.iter().take(self.capacity) {
            b.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            b.actions
                .extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            b.rewards
                .extend_from_slice(&self.rewards[i * n..(i + 1) * n]);
            b.next_obs
                .extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            b.terminals
                .extend_from_slice(&self.terminals[i * n..(i + 1) * n]);
            b.len += 1;
        }
        b.head = b.len % b.capacity;
        b.max_rewards = column_max(&b.rewards, n);
        b
    }

    fn clone_empty(&self) -> Self {
        Self {
            len: 0,
            head: 0,
            obs: vec![],
            actions: vec![],
            rewards: vec![],
            next_obs: vec![],
            terminals: vec![],
            max_rewards: vec![f32::NEG_INFINITY; self.n_subtasks],
            ..*self
        }
    }

    /// Serialises the buffer (magic, format, dims, ring position, data, FNV-1a checksum).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(
            64 + 4 * (self.obs.len() * 2 + self.actions.len() + self.rewards.len())
                + self.terminals.len(),
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        for v in [
            self.obs_dim,
            self.action_dim,
            self.n_subtasks,
            self.capacity,
            self.len,
            self.head,
        ] {
            out.extend_from_slice(&(v as u64).to_le_bytes());
        }
        for v in [&self.obs, &self.actions, &self.rewards, &self.next_obs] {
            for x in v.iter() {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out.extend_from_slice(&self.terminals);
        let sum = fnv1a64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Parses and checks [`to_bytes`](Self::to_bytes) output.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ReplayError> {
        let bad = |m: String| ReplayError::Corrupt(m);
        if bytes.len() < 8 + 4 + 48 + 8 {
            return Err(bad(format!("{} bytes is too short", bytes.len())));
        }
        if &bytes[..8] != MAGIC {
            return Err(bad(format!("bad magic {:?}", &bytes[..8])));
        }
        let format = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if format != FORMAT_VERSION {
            return Err(bad(format!(
                "unsupported format {format} (this build reads {FORMAT_VERSION})"
            )));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 8);
        let stored = u64::from_le_bytes(tail.try_into().map_err(|_| bad("short checksum".into()))?);
        let computed = fnv1a64(body);
        if stored != computed {
            return Err(bad(format!(
                "checksum mismatch: stored {stored:#018x}, computed {computed:#018x}"
            )));
        }
        let mut at = 12;
        let mut u = || {
            let v = u64::from_le_bytes(body[at..at + 8].try_into().unwrap_or_default());
            at += 8;
            v as usize
        };
        let (o, a, n, capacity, len, head) = (u(), u(), u(), u(), u(), u());
        if capacity == 0 || len > capacity || head >= capacity || (len < capacity && head != len) {
            return Err(bad(format!(
                "inconsistent ring: capacity {capacity}, len {len}, head {head}"
            )));
        }
        let floats = len
            .checked_mul(2 * o + a + n)
            .ok_or_else(|| bad("sizes overflow".into()))?;
        let need = floats
            .checked_mul(4)
            .and_then(|f| f.checked_add(len * n + 60))
            .ok_or_else(|| bad("sizes overflow".into()))?;
        if body.len() != need {
            return Err(bad(format!(
                "body is {} bytes, header implies {need}",
                body.len()
            )));
        }
        let mut at = 60;
        let mut floats_of = |count: usize| -> Vec<f32> {
            let v = body[at..at + 4 * count]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            at += 4 * count;
            v
        };
        let obs = floats_of(len * o);
        let actions = floats_of(len * a);
        let rewards = floats_of(len * n);
        let next_obs = floats_of(len * o);
        let terminals = body[need - len * n..].to_vec();
        if let Some(t) = terminals.iter().find(|&&t| t > 1) {
            return Err(bad(format!("terminal flag {t} is not 0 or 1")));
        }
        for (field, v) in [
            ("obs", &obs),
            ("actions", &actions),
            ("rewards", &rewards),
            ("next_obs", &next_obs),
        ] {
            check_finite(field, v)?;
        }
        Ok(Self {
            obs_dim: o,
            action_dim: a,
            n_subtasks: n,
            capacity,
            len,
            head,
            obs,
            actions,
            max_rewards: column_max(&rewards, n),
            rewards,
            next_obs,
            terminals,
        })
    }

    /// Writes a snapshot to `path` (through a temporary file, renamed into place).
    pub fn save(&self, path: &Path) -> Result<(), ReplayError> {
        let tmp = path.with_extension("tmp");
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&self.to_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Reads a snapshot written by [`save`](Self::save).
    pub fn load(path: &Path) -> Result<Self, ReplayError> {
        let mut bytes = Vec::new();
        std::fs::File::open(path)?.read_to_end(&mut bytes)?;
        Self::from_bytes(&bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::{any, prop_assert, prop_assert_eq, proptest};

    fn filled(cap: usize, n: usize) -> ReplayBuffer {
        let mut b = ReplayBuffer::new(2, 2, 3, cap).unwrap();
        for i in 0..n {
            let x = i as f32;
            b.push(
                &[x, -x],
                &[0.5, x],
                &[x, 0.0, -1.0],
                &[i % 3 == 0, false, true],
                &[x + 1.0, 0.0],
            )
            .unwrap();
        }
        b
    }

    /// The largest reward per subtask follows the pushes, reaches every batch, and is the same
    /// after a snapshot round trip and after `retain`.
    #[test]
    fn max_reward_per_subtask_follows_pushes_and_snapshots() {
        let empty = ReplayBuffer::new(2, 2, 3, 8).unwrap();
        assert_eq!(empty.max_reward(0), f32::NEG_INFINITY);
        let b = filled(8, 5); // rewards (i, 0, −1) for i = 0..5
        assert_eq!(
            [b.max_reward(0), b.max_reward(1), b.max_reward(2)],
            [4.0, 0.0, -1.0]
        );
        assert_eq!(b.max_reward(3), f32::NEG_INFINITY);
        let back = ReplayBuffer::from_bytes(&b.to_bytes()).unwrap();
        assert_eq!(back, b);
        let kept = b.retain(&[0, 2]);
        assert_eq!(kept.max_reward(0), 2.0);
        let mut batch = Batch::default();
        b.gather(&[0], &mut batch);
        assert_eq!(batch.max_rewards, vec![4.0, 0.0, -1.0]);
    }

    #[test]
    fn ring_overwrites_oldest_and_rejects_bad_input() {
        let mut b = filled(5, 7);
        assert_eq!(b.len(), 5);
        // Slots 0 and 1 now hold transitions 5 and 6.
        assert_eq!(b.obs_action(0).0, &[5.0, -5.0]);
        assert_eq!(b.obs_action(1).0, &[6.0, -6.0]);
        assert_eq!(b.obs_action(2).0, &[2.0, -2.0]);
        let err = b
            .push(&[0.0], &[0.0, 0.0], &[0.0; 3], &[false; 3], &[0.0; 2])
            .unwrap_err();
        assert!(
            err.to_string().contains("obs has 1 values, expected 2"),
            "{err}"
        );
        let err = b
            .push(
                &[0.0; 2],
                &[f32::NAN, 0.0],
                &[0.0; 3],
                &[false; 3],
                &[0.0; 2],
            )
            .unwrap_err();
        assert!(matches!(
            err,
            ReplayError::NotFinite {
                field: "action",
                ..
            }
        ));
        assert_eq!(b.len(), 5);
        let mut idx = Vec::new();
        assert!(b.sample_indices(6, &mut Rng::new(0), &mut idx).is_err());
    }

    #[test]
    fn sampling_is_uniform() {
        let b = filled(10, 10);
        let mut rng = Rng::new(1);
        let mut counts = [0usize; 10];
        let mut idx = Vec::new();
        for _ in 0..20_000 {
            b.sample_indices(3, &mut rng, &mut idx).unwrap();
            for &i in &idx {
                counts[i] += 1;
            }
        }
        for c in counts {
            assert!((5_400..6_600).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn snapshot_roundtrip_and_corruption() {
        let b = filled(8, 11);
        let bytes = b.to_bytes();
        assert_eq!(ReplayBuffer::from_bytes(&bytes).unwrap(), b);
        let dir = std::env::temp_dir().join(format!("psqd-replay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("replay.bin");
        b.save(&path).unwrap();
        assert_eq!(ReplayBuffer::load(&path).unwrap(), b);
        std::fs::remove_dir_all(&dir).unwrap();
        let mut bad = bytes.clone();
        bad[70] ^= 1;
        assert!(
            ReplayBuffer::from_bytes(&bad)
                .unwrap_err()
                .to_string()
                .contains("checksum")
        );
        assert!(ReplayBuffer::from_bytes(&bytes[..bytes.len() - 3]).is_err());
        let partial = filled(8, 3);
        assert_eq!(
            ReplayBuffer::from_bytes(&partial.to_bytes()).unwrap(),
            partial
        );
    }

    proptest! {
        #[test]
        fn batches_have_distinct_in_range_indices(len in 1usize..200, batch in 1usize..64, seed in any::<u64>()) {
            let b = filled(256, len);
            let mut idx = Vec::new();
            let res = b.sample_indices(batch, &mut Rng::new(seed), &mut idx);
            if batch > len {
                prop_assert!(res.is_err());
            } else {
                prop_assert!(res.is_ok());
                prop_assert_eq!(idx.len(), batch);
                let mut s = idx.clone();
                s.sort_unstable();
                s.dedup();
                prop_assert_eq!(s.len(), batch);
                prop_assert!(idx.iter().all(|&i| i < len));
            }
        }
    }
}
