//! Wire-format throughput on one thread, one JSON line per case: the packed gRPC encoding
//! (`encode_packed` on the actor, `decode_packed` with its validation on the learner) and the
//! shared-memory checks (`accepts_all`, `copy_checked`), for 1024-record batches of point-nav
//! and planar-arm dimensions.
//!
//! `cargo bench -p psqd-core --bench wire`

use std::hint::black_box;
use std::mem::MaybeUninit;
use std::time::Instant;

use psqd_core::wire::{
    RecordCheck, Transition, TransitionParts, WireDims, decode_packed, encode_packed,
};
use serde_json::json;

const BATCH: usize = 1024;

fn batch(dims: WireDims) -> Vec<Transition> {
    (0..BATCH)
        .map(|i| {
            let x = i as f32 * 0.001;
            let obs: Vec<f32> = (0..dims.obs_dim()).map(|k| x + k as f32).collect();
            let action: Vec<f32> = (0..dims.action_dim()).map(|k| x - k as f32).collect();
            let rewards: Vec<f32> = (0..dims.n_subtasks()).map(|k| -x * k as f32).collect();
            let terminals = vec![false; dims.n_subtasks()];
            Transition::new(
                dims,
                TransitionParts {
                    obs: &obs,
                    next_obs: &obs,
                    action: &action,
                    rewards: &rewards,
                    terminals: &terminals,
                    truncated: i % 200 == 199,
                    actor_id: 3,
                    episode_id: i as u64 / 200,
                    step: (i % 200) as u32,
                    weights_version: 1,
                },
            )
            .expect("valid record")
        })
        .collect()
}

/// Records per second of `f` over 1024-record batches, best of five ~0.2 s runs.
fn rate(mut f: impl FnMut()) -> f64 {
    (0..5)
        .map(|_| {
            let started = Instant::now();
            let mut batches = 0u64;
            while started.elapsed().as_secs_f64() < 0.2 {
                f();
                batches += 1;
            }
            batches as f64 * BATCH as f64 / started.elapsed().as_secs_f64()
        })
        .fold(0.0, f64::max)
}

fn main() {
    for (env, dims) in [
        ("point_nav", WireDims::new(2, 2, 3).expect("dims")),
        ("planar_arm", WireDims::new(6, 3, 2).expect("dims")),
    ] {
        let records = batch(dims);
        let mut bytes = Vec::new();
        encode_packed(dims, &records, &mut bytes);
        let mut encoded = Vec::with_capacity(bytes.len());
        let mut decoded = Vec::with_capacity(BATCH);
        let mut copy = vec![MaybeUninit::<Transition>::uninit(); BATCH];
        let check = RecordCheck::new(dims).for_actor(3);
        let cases: [(&str, f64); 4] = [
            (
                "encode_packed",
                rate(|| {
                    encoded.clear();
                    encode_packed(dims, black_box(&records), &mut encoded);
                }),
            ),
            (
                "decode_packed",
                rate(|| {
                    decoded.clear();
                    let n = dims.packed_record_bytes();
                    decode_packed(dims, n, BATCH, black_box(&bytes), &mut decoded).expect("valid");
                }),
            ),
            (
                "accepts_all",
                rate(|| {
                    assert!(check.accepts_all(black_box(&records)));
                }),
            ),
            (
                "copy_checked",
                rate(|| {
                    assert!(check.copy_checked(black_box(&records), &mut copy));
                }),
            ),
        ];
        for (op, per_s) in cases {
            println!(
                "{}",
                json!({"bench": "wire", "env": env, "op": op, "batch": BATCH,
                       "record_bytes": dims.packed_record_bytes(), "records_per_s": per_s})
            );
        }
    }
}
