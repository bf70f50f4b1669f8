//! What a weights update costs each actor, one JSON line per case: the checksum alone (FNV-1a 64
//! of format 1, CRC-32 of format 2) and the whole `WeightsSnapshot::decode` (checksum, header,
//! shapes, finiteness, nets built) in both layouts, for snapshots of about 300 KB and 3 MB.
//!
//! `cargo bench -p psqd-core --bench weights`

use std::hint::black_box;
use std::time::Instant;

use psqd_core::Rng;
use psqd_core::nn::{Activation, Mlp, MlpSpec};
use psqd_core::weights::{WeightsSnapshot, fnv1a64};
use serde_json::json;

/// Two Q-nets `4 → width → width → 1`.
fn snapshot(width: usize) -> WeightsSnapshot {
    let mut rng = Rng::new(7);
    let spec = MlpSpec {
        input_dim: 4,
        hidden: vec![width, width],
        output_dim: 1,
        activation: Activation::Tanh,
    };
    WeightsSnapshot::of_nets(
        1,
        ["q/a", "q/b"]
            .iter()
            .map(|n| {
                (
                    n.to_string(),
                    Mlp::new(spec.clone(), &mut rng).expect("net"),
                )
            })
            .collect(),
    )
}

/// Microseconds per call of `f`: the median of 15 runs of ~20 ms each.
fn micros(mut f: impl FnMut()) -> f64 {
    let mut runs: Vec<f64> = (0..15)
        .map(|_| {
            let started = Instant::now();
            let mut calls = 0u64;
            while started.elapsed().as_secs_f64() < 0.02 {
                f();
                calls += 1;
            }
            started.elapsed().as_secs_f64() * 1e6 / calls as f64
        })
        .collect();
    runs.sort_by(f64::total_cmp);
    runs[runs.len() / 2]
}

fn main() {
    for width in [192, 608] {
        let snap = snapshot(width);
        let v1 = snap.encode_format(1);
        let v2 = snap.encode();
        let cases = [
            (
                "checksum_fnv1a64",
                v1.len(),
                micros(|| {
                    black_box(fnv1a64(black_box(&v1)));
                }),
            ),
            (
                "checksum_crc32",
                v2.len(),
                micros(|| {
                    black_box(crc32fast::hash(black_box(&v2)));
                }),
            ),
            (
                "decode_format1_fnv1a64",
                v1.len(),
                micros(|| {
                    black_box(WeightsSnapshot::decode(black_box(&v1)).expect("valid"));
                }),
            ),
            (
                "decode_format2_crc32",
                v2.len(),
                micros(|| {
                    black_box(WeightsSnapshot::decode(black_box(&v2)).expect("valid"));
                }),
            ),
        ];
        for (op, bytes, us) in cases {
            println!(
                "{}",
                json!({"bench": "weights", "op": op, "bytes": bytes, "micros": us,
                       "gb_per_s": bytes as f64 / us / 1e3})
            );
        }
    }
}
