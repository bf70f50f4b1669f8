//! One update's per-state work split over threads that live as long as the updater.
//!
//! An update splits its batch into one contiguous chunk of states per thread, each with its
//! own scratch and its own derived seed, so its result depends on the seed and the thread
//! count only, never on which thread ran what. The threads used to be started and joined for
//! every update (two thread starts per gradient step at two threads, a tenth of the learner's
//! time in the kernel); here they are a pool, kept between updates, and the chunks go to it by
//! `rayon::join`. (Handing the work to the pool pushes onto rayon's queue, which allocates a
//! small block about once in 63 updates.)

use std::sync::Arc;

/// The chunks of one update and the threads that run them.
#[derive(Debug, Clone)]
pub(crate) struct StateSplit {
    threads: usize,
    /// Started on the first update that splits (`threads > 1`), then reused.
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl StateSplit {
    pub(crate) fn new(threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            pool: None,
        }
    }

    pub(crate) fn threads(&self) -> usize {
        self.threads
    }

    /// Sets the thread count; a pool of another size is let go and the next split starts one.
    pub(crate) fn set_threads(&mut self, threads: usize) {
        let threads = threads.max(1);
        if threads != self.threads {
            self.threads = threads;
            self.pool = None;
        }
    }

    /// The number of chunks a batch of `states` is split into, and each one's length (the
    /// last may be shorter): `min(threads, states)` chunks.
    pub(crate) fn chunks(&self, states: usize) -> (usize, usize) {
        let n = self.threads.min(states).max(1);
        (n, states.div_ceil(n))
    }

    /// Runs `f(t, values, levels, scratch, seed)` for each chunk `t` of `chunks(values.len())`,
    /// with that chunk's states' `values` and `levels`, `scratch[t]` and `seeds[t]`, the
    /// chunks side by side on the pool. `scratch` and `seeds` hold at least one per chunk.
    pub(crate) fn run<S, F>(
        &mut self,
        values: &mut [f32],
        levels: &mut [u32],
        scratch: &mut [S],
        seeds: &[u64],
        f: F,
    ) where
        S: Send,
        F: Fn(usize, &mut [f32], &mut [u32], &mut S, u64) + Sync,
    {
        debug_assert_eq!(values.len(), levels.len());
        let (n, chunk) = self.chunks(values.len());
        assert!(
            scratch.len() >= n && seeds.len() >= n,
            "a scratch and a seed per chunk"
        );
        let lanes = Lanes {
            chunk,
            first: 0,
            values,
            levels,
            scratch: &mut scratch[..n],
            seeds: &seeds[..n],
        };
        if n == 1 {
            return lanes.run(&f);
        }
        let threads = self.threads;
        let pool = self.pool.get_or_insert_with(|| {
            Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("psqd-update-{i}"))
                    .build()
                    .expect("the update's threads start"),
            )
        });
        pool.install(|| lanes.run(&f));
    }
}

/// The chunks `first..first + scratch.len()` of one update, with their states' outputs.
struct Lanes<'a, S> {
    chunk: usize,
    first: usize,
    values: &'a mut [f32],
    levels: &'a mut [u32],
    scratch: &'a mut [S],
    seeds: &'a [u64],
}

impl<S: Send> Lanes<'_, S> {
    /// Runs one chunk here, or halves the chunks and runs the halves side by side.
    fn run<F>(self, f: &F)
    where
        F: Fn(usize, &mut [f32], &mut [u32], &mut S, u64) + Sync,
    {
        if let [scr] = self.scratch {
            return f(self.first, self.values, self.levels, scr, self.seeds[0]);
        }
        let half = self.scratch.len() / 2;
        let at = (half * self.chunk).min(self.values.len());
        let (v0, v1) = self.values.split_at_mut(at);
        let (l0, l1) = self.levels.split_at_mut(at);
        let (s0, s1) = self.scratch.split_at_mut(half);
        let (e0, e1) = self.seeds.split_at(half);
        let (a, b) = (
            Lanes {
                chunk: self.chunk,
                first: self.first,
                values: v0,
                levels: l0,
                scratch: s0,
                seeds: e0,
            },
            Lanes {
                chunk: self.chunk,
                first: self.first + half,
                values: v1,
                levels: l1,
                scratch: s1,
                seeds: e1,
            },
        );
        rayon::join(|| a.run(f), || b.run(f));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every state is written once, by the chunk that owns it, with that chunk's scratch and
    /// seed, for any thread count and batch size (chunks of `ceil(B / n)` states, the last
    /// shorter).
    #[test]
    fn each_chunk_gets_its_states_scratch_and_seed() {
        for threads in 1..=5 {
            let mut split = StateSplit::new(threads);
            for states in [1usize, 2, 3, 7, 64, 65] {
                let (n, chunk) = split.chunks(states);
                assert_eq!(n, threads.min(states));
                let mut values = vec![f32::NAN; states];
                let mut levels = vec![0u32; states];
                let mut scratch = vec![0usize; n];
                let seeds: Vec<u64> = (0..n as u64).map(|t| 100 + t).collect();
                split.run(
                    &mut values,
                    &mut levels,
                    &mut scratch,
                    &seeds,
                    |t, vals, lv, scr, seed| {
                        assert_eq!(seed, 100 + t as u64);
                        *scr += vals.len();
                        for (i, (v, l)) in vals.iter_mut().zip(lv.iter_mut()).enumerate() {
                            assert!(v.is_nan(), "state written twice");
                            *v = (t * chunk + i) as f32;
                            *l = t as u32;
                        }
                    },
                );
                for (b, (&v, &l)) in values.iter().zip(&levels).enumerate() {
                    assert_eq!(v, b as f32, "{threads} threads, {states} states");
                    assert_eq!(l as usize, b / chunk);
                }
                assert_eq!(scratch.iter().sum::<usize>(), states);
            }
        }
    }

    /// The pool is kept between splits and let go when the thread count changes.
    #[test]
    fn the_pool_is_kept_until_the_thread_count_changes() {
        let mut split = StateSplit::new(2);
        let run = |split: &mut StateSplit| {
            let (mut v, mut l, mut s) = (vec![0.0; 4], vec![0; 4], vec![(); 4]);
            split.run(&mut v, &mut l, &mut s, &[0; 4], |_, _, _, _, _| {});
        };
        run(&mut split);
        let first = Arc::as_ptr(split.pool.as_ref().expect("a pool"));
        run(&mut split);
        assert_eq!(Arc::as_ptr(split.pool.as_ref().expect("a pool")), first);
        split.set_threads(2);
        assert!(split.pool.is_some());
        split.set_threads(3);
        assert!(split.pool.is_none());
        run(&mut split);
        assert_eq!(
            split.pool.as_ref().expect("a pool").current_num_threads(),
            3
        );
    }
}
