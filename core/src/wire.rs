//! The transition record actors send to the learner, in two encodings:
//!
//! - [`Transition`]: a fixed-size `#[repr(C)]` record that lives directly in iceoryx2 shared
//!   memory (zero copy). Its arrays have room for [`MAX_OBS_DIM`] / [`MAX_ACTION_DIM`] /
//!   [`MAX_SUBTASKS`]; the run's actual dimensions ([`WireDims`]) are stored in every record and
//!   fixed per run, and every slot past them is zero, so a record's bytes are fully determined
//!   by its contents (no uninitialised or stale bytes, no implicit padding).
//! - the *packed* encoding ([`encode_packed`] / [`decode_packed`]): the used fields only,
//!   little-endian, for gRPC across hosts (layout described in `proto/psqd/v1/transport.proto`).
//!
//! [`Transition::validate`] is the single check both transports run before anything is ingested;
//! [`Transition::validate_within`] adds the run's [`ValueLimits`] (bounds beyond finiteness).

use std::mem::MaybeUninit;

use crate::EnvSpec;

/// Largest observation the shared-memory record holds (planar arm: 6).
pub const MAX_OBS_DIM: usize = 8;
/// Largest action the shared-memory record holds (planar arm: 3).
pub const MAX_ACTION_DIM: usize = 4;
/// Most subtasks (reward and terminal vector length) a record holds (point-nav: 3).
pub const MAX_SUBTASKS: usize = 4;
/// Version of the packed encoding (`TransitionLayout.layout_version`).
pub const PACKED_LAYOUT_VERSION: u32 = 1;
/// Bit of the packed `flags` byte that carries `truncated`; bits `0..n_subtasks` are terminals.
const TRUNCATED_BIT: u8 = 1 << 7;

/// Why a record or a packed batch was rejected; carries the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{what} {value} exceeds the wire maximum {max}")]
    DimTooLarge {
        what: &'static str,
        value: usize,
        max: usize,
    },
    #[error("{what} is {found}, the run expects {expected}")]
    DimMismatch {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("non-finite {field}[{index}] = {value}")]
    NonFinite {
        field: &'static str,
        index: usize,
        value: f32,
    },
    #[error("{field} flag is {value}, expected 0 or 1")]
    BadFlag { field: &'static str, value: u8 },
    #[error("unused slot {field}[{index}] is not zero")]
    UnusedNotZero { field: &'static str, index: usize },
    #[error("slice of {found} values given for {field}, the run expects {expected}")]
    SliceLen {
        field: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("unknown packed layout version {0}")]
    UnknownLayout(u32),
    #[error("record_bytes is {found}, the dimensions give {expected}")]
    RecordBytes { expected: usize, found: usize },
    #[error("batch holds {found} bytes, {count} records need {expected}")]
    Truncated {
        count: usize,
        expected: usize,
        found: usize,
    },
    #[error("packed flags byte {0:#04x} sets bits beyond the subtasks")]
    BadPackedFlags(u8),
    #[error("{field}[{index}] = {value:e} is beyond the run's bound ±{limit:e} ({key})")]
    OutOfBounds {
        field: &'static str,
        index: usize,
        value: f32,
        limit: f32,
        /// The config key that sets the bound.
        key: &'static str,
    },
    #[error("invalid value bound {key} = {value} (must be positive and finite)")]
    BadLimit { key: &'static str, value: f32 },
}

/// Bounds on a record's values beyond finiteness, checked before anything is ingested: a
/// finite but absurd value (a reward of 3e38) overflows the loss as surely as a NaN. Actions
/// must lie in the action box `[−max_abs_action, max_abs_action]^d`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValueLimits {
    /// Largest |value| of an observation component (`obs` and `next_obs`).
    pub max_abs_obs: f32,
    /// Half-width of the action box.
    pub max_abs_action: f32,
    /// Largest |reward| of any subtask.
    pub max_abs_reward: f32,
}

impl ValueLimits {
    /// Finiteness alone.
    pub const FINITE: Self = Self {
        max_abs_obs: f32::MAX,
        max_abs_action: f32::MAX,
        max_abs_reward: f32::MAX,
    };

    /// Errors unless every bound is positive and finite.
    pub fn validate(&self) -> Result<(), WireError> {
        for (key, value) in self.keyed() {
            if !(value.is_finite() && value > 0.0) {
                return Err(WireError::BadLimit { key, value });
            }
        }
        Ok(())
    }

    fn keyed(&self) -> [(&'static str, f32); 3] {
        [
            ("limits.max_abs_obs", self.max_abs_obs),
            ("limits.max_abs_action", self.max_abs_action),
            ("limits.max_abs_reward", self.max_abs_reward),
        ]
    }
}

impl Default for ValueLimits {
    fn default() -> Self {
        Self::FINITE
    }
}

/// The per-run dimensions of every transition; checked on connect and on every record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WireDims {
    obs_dim: u8,
    action_dim: u8,
    n_subtasks: u8,
}

impl WireDims {
    /// Dimensions that fit the fixed-size record, or which one does not.
    pub fn new(obs_dim: usize, action_dim: usize, n_subtasks: usize) -> Result<Self, WireError> {
        let check = |what, value: usize, max: usize| {
            if value == 0 || value > max {
                Err(WireError::DimTooLarge { what, value, max })
            } else {
                Ok(value as u8)
            }
        };
        Ok(Self {
            obs_dim: check("obs_dim", obs_dim, MAX_OBS_DIM)?,
            action_dim: check("action_dim", action_dim, MAX_ACTION_DIM)?,
            n_subtasks: check("n_subtasks", n_subtasks, MAX_SUBTASKS)?,
        })
    }

    /// The dimensions of an environment's transitions.
    pub fn from_spec(spec: &EnvSpec) -> Result<Self, WireError> {
        Self::new(spec.obs_dim, spec.action_dim, spec.n_subtasks())
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim as usize
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim as usize
    }

    pub fn n_subtasks(&self) -> usize {
        self.n_subtasks as usize
    }

    /// Bytes of one record in the packed encoding.
    pub fn packed_record_bytes(&self) -> usize {
        4 * (2 * self.obs_dim() + self.action_dim() + self.n_subtasks()) + PACKED_TAIL_BYTES
    }

    /// Errors unless `other` equals these dimensions (naming the first field that differs).
    pub fn expect_equal(&self, other: &WireDims) -> Result<(), WireError> {
        let pairs = [
            ("obs_dim", self.obs_dim(), other.obs_dim()),
            ("action_dim", self.action_dim(), other.action_dim()),
            ("n_subtasks", self.n_subtasks(), other.n_subtasks()),
        ];
        for (what, expected, found) in pairs {
            if expected != found {
                return Err(WireError::DimMismatch {
                    what,
                    expected,
                    found,
                });
            }
        }
        Ok(())
    }
}

/// episode_id + weights_version + actor_id + step + flags.
const PACKED_TAIL_BYTES: usize = 8 + 8 + 4 + 4 + 1;

/// One environment step as it travels through shared memory: 128 bytes, two cache lines,
/// every byte a field (see the layout assertions below).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub obs: [f32; MAX_OBS_DIM],
    pub next_obs: [f32; MAX_OBS_DIM],
    pub action: [f32; MAX_ACTION_DIM],
    /// The whole reward vector, index = subtask in priority order.
    pub rewards: [f32; MAX_SUBTASKS],
    pub episode_id: u64,
    /// Version of the weights snapshot the actor acted with.
    pub weights_version: u64,
    pub actor_id: u32,
    /// Step index within the episode.
    pub step: u32,
    /// Per-subtask terminal flags (0 or 1). Truncation is *not* a terminal.
    pub terminals: [u8; MAX_SUBTASKS],
    /// 1 when the episode was cut at the horizon (bootstrap through it), else 0.
    pub truncated: u8,
    pub obs_dim: u8,
    pub action_dim: u8,
    pub n_subtasks: u8,
}

