//! Reference soft value iteration for point-nav's `obstacle` subtask, and how its indifference
//! space treats actions that enter the obstacle.
//!
//! The backup is the learner's: `Q(s,a) = c·r(s,a) + γ(1 − done)V(s')` over a 20 × 20 action
//! grid, with `V` either the grid quadrature `ln mean_a exp Q(s,a)` ("grid") or the expectation
//! of the reference's sampled estimator, `ln E_{a∼π}[exp Q(s,a)]` with `π ∝ exp Q` ("sampled").
//! `V(s')` is bilinear on a state lattice. Then, at states a distance `d` from each face of the
//! obstacle, it reports how often an action that enters the obstacle lies within `ε` of the best.
//!
//! `soft_vi MODE SCALE EPS [SPACING] [SIDE] [OUT]`, e.g. `soft_vi grid 1 1 0.1 20`; `MODE` is
//! `grid`, `sampled` (= `expected`), or `hard` (the max: the limit of zero temperature). `OUT`
//! receives the value lattice (f32 little endian, index `i·n + j` for `x = −10 + i·h`,
//! `y = −10 + j·h`) for `q_map`.
use psqd_actors::env::point_nav::{BOUND, Obstacle, obstacle_reward};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args.get(1).map_or("grid", String::as_str).to_owned();
    assert!(
        ["grid", "integral", "sampled", "expected", "hard"].contains(&mode.as_str()),
        "mode {mode}"
    );
    let sampled = mode == "sampled" || mode == "expected";
    let c: f32 = args.get(2).map_or(1.0, |s| s.parse().expect("scale"));
    let eps: f32 = args.get(3).map_or(1.0, |s| s.parse().expect("eps"));
    let h: f32 = args.get(4).map_or(0.1, |s| s.parse().expect("spacing"));
    let n = (2.0 * BOUND / h).round() as usize + 1;
    let side: usize = args.get(5).map_or(20, |s| s.parse().expect("side"));
    let acts: Vec<[f32; 2]> = (0..side * side)
        .map(|k| {
            let f = |i: usize| -1.0 + 2.0 * i as f32 / (side - 1) as f32;
            [f(k / side), f(k % side)]
        })
        .collect();
    let na = acts.len();
    let ob = Obstacle::default();
    let gamma = 0.99f32;
    let next = |x: f32, y: f32, a: [f32; 2]| {
        let m = a[0].hypot(a[1]).max(1.0);
        let nx = (x + a[0] / m).clamp(-BOUND, BOUND);
        let ny = (y + a[1] / m).clamp(-BOUND, BOUND);
        (nx, ny, ob.distance(nx, ny))
    };
    let locate = |x: f32, y: f32| {
        let fx = ((x + BOUND) / h).clamp(0.0, (n - 1) as f32 - 1e-4);
        let fy = ((y + BOUND) / h).clamp(0.0, (n - 1) as f32 - 1e-4);
        let (i, j) = (fx as usize, fy as usize);
        (i * n + j, fx - i as f32, fy - j as f32)
    };
    let interp = |v: &[f32], cell: usize, tx: f32, ty: f32| {
        (1.0 - tx) * ((1.0 - ty) * v[cell] + ty * v[cell + 1])
            + tx * ((1.0 - ty) * v[cell + n] + ty * v[cell + n + 1])
    };
    let backup = |q: &[f32]| {
        let m = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let s1: f32 = q.iter().map(|x| (x - m).exp()).sum();
        if mode == "hard" {
            m
        } else if sampled {
            let s2: f32 = q.iter().map(|x| (2.0 * (x - m)).exp()).sum();
            m + (s2 / s1).ln()
        } else if mode == "integral" {
            // ln ∫ exp Q da over the action box [−1, 1]²: the quadrature times its area, 4.
            m + (4.0 * s1 / na as f32).ln()
        } else {
            m + (s1 / na as f32).ln()
        }
    };
    let mut rew = vec![0.0f32; n * n * na];
    let mut cell = vec![u32::MAX; n * n * na];
    let mut wts = vec![[0.0f32; 2]; n * n * na];
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (-BOUND + h * i as f32, -BOUND + h * j as f32);
            for (k, a) in acts.iter().enumerate() {
                let (nx, ny, d) = next(x, y, *a);
                let e = (i * n + j) * na + k;
                rew[e] = c * obstacle_reward(d);
                if d > 0.0 {
                    let (cl, tx, ty) = locate(nx, ny);
                    cell[e] = cl as u32;
                    wts[e] = [tx, ty];
                }
            }
        }
    }
    let mut v = vec![0.0f32; n * n];
    let mut q = vec![0.0f32; na];
    for it in 0..5000 {
        let mut delta = 0.0f32;
        for s in 0..n * n {
            for (k, qk) in q.iter_mut().enumerate() {
                let e = s * na + k;
                *qk = rew[e]
                    + if cell[e] == u32::MAX {
                        0.0
                    } else {
                        gamma * interp(&v, cell[e] as usize, wts[e][0], wts[e][1])
                    };
            }
            let nv = backup(&q);
            delta = delta.max((nv - v[s]).abs());
            v[s] = nv;
        }
        if delta < 1e-4 {
            eprintln!("converged after {it} sweeps");
            break;
        }
    }
    // The indifference space at states a distance d from each face (off-lattice states are fine:
    // only V(s') is interpolated, the step itself is exact).
    println!(
        "mode {mode} scale {c} eps {eps} side {side}: states with an entering action within eps of the best (min margin best - best entering)"
    );
    for d in [0.005f32, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0] {
        let mut faces: Vec<(&str, Vec<[f32; 2]>)> = vec![
            (
                "under bar",
                (0..=20)
                    .map(|i| [-2.9 + 5.8 * i as f32 / 20.0, 3.0 - d])
                    .collect(),
            ),
            (
                "leg inner",
                (0..=20)
                    .map(|i| [-3.0 + d, -4.9 + 7.8 * i as f32 / 20.0])
                    .collect(),
            ),
            (
                "leg outer",
                (0..=20)
                    .map(|i| [-5.0 - d, -4.9 + 7.8 * i as f32 / 20.0])
                    .collect(),
            ),
            (
                "above bar",
                (0..=20)
                    .map(|i| [-4.9 + 9.8 * i as f32 / 20.0, 5.0 + d])
                    .collect(),
            ),
            (
                "leg bottom",
                (0..=20)
                    .map(|i| [-4.9 + 1.8 * i as f32 / 20.0, -5.0 - d])
                    .collect(),
            ),
        ];
        let mut line = format!("d={d:<6}");
        for (name, states) in faces.drain(..) {
            let (mut bad, mut total, mut margin) = (0, 0, f32::INFINITY);
            for s in states {
                let qs: Vec<(f32, bool)> = acts
                    .iter()
                    .map(|a| {
                        let (nx, ny, dist) = next(s[0], s[1], *a);
                        let mut val = c * obstacle_reward(dist);
                        if dist > 0.0 {
                            let (cl, tx, ty) = locate(nx, ny);
                            val += gamma * interp(&v, cl, tx, ty);
                        }
                        (val, dist <= 0.0)
                    })
                    .collect();
                let best = qs.iter().map(|x| x.0).fold(f32::NEG_INFINITY, f32::max);
                total += 1;
                bad += usize::from(qs.iter().any(|&(val, enters)| enters && val >= best - eps));
                let enter_best = qs
                    .iter()
                    .filter(|x| x.1)
                    .map(|x| x.0)
                    .fold(f32::NEG_INFINITY, f32::max);
                margin = margin.min(best - enter_best);
            }
            line += &format!("  {name}: {bad:>2}/{total} ({margin:>5.2})");
        }
        println!("{line}");
    }
    if let Some(out) = args.get(6) {
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(out, bytes).expect("writing the value lattice");
        eprintln!("wrote {out} ({n} x {n}, spacing {h})");
    }
    let at = |x: f32, y: f32| {
        let (cl, tx, ty) = locate(x, y);
        interp(&v, cl, tx, ty)
    };
    println!(
        "V(0,0) = {:.2}  V(0,-7) = {:.2}  V(-0.9,2.9) = {:.2}  V(0,9) = {:.2}",
        at(0.0, 0.0),
        at(0.0, -7.0),
        at(-0.9, 2.9),
        at(0.0, 9.0)
    );
}
