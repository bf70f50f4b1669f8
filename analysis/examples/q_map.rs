//! Analysis probe: a trained net's Q over a 9 × 9 action grid at given point-nav states, next to
//! the reference soft Q of `obstacle` computed from a `soft_vi` value lattice
//! (`Q(s,a) = r(s') + γ(1 − done)V(s')`, `V` bilinear on the lattice).
//!
//! `q_map RUN_DIR CHECKPOINT NET VI_FILE|- SPACING x,y [x,y …]`, e.g.
//! `q_map runs/r pretrain q/obstacle /tmp/vi.bin 0.1 -0.9,2.99 0,0` (rows: `a_y` from +1 down
//! to −1; columns: `a_x` from −1 to +1).
use anyhow::{Context, Result, bail};
use psqd_actors::env::point_nav::{BOUND, Obstacle, obstacle_reward};
use psqd_core::nn::MlpCache;

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 7 {
        bail!("usage: q_map RUN_DIR CHECKPOINT NET VI_FILE|- SPACING x,y [x,y ...]");
    }
    let run = std::path::PathBuf::from(&a[1]);
    let root = psqd_run::RunDir::new(&run).checkpoints();
    // A phase's tag (`pretrain`, `adapt[3]`: its newest checkpoint) or a directory's own name.
    let dir = psqd_learner::checkpoint::find(&root, &a[2])?.unwrap_or_else(|| root.join(&a[2]));
    let w = psqd_learner::checkpoint::read_weights(&dir)?;
    let q = w
        .get(&a[3])
        .with_context(|| format!("no net {:?} in the checkpoint", a[3]))?;
    let vi: Option<Vec<f32>> = match a[4].as_str() {
        "-" => None,
        path => Some(
            std::fs::read(path)
                .with_context(|| format!("reading {path}"))?
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        ),
    };
    let h: f32 = a[5]
        .parse()
        .with_context(|| format!("SPACING {:?}", a[5]))?;
    let ob = Obstacle::default();
    let reference = |x: f32, y: f32| -> Option<f32> {
        let vi = vi.as_ref()?;
        let n = (vi.len() as f64).sqrt() as usize;
        let fx = ((x + BOUND) / h).clamp(0.0, (n - 1) as f32 - 1e-4);
        let fy = ((y + BOUND) / h).clamp(0.0, (n - 1) as f32 - 1e-4);
        let (i, j) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - i as f32, fy - j as f32);
        let v = |i: usize, j: usize| vi[i * n + j];
        Some(
            (1.0 - tx) * ((1.0 - ty) * v(i, j) + ty * v(i, j + 1))
                + tx * ((1.0 - ty) * v(i + 1, j) + ty * v(i + 1, j + 1)),
        )
    };
    let side = 9;
    let mut cache = MlpCache::default();
    for s in &a[6..] {
        let p: Vec<f32> = s
            .split(',')
            .map(|v| v.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("state {s:?}"))?;
        if p.len() != 2 {
            bail!("state {s:?}: expected x,y");
        }
        let (mut rows, mut truth) = (Vec::new(), Vec::new());
        for j in (0..side).rev() {
            for i in 0..side {
                let ax = -1.0 + 2.0 * i as f32 / (side - 1) as f32;
                let ay = -1.0 + 2.0 * j as f32 / (side - 1) as f32;
                rows.extend_from_slice(&[p[0], p[1], ax, ay]);
                let m = ax.hypot(ay).max(1.0);
                let nx = (p[0] + ax / m).clamp(-BOUND, BOUND);
                let ny = (p[1] + ay / m).clamp(-BOUND, BOUND);
                let d = ob.distance(nx, ny);
                let future = if d > 0.0 {
                    reference(nx, ny)
                } else {
                    Some(0.0)
                };
                truth.push(future.map(|v| obstacle_reward(d) + 0.99 * v));
            }
        }
        let out = q.forward(&rows, side * side, &mut cache).to_vec();
        println!(
            "state ({}, {}): learned {} | reference soft Q of obstacle",
            p[0], p[1], a[3]
        );
        for r in 0..side {
            let l: String = (0..side)
                .map(|c| format!("{:6.1}", out[r * side + c]))
                .collect();
            let t: String = (0..side)
                .map(|c| truth[r * side + c].map_or("     -".into(), |v| format!("{v:6.1}")))
                .collect();
            println!("{l}   | {t}");
        }
    }
    Ok(())
}