// The record is shared between processes byte for byte: pin its size and every offset, so a
// field added or reordered without thought fails to compile instead of corrupting a run.
const _: () = {
    use core::mem::{align_of, offset_of, size_of};
    assert!(size_of::<Transition>() == 128);
    assert!(align_of::<Transition>() == 8);
    assert!(offset_of!(Transition, next_obs) == 32);
    assert!(offset_of!(Transition, action) == 64);
    assert!(offset_of!(Transition, rewards) == 80);
    assert!(offset_of!(Transition, episode_id) == 96);
    assert!(offset_of!(Transition, weights_version) == 104);
    assert!(offset_of!(Transition, actor_id) == 112);
    assert!(offset_of!(Transition, step) == 116);
    assert!(offset_of!(Transition, terminals) == 120);
    assert!(offset_of!(Transition, truncated) == 124);
    assert!(offset_of!(Transition, obs_dim) == 125);
    assert!(offset_of!(Transition, action_dim) == 126);
    assert!(offset_of!(Transition, n_subtasks) == 127);
};

// SAFETY: `Transition` is `#[repr(C)]`, holds only plain numbers in fixed-size arrays (no
// pointers, no references, no heap data, no process-local handles), and has no implicit padding
// (asserted above), so it is valid to share between processes by copying its bytes.
unsafe impl iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend for Transition {
    // SAFETY: the name identifies this exact layout; bump it with any layout change, so
    // processes built from different versions refuse to connect instead of misreading data.
    unsafe fn type_name() -> &'static str {
        "psqd.Transition.v1"
    }
}

/// The fields of a transition as slices of the run's dimensions, for [`Transition::new`].
#[derive(Debug, Clone, Copy)]
pub struct TransitionParts<'a> {
    pub obs: &'a [f32],
    pub next_obs: &'a [f32],
    pub action: &'a [f32],
    pub rewards: &'a [f32],
    pub terminals: &'a [bool],
    pub truncated: bool,
    pub actor_id: u32,
    pub episode_id: u64,
    pub step: u32,
    pub weights_version: u64,
}

impl Transition {
    /// A record of the given dimensions with every value zero.
    pub fn zeroed(dims: WireDims) -> Self {
        Self {
            obs: [0.0; MAX_OBS_DIM],
            next_obs: [0.0; MAX_OBS_DIM],
            action: [0.0; MAX_ACTION_DIM],
            rewards: [0.0; MAX_SUBTASKS],
            episode_id: 0,
            weights_version: 0,
            actor_id: 0,
            step: 0,
            terminals: [0; MAX_SUBTASKS],
            truncated: 0,
            obs_dim: dims.obs_dim,
            action_dim: dims.action_dim,
            n_subtasks: dims.n_subtasks,
        }
    }

