//! Deterministic transitions for the conformance suite, the test-helper process and the
//! benchmarks: every field is a function of (actor, generation, index), so a receiver can
//! recompute what it should have got and spot a lost, duplicated, reordered or torn record.

use psqd_core::wire::{Transition, TransitionParts, WireDims};

/// The `index`-th transition of `actor` in its `generation`-th process lifetime.
pub fn numbered(dims: WireDims, actor_id: u32, generation: u64, index: u64) -> Transition {
    let obs: Vec<f32> = (0..dims.obs_dim())
        .map(|i| ((index + i as u64) % 4096) as f32 * 0.5)
        .collect();
    let next_obs: Vec<f32> = obs.iter().map(|v| v + 0.25).collect();
    let action: Vec<f32> = (0..dims.action_dim())
        .map(|i| ((index * 7 + i as u64) % 200) as f32 / 100.0 - 1.0)
        .collect();
    let rewards: Vec<f32> = (0..dims.n_subtasks())
        .map(|i| -(((index + i as u64) % 11) as f32))
        .collect();
    let terminals: Vec<bool> = (0..dims.n_subtasks())
        .map(|i| (index + i as u64).is_multiple_of(13))
        .collect();
    let parts = TransitionParts {
        obs: &obs,
        next_obs: &next_obs,
        action: &action,
        rewards: &rewards,
        terminals: &terminals,
        truncated: index % 101 == 100,
        actor_id,
        episode_id: generation,
        step: (index % u64::from(u32::MAX)) as u32,
        weights_version: index,
    };
    // Every value above is finite and every slice has the run's length.
    Transition::new(dims, parts).unwrap_or_else(|_| Transition::zeroed(dims))
}

/// The `index` a [`numbered`] transition carries.
pub fn index_of(t: &Transition) -> u64 {
    t.weights_version
}

/// The generation a [`numbered`] transition carries.
pub fn generation_of(t: &Transition) -> u64 {
    t.episode_id
}

/// Fills `out` with the batch of `len` transitions starting at `first`.
pub fn fill_batch(
    dims: WireDims,
    actor_id: u32,
    generation: u64,
    first: u64,
    len: usize,
    out: &mut Vec<Transition>,
) {
    out.clear();
    out.extend((0..len as u64).map(|i| numbered(dims, actor_id, generation, first + i)));
}