    /// Builds a record, checking every slice length against `dims` and every value is finite.
    pub fn new(dims: WireDims, parts: TransitionParts<'_>) -> Result<Self, WireError> {
        let mut t = Self::zeroed(dims);
        copy_exact("obs", &mut t.obs[..dims.obs_dim()], parts.obs)?;
        copy_exact(
            "next_obs",
            &mut t.next_obs[..dims.obs_dim()],
            parts.next_obs,
        )?;
        copy_exact("action", &mut t.action[..dims.action_dim()], parts.action)?;
        copy_exact(
            "rewards",
            &mut t.rewards[..dims.n_subtasks()],
            parts.rewards,
        )?;
        if parts.terminals.len() != dims.n_subtasks() {
            return Err(WireError::SliceLen {
                field: "terminals",
                expected: dims.n_subtasks(),
                found: parts.terminals.len(),
            });
        }
        for (slot, &done) in t.terminals.iter_mut().zip(parts.terminals) {
            *slot = u8::from(done);
        }
        t.truncated = u8::from(parts.truncated);
        t.actor_id = parts.actor_id;
        t.episode_id = parts.episode_id;
        t.step = parts.step;
        t.weights_version = parts.weights_version;
        t.validate(dims)?;
        Ok(t)
    }

    /// The dimensions this record claims (not yet checked against anything).
    pub fn dims(&self) -> Result<WireDims, WireError> {
        WireDims::new(
            self.obs_dim as usize,
            self.action_dim as usize,
            self.n_subtasks as usize,
        )
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs[..self.obs_dim as usize]
    }

    pub fn next_obs(&self) -> &[f32] {
        &self.next_obs[..self.obs_dim as usize]
    }

    pub fn action(&self) -> &[f32] {
        &self.action[..self.action_dim as usize]
    }

    pub fn rewards(&self) -> &[f32] {
        &self.rewards[..self.n_subtasks as usize]
    }

    /// Terminal flag of subtask `i` (priority index).
    pub fn terminal(&self, i: usize) -> bool {
        self.terminals[i] != 0
    }

    /// The one check every received record passes before it is ingested: the run's
    /// dimensions, finite values in used slots, zero in unused slots, flags 0 or 1.
    pub fn validate(&self, dims: WireDims) -> Result<(), WireError> {
        // The branch-free check runs at tens of millions of records per second; only a record
        // it refuses goes through the slow path that names the offending field.
        if self.is_valid(dims) {
            return Ok(());
        }
        self.explain_invalid(dims)
    }

    /// [`validate`](Transition::validate), and every value within `limits`.
    pub fn validate_within(&self, dims: WireDims, limits: ValueLimits) -> Result<(), WireError> {
        if RecordCheck::with_limits(dims, limits).accepts(self) {
            return Ok(());
        }
        self.explain_invalid(dims)?;
        self.explain_out_of_bounds(dims, limits)
    }

    /// Whether [`validate`](Transition::validate) accepts the record, without saying why not.
    #[inline]
    pub fn is_valid(&self, dims: WireDims) -> bool {
        RecordCheck::new(dims).accepts(self)
    }

    #[cold]
    #[inline(never)]
    fn explain_out_of_bounds(&self, dims: WireDims, limits: ValueLimits) -> Result<(), WireError> {
        let fields: [(&'static str, &[f32], f32, &'static str); 4] = [
            ("obs", self.obs(), limits.max_abs_obs, "limits.max_abs_obs"),
            (
                "next_obs",
                self.next_obs(),
                limits.max_abs_obs,
                "limits.max_abs_obs",
            ),
            (
                "action",
                self.action(),
                limits.max_abs_action,
                "limits.max_abs_action",
            ),
            (
                "rewards",
                self.rewards(),
                limits.max_abs_reward,
                "limits.max_abs_reward",
            ),
        ];
        debug_assert!(self.dims() == Ok(dims));
        for (field, values, limit, key) in fields {
            if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| v.abs() > limit)
            {
                return Err(WireError::OutOfBounds {
                    field,
                    index,
                    value,
                    limit,
                    key,
                });
            }
        }
        Ok(())
    }

    #[cold]
    #[inline(never)]
    fn explain_invalid(&self, dims: WireDims) -> Result<(), WireError> {
        dims.expect_equal(&self.dims()?)?;
        check_floats("obs", &self.obs, dims.obs_dim())?;
        check_floats("next_obs", &self.next_obs, dims.obs_dim())?;
        check_floats("action", &self.action, dims.action_dim())?;
        check_floats("rewards", &self.rewards, dims.n_subtasks())?;
        for (index, &flag) in self.terminals.iter().enumerate() {
            if index >= dims.n_subtasks() && flag != 0 {
                return Err(WireError::UnusedNotZero {
                    field: "terminals",
                    index,
                });
            }
            if flag > 1 {
                return Err(WireError::BadFlag {
                    field: "terminals",
                    value: flag,
                });
            }
        }
        if self.truncated > 1 {
            return Err(WireError::BadFlag {
                field: "truncated",
                value: self.truncated,
            });
        }
        Ok(())
    }
}

/// The float slots (`obs`, `next_obs`, `action`, `rewards`) are contiguous: bytes 0..96.
const FLOAT_SLOTS: usize = 2 * MAX_OBS_DIM + MAX_ACTION_DIM + MAX_SUBTASKS;
const _: () = assert!(core::mem::offset_of!(Transition, episode_id) == 4 * FLOAT_SLOTS);

/// A record seen as the 32 four-byte words it is made of (every byte is a field, no padding).
const WORDS: usize = core::mem::size_of::<Transition>() / 4;
/// Word of `actor_id`, of `terminals`, and of `truncated, obs_dim, action_dim, n_subtasks`.
const ACTOR_WORD: usize = core::mem::offset_of!(Transition, actor_id) / 4;
const TERMINALS_WORD: usize = core::mem::offset_of!(Transition, terminals) / 4;
const FLAGS_WORD: usize = core::mem::offset_of!(Transition, truncated) / 4;
// `scan` relies on this layout: floats in words 0..24, words 24..28 unchecked, 28..32 checked.
const _: () = assert!(WORDS == 32 && ACTOR_WORD == 28 && TERMINALS_WORD == 30 && FLAGS_WORD == 31);
const _: () = assert!(FLOAT_SLOTS == 24);

/// [`Transition::validate`]'s verdict with the run's masks computed once, for whole batches.
///
/// Every rule is a rule on the record's words: a float word's magnitude bits must not exceed
/// its slot's bound (for a positive finite bound `b`, `|x| ≤ b` is `bits(x) & 0x7fff_ffff ≤
/// bits(b)`, and NaN and the infinities lie above every finite bound), and `(word ^ expected) &
/// checked` must be zero for every word (unused slots zero, the dims bytes equal to the run's,
/// flags 0 or 1, the batch's actor id). The batch loops OR those into per-word accumulators and
/// decide once at the end: no branch per record, the same operation on every word, so the
/// compiler vectorises it (and fuses it with a copy).
#[derive(Debug, Clone, Copy)]
pub struct RecordCheck {
    expected: [u32; WORDS],
    checked: [u32; WORDS],
    /// Largest magnitude bits per float slot (0 for unused slots, which must be zero anyway).
    bound: [u32; FLOAT_SLOTS],
}

/// The magnitude bits of an f32 (all but the sign).
const MAGNITUDE: u32 = 0x7fff_ffff;

impl RecordCheck {
    /// Validity for these dimensions with finiteness as the only bound on values.
    pub fn new(dims: WireDims) -> Self {
        Self::with_limits(dims, ValueLimits::FINITE)
    }

    /// Validity for these dimensions with every value within `limits` (which must be positive;
    /// see [`ValueLimits::validate`]).
    pub fn with_limits(dims: WireDims, limits: ValueLimits) -> Self {
        let (o, a, n) = (dims.obs_dim(), dims.action_dim(), dims.n_subtasks());
        let mut checked = [0u32; WORDS];
        let mut bound = [0u32; FLOAT_SLOTS];
        // A bound that is not a positive finite number admits only the finite (NaN → finite).
        let bits = |b: f32| {
            if b.is_finite() && b > 0.0 {
                b.to_bits()
            } else {
                f32::MAX.to_bits()
            }
        };
        for (i, (word, bound)) in checked
            .iter_mut()
            .zip(&mut bound)
            .take(FLOAT_SLOTS)
            .enumerate()
        {
            let (used, limit) = match i {
                i if i < MAX_OBS_DIM => (i < o, limits.max_abs_obs),
                i if i < 2 * MAX_OBS_DIM => (i - MAX_OBS_DIM < o, limits.max_abs_obs),
                i if i < 2 * MAX_OBS_DIM + MAX_ACTION_DIM => {
                    (i - 2 * MAX_OBS_DIM < a, limits.max_abs_action)
                }
                i => (
                    i - 2 * MAX_OBS_DIM - MAX_ACTION_DIM < n,
                    limits.max_abs_reward,
                ),
            };
            // A used slot may hold any value within its bound; an unused one must be zero.
            *word = if used { 0 } else { u32::MAX };
            *bound = if used { bits(limit) } else { 0 };
        }
        // Terminal bytes: 0 or 1 in used ones, 0 in the rest. Native byte order throughout:
        // the words are read in native order too.
        checked[TERMINALS_WORD] = !u32::from_ne_bytes(std::array::from_fn(|i| u8::from(i < n)));
        // `truncated` 0 or 1, then the three dims bytes exactly.
        checked[FLAGS_WORD] = u32::from_ne_bytes([0xfe, 0xff, 0xff, 0xff]);
        let mut expected = [0u32; WORDS];
        expected[FLAGS_WORD] =
            u32::from_ne_bytes([0, dims.obs_dim, dims.action_dim, dims.n_subtasks]);
        Self {
            expected,
            checked,
            bound,
        }
    }

    /// The same check, also requiring `actor_id` in every record (one sender per batch).
    pub fn for_actor(mut self, actor_id: u32) -> Self {
        self.expected[ACTOR_WORD] = actor_id;
        self.checked[ACTOR_WORD] = u32::MAX;
        self
    }

    /// Whether `t` passes [`Transition::validate`] for these dimensions (and the actor id, if
    /// [`for_actor`](RecordCheck::for_actor) set one).
    #[inline]
    pub fn accepts(&self, t: &Transition) -> bool {
        self.accepts_all(std::slice::from_ref(t))
    }

    /// Whether every record of `batch` is accepted.
    pub fn accepts_all(&self, batch: &[Transition]) -> bool {
        let mut bad = [0u32; 4];
        for t in batch {
            self.fold(&mut bad, t);
        }
        bad == [0; 4]
    }

    /// Copies `src` into `dst` (same length) and says whether every record is accepted, in
    /// one pass over the data. Each record of `src` is read exactly once, and the check looks
    /// at the private copy: a sender that rewrites shared memory after sending cannot make the
    /// copy differ from what was checked. `dst` is fully written either way; on `false` the
    /// caller discards it (or explains it: the copy is what was refused).
    ///
    /// # Panics
    /// If the lengths differ.
    pub fn copy_checked(&self, src: &[Transition], dst: &mut [MaybeUninit<Transition>]) -> bool {
        assert_eq!(src.len(), dst.len(), "copy_checked: slice lengths differ");
        let mut bad = [0u32; 4];
        for (s, d) in src.iter().zip(dst.iter_mut()) {
            // SAFETY: `s` is a valid, aligned reference to an initialised record; the volatile
            // read only makes sure the compiler reads it once, as written here.
            let copy = unsafe { std::ptr::read_volatile(s) };
            self.fold(&mut bad, d.write(copy));
        }
        bad == [0; 4]
    }

    /// ORs the record's violations into a 4-word accumulator (zero while all is well): what
    /// fits the 16 vector registers of baseline x86-64 along with the masks.
    #[inline(always)]
    fn fold(&self, bad: &mut [u32; 4], t: &Transition) {
        let words = words(t);
        let floats = words[..FLOAT_SLOTS].chunks_exact(4);
        let masks = self.checked[..FLOAT_SLOTS].chunks_exact(4);
        for ((ws, cs), bs) in floats.zip(masks).zip(self.bound.chunks_exact(4)) {
            for (((acc, &w), &c), &b) in bad.iter_mut().zip(ws).zip(cs).zip(bs) {
                *acc |= (w & c) | 0u32.wrapping_sub(u32::from(w & MAGNITUDE > b));
            }
        }
        // Words 24..28 (`episode_id`, `weights_version`) take any value and are skipped.
        let tail = words[ACTOR_WORD..].iter().zip(&self.expected[ACTOR_WORD..]);
        for ((acc, (&w, &e)), &c) in bad.iter_mut().zip(tail).zip(&self.checked[ACTOR_WORD..]) {
            *acc |= (w ^ e) & c;
        }
    }
}

/// Checks `batch` against the run's dimensions and `limits`, naming the first offending value.
pub fn validate_all(
    dims: WireDims,
    limits: ValueLimits,
    batch: &[Transition],
) -> Result<(), WireError> {
    if RecordCheck::with_limits(dims, limits).accepts_all(batch) {
        return Ok(());
    }
    batch
        .iter()
        .try_for_each(|t| t.validate_within(dims, limits))
}

/// The record's bytes as native-order words.
#[inline(always)]
fn words(t: &Transition) -> &[u32; WORDS] {
    // SAFETY: `Transition` is `#[repr(C)]`, 128 bytes with every byte belonging to a field
    // (offsets asserted above), so all its bytes are initialised; its alignment (8) covers
    // u32's; any bit pattern is a valid u32; the borrow lives as long as `t`.
    unsafe { &*(t as *const Transition).cast::<[u32; WORDS]>() }
}

fn copy_exact(field: &'static str, dst: &mut [f32], src: &[f32]) -> Result<(), WireError> {
    if dst.len() != src.len() {
        return Err(WireError::SliceLen {
            field,
            expected: dst.len(),
            found: src.len(),
        });
    }
    dst.copy_from_slice(src);
    Ok(())
}

fn check_floats(field: &'static str, values: &[f32], used: usize) -> Result<(), WireError> {
    for (index, &value) in values.iter().enumerate() {
        if index < used {
            if !value.is_finite() {
                return Err(WireError::NonFinite {
                    field,
                    index,
                    value,
                });
            }
        } else if value.to_bits() != 0 {
            return Err(WireError::UnusedNotZero { field, index });
        }
    }
    Ok(())
}

/// Appends `records` in the packed encoding (used fields only, little-endian) to `out`.
/// The caller has validated them against `dims`.
pub fn encode_packed(dims: WireDims, records: &[Transition], out: &mut Vec<u8>) {
    let (o, a, n) = (dims.obs_dim(), dims.action_dim(), dims.n_subtasks());
    let record_bytes = dims.packed_record_bytes();
    let old_len = out.len();
    // Sized once, then every record written at fixed offsets: no capacity check per value.
    out.resize(old_len + records.len() * record_bytes, 0);
    for (t, dst) in records
        .iter()
        .zip(out[old_len..].chunks_exact_mut(record_bytes))
    {
        debug_assert_eq!(t.dims().ok(), Some(dims));
        let rest = put_f32s(dst, &t.obs[..o]);
        let rest = put_f32s(rest, &t.next_obs[..o]);
        let rest = put_f32s(rest, &t.action[..a]);
        let rest = put_f32s(rest, &t.rewards[..n]);
        let tail: &mut [u8; PACKED_TAIL_BYTES] = rest.try_into().expect("record length");
        tail[0..8].copy_from_slice(&t.episode_id.to_le_bytes());
        tail[8..16].copy_from_slice(&t.weights_version.to_le_bytes());
        tail[16..20].copy_from_slice(&t.actor_id.to_le_bytes());
        tail[20..24].copy_from_slice(&t.step.to_le_bytes());
        let mut flags = 0u8;
        for (i, &done) in t.terminals[..n].iter().enumerate() {
            flags |= done << i;
        }
        if t.truncated != 0 {
            flags |= TRUNCATED_BIT;
        }
        tail[24] = flags;
    }
}

/// Writes `values` little-endian at the start of `dst`; returns the rest of `dst`.
fn put_f32s<'a>(dst: &'a mut [u8], values: &[f32]) -> &'a mut [u8] {
    let (head, rest) = dst.split_at_mut(4 * values.len());
    for (bytes, v) in head.chunks_exact_mut(4).zip(values) {
        bytes.copy_from_slice(&v.to_le_bytes());
    }
    rest
}

/// Decodes `count` packed records into `out` and validates each; on any error `out` is left
/// exactly as it was (nothing from a bad batch is ingested).
pub fn decode_packed(
    dims: WireDims,
    record_bytes: usize,
    count: usize,
    bytes: &[u8],
    out: &mut Vec<Transition>,
) -> Result<(), WireError> {
    let expected_record = dims.packed_record_bytes();
    if record_bytes != expected_record {
        return Err(WireError::RecordBytes {
            expected: expected_record,
            found: record_bytes,
        });
    }
    let expected = count.saturating_mul(record_bytes);
    if bytes.len() != expected {
        return Err(WireError::Truncated {
            count,
            expected,
            found: bytes.len(),
        });
    }
    let start = out.len();
    // Every record starts as the run's zeroed one (unused slots zero, dims set) and gets its
    // used fields written in place.
    out.resize(start + count, Transition::zeroed(dims));
    let result = bytes
        .chunks_exact(record_bytes)
        .zip(&mut out[start..])
        .try_for_each(|(chunk, t)| decode_into(dims, chunk, t))
        .and_then(|()| {
            // One vectorised pass over the whole batch; only a refused batch is looked at
            // record by record, to name the first offending field.
            let decoded = &out[start..];
            if RecordCheck::new(dims).accepts_all(decoded) {
                return Ok(());
            }
            decoded.iter().try_for_each(|t| t.validate(dims))
        });
    if result.is_err() {
        out.truncate(start);
    }
    result
}

/// Writes the used fields of one packed record into `t`, a zeroed record of `dims`.
fn decode_into(dims: WireDims, chunk: &[u8], t: &mut Transition) -> Result<(), WireError> {
    let (o, a, n) = (dims.obs_dim(), dims.action_dim(), dims.n_subtasks());
    let rest = take_f32s(&mut t.obs[..o], chunk);
    let rest = take_f32s(&mut t.next_obs[..o], rest);
    let rest = take_f32s(&mut t.action[..a], rest);
    let rest = take_f32s(&mut t.rewards[..n], rest);
    // The caller checked the chunk's length against the dimensions.
    let tail: &[u8; PACKED_TAIL_BYTES] = rest.try_into().expect("record length");
    let u64_at = |i: usize| u64::from_le_bytes(tail[i..i + 8].try_into().expect("8 bytes"));
    let u32_at = |i: usize| u32::from_le_bytes(tail[i..i + 4].try_into().expect("4 bytes"));
    t.episode_id = u64_at(0);
    t.weights_version = u64_at(8);
    t.actor_id = u32_at(16);
    t.step = u32_at(20);
    let flags = tail[24];
    let terminal_mask = (1u8 << n) - 1;
    if flags & !(terminal_mask | TRUNCATED_BIT) != 0 {
        return Err(WireError::BadPackedFlags(flags));
    }
    for (i, done) in t.terminals[..n].iter_mut().enumerate() {
        *done = (flags >> i) & 1;
    }
    t.truncated = u8::from(flags & TRUNCATED_BIT != 0);
    Ok(())
}

/// Reads `dst.len()` little-endian values from the start of `src`; returns the rest of `src`.
fn take_f32s<'a>(dst: &mut [f32], src: &'a [u8]) -> &'a [u8] {
    let (head, rest) = src.split_at(4 * dst.len());
    for (v, bytes) in dst.iter_mut().zip(head.chunks_exact(4)) {
        *v = f32::from_le_bytes(bytes.try_into().expect("4 bytes"));
    }
    rest
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn dims() -> WireDims {
        WireDims::new(2, 2, 3).unwrap()
    }

    fn sample(step: u32) -> Transition {
        Transition::new(
            dims(),
            TransitionParts {
                obs: &[1.0, -2.0],
                next_obs: &[1.5, -1.0],
                action: &[0.5, 0.25],
                rewards: &[-1.0, 0.0, -0.5],
                terminals: &[true, false, false],
                truncated: step.is_multiple_of(2),
                actor_id: 7,
                episode_id: 42,
                step,
                weights_version: 9,
            },
        )
        .unwrap()
    }

    #[test]
    fn dims_past_the_record_capacity_are_rejected() {
        assert_eq!(
            WireDims::new(MAX_OBS_DIM + 1, 2, 3),
            Err(WireError::DimTooLarge {
                what: "obs_dim",
                value: MAX_OBS_DIM + 1,
                max: MAX_OBS_DIM
            })
        );
        assert!(WireDims::new(2, 0, 3).is_err());
    }

    #[test]
    fn point_nav_spec_gives_its_dims() {
        let spec = EnvSpec {
            name: "point-nav".into(),
            obs_dim: 2,
            action_dim: 2,
            subtasks: vec!["obstacle".into(), "top_reach".into(), "side_reach".into()],
            horizon: 101,
        };
        assert_eq!(WireDims::from_spec(&spec).unwrap(), dims());
        // 4 * (2 + 2 + 2 + 3) + 25
        assert_eq!(dims().packed_record_bytes(), 61);
    }

    #[test]
    fn new_rejects_wrong_slice_lengths_and_non_finite_values() {
        let mut parts = TransitionParts {
            obs: &[1.0, 2.0, 3.0],
            next_obs: &[0.0, 0.0],
            action: &[0.0, 0.0],
            rewards: &[0.0; 3],
            terminals: &[false; 3],
            truncated: false,
            actor_id: 0,
            episode_id: 0,
            step: 0,
            weights_version: 0,
        };
        assert_eq!(
            Transition::new(dims(), parts),
            Err(WireError::SliceLen {
                field: "obs",
                expected: 2,
                found: 3
            })
        );
        parts.obs = &[0.0, f32::NAN];
        assert!(matches!(
            Transition::new(dims(), parts),
            Err(WireError::NonFinite {
                field: "obs",
                index: 1,
                ..
            })
        ));
    }

    #[test]
    fn validate_catches_garbage_in_unused_slots_and_bad_flags() {
        let mut t = sample(0);
        t.obs[MAX_OBS_DIM - 1] = 1.0;
        assert_eq!(
            t.validate(dims()),
            Err(WireError::UnusedNotZero {
                field: "obs",
                index: MAX_OBS_DIM - 1
            })
        );
        let mut t = sample(0);
        t.truncated = 2;
        assert!(matches!(t.validate(dims()), Err(WireError::BadFlag { .. })));
        let mut t = sample(0);
        t.rewards[1] = f32::INFINITY;
        assert!(t.validate(dims()).is_err());
        let t = sample(0);
        assert!(matches!(
            t.validate(WireDims::new(3, 2, 3).unwrap()),
            Err(WireError::DimMismatch {
                what: "obs_dim",
                expected: 3,
                found: 2
            })
        ));
    }

    #[test]
    fn values_beyond_the_limits_are_refused_naming_the_key() {
        let limits = ValueLimits {
            max_abs_obs: 10.0,
            max_abs_action: 1.5,
            max_abs_reward: 100.0,
        };
        sample(0).validate_within(dims(), limits).unwrap();
        let mut t = sample(0);
        t.rewards[1] = 3e38;
        assert_eq!(t.validate(dims()), Ok(()), "3e38 is finite");
        let e = t.validate_within(dims(), limits).unwrap_err();
        assert_eq!(
            e,
            WireError::OutOfBounds {
                field: "rewards",
                index: 1,
                value: 3e38,
                limit: 100.0,
                key: "limits.max_abs_reward"
            }
        );
        assert!(e.to_string().contains("limits.max_abs_reward"), "{e}");
        // The action box is closed: its edge is inside, beyond it is not.
        let mut t = sample(0);
        t.action = [1.5, -1.5, 0.0, 0.0];
        t.validate_within(dims(), limits).unwrap();
        t.action[1] = -1.6;
        assert!(matches!(
            t.validate_within(dims(), limits),
            Err(WireError::OutOfBounds {
                field: "action",
                index: 1,
                ..
            })
        ));
        let mut t = sample(0);
        t.next_obs[0] = -10.5;
        assert!(matches!(
            validate_all(dims(), limits, &[sample(1), t]),
            Err(WireError::OutOfBounds {
                field: "next_obs",
                index: 0,
                ..
            })
        ));
        // Finiteness is still checked first, and names the value as before.
        let mut t = sample(0);
        t.obs[0] = f32::NAN;
        assert!(matches!(
            t.validate_within(dims(), limits),
            Err(WireError::NonFinite { field: "obs", .. })
        ));
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let l = ValueLimits {
                max_abs_reward: bad,
                ..limits
            };
            assert!(matches!(
                l.validate(),
                Err(WireError::BadLimit {
                    key: "limits.max_abs_reward",
                    ..
                })
            ));
        }
        limits.validate().unwrap();
    }

    #[test]
    fn packed_roundtrip_is_exact() {
        let records: Vec<_> = (0..5).map(sample).collect();
        let mut bytes = Vec::new();
        encode_packed(dims(), &records, &mut bytes);
        assert_eq!(bytes.len(), 5 * 61);
        let mut out = Vec::new();
        decode_packed(dims(), 61, 5, &bytes, &mut out).unwrap();
        assert_eq!(out, records);
    }

    /// The byte layout outside gRPC clients rely on (`proto/psqd/v1/transport.proto`), spelled
    /// out by hand for `sample(3)`.
    #[test]
    fn packed_layout_matches_the_proto_description() {
        let mut expected = Vec::new();
        for v in [1.0f32, -2.0, 1.5, -1.0, 0.5, 0.25, -1.0, 0.0, -0.5] {
            expected.extend_from_slice(&v.to_le_bytes());
        }
        expected.extend_from_slice(&[42, 0, 0, 0, 0, 0, 0, 0]); // episode_id
        expected.extend_from_slice(&[9, 0, 0, 0, 0, 0, 0, 0]); // weights_version
        expected.extend_from_slice(&[7, 0, 0, 0]); // actor_id
        expected.extend_from_slice(&[3, 0, 0, 0]); // step
        expected.push(0b0000_0001); // terminal of subtask 0; step 3 is not truncated
        let mut bytes = vec![0xaa]; // appended after what the buffer already holds
        encode_packed(dims(), &[sample(3)], &mut bytes);
        assert_eq!(bytes[0], 0xaa);
        assert_eq!(&bytes[1..], &expected[..]);
        let mut out = Vec::new();
        decode_packed(dims(), 61, 1, &expected, &mut out).unwrap();
        assert_eq!(out, vec![sample(3)]);
        // Truncated: bit 7.
        encode_packed(dims(), &[sample(4)], &mut bytes);
        assert_eq!(bytes.last(), Some(&0b1000_0001));
    }

    #[test]
    fn truncated_or_corrupt_packed_batches_ingest_nothing() {
        let records: Vec<_> = (0..3).map(sample).collect();
        let mut bytes = Vec::new();
        encode_packed(dims(), &records, &mut bytes);
        let mut out = vec![sample(99)];
        assert_eq!(
            decode_packed(dims(), 61, 3, &bytes[..bytes.len() - 1], &mut out),
            Err(WireError::Truncated {
                count: 3,
                expected: 183,
                found: 182
            })
        );
        assert_eq!(
            decode_packed(dims(), 60, 3, &bytes, &mut out),
            Err(WireError::RecordBytes {
                expected: 61,
                found: 60
            })
        );
        // A NaN in the last record's reward: the first two must not stay in `out`.
        let nan_at = 2 * 61 + 4 * 6;
        bytes[nan_at..nan_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        let err = decode_packed(dims(), 61, 3, &bytes, &mut out).unwrap_err();
        assert!(
            matches!(err, WireError::NonFinite { field: "rewards", index: 0, value } if value.is_nan()),
            "{err:?}"
        );
        assert_eq!(out, vec![sample(99)]);
        // A flags byte with a bit no subtask owns, in the middle record.
        bytes[nan_at..nan_at + 4].copy_from_slice(&0.5f32.to_le_bytes());
        bytes[61 + 60] = 1 << 4;
        assert_eq!(
            decode_packed(dims(), 61, 3, &bytes, &mut out),
            Err(WireError::BadPackedFlags(1 << 4))
        );
        assert_eq!(out, vec![sample(99)]);
        bytes[61 + 60] = 0;
        decode_packed(dims(), 61, 3, &bytes, &mut out).unwrap();
        assert_eq!(out.len(), 4);
    }

    proptest! {
        /// The fast check and the explaining one agree on every record, valid or not.
        #[test]
        fn fast_and_explaining_checks_agree(
            floats in proptest::collection::vec(
                prop_oneof![
                    Just(0.0f32), Just(1.5f32), Just(f32::NAN), Just(f32::INFINITY),
                    Just(-0.0f32), Just(f32::MIN_POSITIVE / 2.0)
                ],
                24,
            ),
            terminals in proptest::array::uniform4(0u8..3),
            truncated in 0u8..3,
            obs_dim in 1u8..=8,
            n_subtasks in 1u8..=4,
        ) {
            let mut t = Transition::zeroed(dims());
            t.obs.copy_from_slice(&floats[0..8]);
            t.next_obs.copy_from_slice(&floats[8..16]);
            t.action.copy_from_slice(&floats[16..20]);
            t.rewards.copy_from_slice(&floats[20..24]);
            t.terminals = terminals;
            t.truncated = truncated;
            t.obs_dim = obs_dim;
            t.n_subtasks = n_subtasks;
            for d in [dims(), WireDims::new(8, 4, 4).unwrap(), WireDims::new(1, 1, 1).unwrap()] {
                prop_assert_eq!(t.is_valid(d), t.explain_invalid(d).is_ok());
                // With bounds: 1.5 lies on the first bound and beyond the second.
                for b in [1.5f32, 1.0] {
                    let lim = ValueLimits { max_abs_obs: b, max_abs_action: 1.5, max_abs_reward: b };
                    prop_assert_eq!(
                        RecordCheck::with_limits(d, lim).accepts(&t),
                        t.validate_within(d, lim).is_ok()
                    );
                }
            }
        }

        /// The batch check (one verdict, copying or not) agrees with checking every record on
        /// its own, whatever the corruption and wherever it sits; words that take any value
        /// (episode id, weights version, step) never make it refuse. The copy is exact.
        #[test]
        fn batch_check_agrees_with_record_by_record(
            len in 1usize..40,
            corruptions in proptest::collection::vec((0usize..40, 0usize..9, any::<u32>()), 0..3),
            free in proptest::collection::vec((0usize..40, any::<u64>(), any::<u64>(), any::<u32>()), 0..4),
        ) {
            let d = dims();
            let mut batch: Vec<Transition> = (0..len as u32).map(sample).collect();
            for (at, episode_id, weights_version, step) in free {
                let t = &mut batch[at % len];
                (t.episode_id, t.weights_version, t.step) = (episode_id, weights_version, step);
            }
            for (at, kind, value) in corruptions {
                let t = &mut batch[at % len];
                let slot = value as usize;
                match kind {
                    0 => t.obs[slot % 2] = f32::NAN,
                    1 => t.rewards[slot % 3] = f32::NEG_INFINITY,
                    2 => t.next_obs[2 + slot % 6] = f32::from_bits(value | 1),
                    3 => t.terminals[slot % 4] = 2 + (value % 250) as u8,
                    4 => t.terminals[3] = 1,
                    5 => t.truncated = 2 + (value % 250) as u8,
                    6 => t.obs_dim = 3,
                    7 => t.actor_id = 8 + value % 100,
                    _ => t.action[slot % 4] = f32::from_bits(value), // often still valid
                }
            }
            let each = batch.iter().all(|t| t.actor_id == 7 && t.validate(d).is_ok());
            let check = RecordCheck::new(d).for_actor(7);
            prop_assert_eq!(check.accepts_all(&batch), each);
            let mut copy = vec![MaybeUninit::<Transition>::uninit(); len];
            prop_assert_eq!(check.copy_checked(&batch, &mut copy), each);
            for (c, t) in copy.iter().zip(&batch) {
                // SAFETY: `copy_checked` writes every slot.
                let c = unsafe { c.assume_init_ref() };
                prop_assert_eq!(words(c), words(t));
            }
            // Without an actor id the check ignores it.
            let any_actor = batch.iter().all(|t| t.validate(d).is_ok());
            prop_assert_eq!(RecordCheck::new(d).accepts_all(&batch), any_actor);
        }

        #[test]
        fn packed_roundtrip_any_finite_values(
            vals in proptest::collection::vec(-1e6f32..1e6, 9),
            flags in 0u8..8,
            truncated: bool,
            episode_id: u64,
            step: u32,
        ) {
            let t = Transition::new(dims(), TransitionParts {
                obs: &vals[0..2],
                next_obs: &vals[2..4],
                action: &vals[4..6],
                rewards: &vals[6..9],
                terminals: &[flags & 1 != 0, flags & 2 != 0, flags & 4 != 0],
                truncated,
                actor_id: 1,
                episode_id,
                step,
                weights_version: 3,
            }).unwrap();
            let mut bytes = Vec::new();
            encode_packed(dims(), &[t], &mut bytes);
            let mut out = Vec::new();
            decode_packed(dims(), 61, 1, &bytes, &mut out).unwrap();
            prop_assert_eq!(out, vec![t]);
        }
    }
}
