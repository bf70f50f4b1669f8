//! Safe wrappers over `matrixmultiply::sgemm` for the three products an MLP needs, all on
//! row-major buffers: `C = A·B`, `C = Aᵀ·B` and `C = A·Bᵀ`. With the AVX-512 or the AVX2
//! kernels (`kernels.rs`) every product takes sgemm's own arithmetic without its packing
//! (`sgemm_order`, 16 or 8 lanes, the same bits), but for the narrow dense layers (8 to 64
//! wide), which have kernels of their own. A dense layer may apply its `tanh` before it stores
//! its outputs ([`dense_with`]).

use super::rational::tanh_f32;

use super::kernels::{avx2, avx512};

/// Whether sgemm's kernels multiply-add in one rounding: matrixmultiply picks its AVX-512
/// kernel, or its FMA kernel where the CPU has FMA and AVX2, whatever `PSQD_KERNELS` says, and
/// a product that stands in for sgemm must round as it does.
#[inline]
fn fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            || (std::is_x86_feature_detected!("fma") && std::is_x86_feature_detected!("avx2"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// matrixmultiply's sgemm on `a` (`m×k`, strides `(ars, acs)`) and `b` (`k×n`, strides
/// `(rbs, cbs)`) into the row-major `c` (`m×n`): `c = a·b + beta·c`.
///
/// # Safety
/// Every element the strides reach for `r < m`, `i < k`, `j < n` lies inside `a` and `b`, and
/// `c.len() ≥ m·n`.
#[allow(clippy::too_many_arguments)] // the shape, three operands and their strides
pub(super) unsafe fn sgemm(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    (ars, acs): (usize, usize),
    b: &[f32],
    (rbs, cbs): (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    // SAFETY: the caller's contract.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            ars as isize,
            acs as isize,
            b.as_ptr(),
            rbs as isize,
            cbs as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

/// `c (m×n) = a (m×k) · b (k×n) + beta·c`, with sgemm's bits and without its packing buffer,
/// which it allocates on every call, wherever that can be had:
/// - from zero, at the narrow widths the dense kernels take, with `k` within one of sgemm's
///   blocks (256) and FMA: those kernels with a zero bias (each output `k` multiply-adds in
///   order from +0, as sgemm's FMA kernels compute it). The first layer's action part, which an
///   actor computes for every action it takes, is such a product;
/// - with the AVX-512 or AVX2 kernels, every other `beta` of 0 or 1: [`sgemm_order`];
/// - sgemm itself elsewhere.
pub fn gemm_nn(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "gemm_nn: buffer too short"
    );
    static ZERO: [f32; 64] = [0.0; 64];
    if beta == 0.0 && matches!(n, 8 | 16 | 32 | 64) && k <= 256 && fma() {
        return dense_with(m, k, n, a, b, &ZERO[..n], c, Epilogue::Linear);
    }
    #[cfg(target_arch = "x86_64")]
    if let Some(start) = sgemm_start(k, beta) {
        // SAFETY: the kernels run (`sgemm_start`), `k > 0`, and the lengths are asserted.
        unsafe { sgemm_order((m, k, n), a, (k, 1), b, n, start, false, c) };
        return;
    }
    // SAFETY: the asserts above keep every index the strides reach inside the slices.
    unsafe { sgemm((m, k, n), a, (k, 1), b, (n, 1), beta, c) }
}

/// Where an sgemm call with this `k` and `beta` can be [`sgemm_order`] instead, with the same
/// bits and without sgemm's packing and its buffer: with the AVX-512 or AVX2 kernels, `k > 0`,
/// `beta` 0 or 1 (the only ones the nets use). So under `PSQD_KERNELS=avx2` no product of the
/// nets reaches matrixmultiply, whose own dispatch would pick its AVX-512 kernel wherever the
/// CPU has one.
#[cfg(target_arch = "x86_64")]
fn sgemm_start(k: usize, beta: f32) -> Option<super::avx2::Start<'static>> {
    use super::avx2::Start;
    if k == 0 || !avx2() {
        return None;
    }
    match beta {
        0.0 => Some(Start::Zero),
        1.0 => Some(Start::C),
        _ => None,
    }
}

/// sgemm's arithmetic without its packing, 16 lanes wide with the AVX-512 kernels and 8 with
/// AVX2's (the same bits either way), with `tanh` of each output before it is stored if asked.
///
/// # Safety
/// The AVX2 kernels (at least) run here, and the contract of [`super::avx2::sgemm_order`].
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)] // the shape, three operands and their strides
unsafe fn sgemm_order(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    strides: (usize, usize),
    b: &[f32],
    ldb: usize,
    start: super::avx2::Start<'_>,
    tanh: bool,
    c: &mut [f32],
) {
    // SAFETY: the caller's contract; the AVX-512 kernels run only where AVX-512F does.
    unsafe {
        if avx512() {
            super::avx512::sgemm_order(m, k, n, a, strides, b, ldb, start, tanh, c)
        } else {
            super::avx2::sgemm_order(m, k, n, a, strides, b, ldb, start, tanh, c)
        }
    }
}

/// `c (m×n) = aᵀ · b + beta·c` where `a` is stored `k×m` and `b` is `k×n`.
pub fn gemm_tn(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(
        a.len() >= k * m && b.len() >= k * n && c.len() >= m * n,
        "gemm_tn: buffer too short"
    );
    #[cfg(target_arch = "x86_64")]
    if let Some(start) = sgemm_start(k, beta) {
        // SAFETY: the kernels run, `k > 0`, and aᵀ's elements lie in `a` as asserted.
        unsafe { sgemm_order((m, k, n), a, (1, m), b, n, start, false, c) };
        return;
    }
    // SAFETY: as above; element (i, r) of aᵀ is a[r·m + i].
    unsafe { sgemm((m, k, n), a, (1, m), b, (n, 1), beta, c) }
}

/// `c (m×n) = a · bᵀ + beta·c` where `a` is `m×k` and `b` is stored `n×k`.
pub fn gemm_nt(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(
        a.len() >= m * k && b.len() >= n * k && c.len() >= m * n,
        "gemm_nt: buffer too short"
    );
    #[cfg(target_arch = "x86_64")]
    if let Some(start) = sgemm_start(k, beta) {
        // bᵀ laid out row-major (`k×n`) in this thread's scratch, which grows once and stays.
        thread_local! {
            static BT: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        BT.with_borrow_mut(|bt| {
            if bt.len() < k * n {
                bt.resize(k * n, 0.0);
            }
            // SAFETY: the kernels run (and with them AVX), `k > 0`, `b` and `bt` hold n×k values
            // and the rest is asserted.
            unsafe {
                super::avx2::transpose(n, k, b, bt);
                sgemm_order((m, k, n), a, (k, 1), &bt[..k * n], n, start, false, c);
            }
        });
        return;
    }
    // SAFETY: as above; element (o, i) of bᵀ is b[i·k + o].
    unsafe { sgemm((m, k, n), a, (k, 1), b, (1, k), beta, c) }
}

/// What a dense kernel does to each output before it stores it: nothing, or `tanh`, in the
/// registers that hold the output (one pass over the layer instead of two).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epilogue {
    Linear,
    Tanh,
}

/// `c (m×n) = a (m×k) · w (k×n) + bias` (bias broadcast over rows).
///
/// For the narrow layers of the point-nav nets (n ≤ 64) sgemm spends more time packing its
/// operands than multiplying (inner dimension 32), so those shapes use a register-blocked
/// kernel that reads `a` and `w` in place: R rows × n columns of accumulators (2 rows measured fastest here), one broadcast of
/// `a[r][i]` against row `i` of `w`. Wider layers go to sgemm. (The nets call [`dense_with`].)
#[cfg(test)]
pub fn dense(m: usize, k: usize, n: usize, a: &[f32], w: &[f32], bias: &[f32], c: &mut [f32]) {
    dense_with(m, k, n, a, w, bias, c, Epilogue::Linear)
}

/// [`dense`], then `then` applied to every output. Every kernel applies `tanh` by the same
/// operations as [`super::tanh::tanh_inplace`], so `dense_with(…, Tanh)` and `dense` followed
/// by `tanh_inplace` agree to the bit.
#[allow(clippy::too_many_arguments)] // the shape, three operands and the epilogue
pub fn dense_with(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
    then: Epilogue,
) {
    assert!(
        a.len() >= m * k && w.len() >= k * n && bias.len() >= n && c.len() >= m * n,
        "dense: buffer too short"
    );
    if then == Epilogue::Tanh {
        return dense_for::<true>(m, k, n, a, w, bias, c);
    }
    dense_for::<false>(m, k, n, a, w, bias, c)
}

fn dense_for<const T: bool>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    match n {
        1 => dense_dispatch::<1, T>(m, k, a, w, bias, c),
        8 => dense_dispatch::<8, T>(m, k, a, w, bias, c),
        16 => dense_dispatch::<16, T>(m, k, a, w, bias, c),
        32 => dense_dispatch::<32, T>(m, k, a, w, bias, c),
        64 => dense_dispatch::<64, T>(m, k, a, w, bias, c),
        #[cfg(target_arch = "x86_64")]
        _ if k > 0 && avx2() => {
            use super::avx2::Start;
            // SAFETY: the kernels run, `k > 0`, and `dense_with` checked the lengths. Starting
            // from the bias row is copying it into `c` and adding the product (`Start::C`), and
            // the `tanh` in the registers is `tanh_inplace`'s: the bits of the arm below.
            unsafe { sgemm_order((m, k, n), a, (k, 1), w, n, Start::Row(&bias[..n]), T, c) };
        }
        _ => {
            for row in c[..m * n].chunks_exact_mut(n) {
                row.copy_from_slice(&bias[..n]);
            }
            gemm_nn(m, k, n, a, w, 1.0, c);
            if T {
                super::tanh::tanh_inplace(&mut c[..m * n]);
            }
        }
    }
}

fn dense_dispatch<const N: usize, const T: bool>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if N == 1 && k.is_multiple_of(8) && avx512() {
            let zero = std::iter::empty::<f32>().sum::<f32>();
            // SAFETY: the CPU supports AVX-512F, `k` is a multiple of 8 and `dense` checked
            // the lengths.
            let done = unsafe { super::avx512::dot_rows::<T>(m, k, a, w, bias[0], zero, c) };
            // SAFETY: the AVX-512 kernels run only where the CPU has FMA, and every AVX-512F
            // CPU has AVX2. The rows after the blocks of 16 get the portable
            // kernel's operations, as the blocks' rows do.
            unsafe { dense_avx2::<N, T>(m - done, k, &a[done * k..], w, bias, &mut c[done..]) };
            return;
        }
        if matches!(N, 16 | 32 | 64) && avx512() {
            // SAFETY: the CPU supports AVX-512F, `dense` checked the lengths, and each arm's
            // 16·L is N. Rows per block: R·L accumulators of the 32 registers, with room for
            // the row of `w` and the broadcast.
            unsafe {
                match N {
                    16 => super::avx512::dense::<1, 8, T>(m, k, a, w, bias, c),
                    32 => super::avx512::dense::<2, 8, T>(m, k, a, w, bias, c),
                    _ => super::avx512::dense::<4, 6, T>(m, k, a, w, bias, c),
                }
            }
            return;
        }
        if avx2() {
            // SAFETY: the CPU supports the features the function was compiled for.
            unsafe { dense_avx2::<N, T>(m, k, a, w, bias, c) };
            return;
        }
    }
    dense_kernel::<N, T>(m, k, a, w, bias, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dense_avx2<const N: usize, const T: bool>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    dense_kernel::<N, T>(m, k, a, w, bias, c)
}

#[inline(always)]
fn row_times_loop(x: &[f32], w: &[f32], out: &mut [f32]) {
    for (&xi, w_i) in x.iter().zip(w.chunks_exact(out.len())) {
        for (o, &wo) in out.iter_mut().zip(w_i) {
            *o = xi.mul_add(wo, *o);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn row_times_avx2(x: &[f32], w: &[f32], out: &mut [f32]) {
    row_times_loop(x, w, out)
}

/// `out += x·W` for one row `x` against the first `x.len()` rows of the row-major `w`
/// (rows of `out.len()`): for each `i` in order, `out[o] = x[i]·w[i][o] + out[o]` in one
/// rounding. A plain loop, where sgemm would pack its operands for a product of one row;
/// compiled for FMA where the CPU has it, so the multiply-adds are instructions, not calls.
pub fn row_times(x: &[f32], w: &[f32], out: &mut [f32]) {
    assert!(
        w.len() >= x.len() * out.len(),
        "row_times: {} weights for {} inputs and {} outputs",
        w.len(),
        x.len(),
        out.len()
    );
    if out.is_empty() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() {
        // SAFETY: the CPU supports the features the function was compiled for.
        unsafe { row_times_avx2(x, w, out) };
        return;
    }
    row_times_loop(x, w, out)
}

/// `tanh` of a row of accumulators where `T` asks for it (the scalar function, which LLVM
/// vectorises over the row).
#[inline(always)]
fn finish<const N: usize, const T: bool>(acc: &mut [f32; N]) {
    if T {
        for x in acc.iter_mut() {
            *x = tanh_f32(*x);
        }
    }
}

#[inline(always)]
fn dense_kernel<const N: usize, const T: bool>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    let bias: &[f32; N] = bias[..N].try_into().expect("bias has N entries");
    if N == 1 {
        // Dot products: 8 explicit partial sums so the loop vectorises without reassociation.
        let w = &w[..k];
        for (r, out) in c[..m].iter_mut().enumerate() {
            let row = &a[r * k..(r + 1) * k];
            let mut acc = [0.0f32; 8];
            let mut chunks = row.chunks_exact(8).zip(w.chunks_exact(8));
            for (x, y) in &mut chunks {
                for j in 0..8 {
                    acc[j] = x[j].mul_add(y[j], acc[j]);
                }
            }
            let tail: f32 = row[k - k % 8..]
                .iter()
                .zip(&w[k - k % 8..])
                .map(|(x, y)| x * y)
                .sum();
            *out = bias[0] + tail + acc.iter().sum::<f32>();
            if T {
                *out = tanh_f32(*out);
            }
        }
        return;
    }
    // Two rows of accumulators per block (measured fastest here). The loops walk slices and
    // fixed-size rows, so no index arithmetic is left in them: with overflow checks on (the
    // test profile) checked products of indices had made this kernel twice as slow.
    let w_rows: &[[f32; N]] = w[..k * N].as_chunks::<N>().0;
    if k == 0 {
        for out in c[..m * N].as_chunks_mut::<N>().0 {
            *out = *bias;
            finish::<N, T>(out);
        }
        return;
    }
    let full = m - m % 2;
    let pairs = a[..full * k].chunks_exact(2 * k);
    for (rows, out) in pairs.zip(c[..full * N].as_chunks_mut::<N>().0.chunks_exact_mut(2)) {
        let (a0, a1) = rows.split_at(k);
        let mut acc0 = *bias;
        let mut acc1 = *bias;
        for ((wi, &x0), &x1) in w_rows.iter().zip(a0).zip(a1) {
            for o in 0..N {
                acc0[o] = x0.mul_add(wi[o], acc0[o]);
            }
            for o in 0..N {
                acc1[o] = x1.mul_add(wi[o], acc1[o]);
            }
        }
        finish::<N, T>(&mut acc0);
        finish::<N, T>(&mut acc1);
        out[0] = acc0;
        out[1] = acc1;
    }
    if full < m {
        let mut acc = *bias;
        for (wi, &x) in w_rows.iter().zip(&a[full * k..m * k]) {
            for o in 0..N {
                acc[o] = x.mul_add(wi[o], acc[o]);
            }
        }
        finish::<N, T>(&mut acc);
        c[full * N..m * N].copy_from_slice(&acc);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whatever kernel the CPU selects computes each output as the same chain of multiply-adds
    /// as the portable one, so results agree to the bit (a run's numbers do not depend on the
    /// machine's vector width).
    #[test]
    fn the_selected_kernel_matches_the_portable_one_to_the_bit() {
        fn check<const N: usize>(rng: &mut crate::Rng) {
            for (m, k) in [
                (1usize, 3usize),
                (7, 32),
                (8, 4),
                (17, 32),
                (100, 64),
                (33, 13),
            ] {
                let mut a = vec![0.0; m * k];
                let mut w = vec![0.0; k * N];
                let mut b = vec![0.0; N];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut w);
                rng.fill_normal(&mut b);
                let mut fast = vec![0.0; m * N];
                let mut portable = vec![0.0; m * N];
                dense(m, k, N, &a, &w, &b, &mut fast);
                dense_kernel::<N, false>(m, k, &a, &w, &b, &mut portable);
                assert_eq!(fast, portable, "m {m} k {k} n {N}");
            }
        }
        let mut rng = crate::Rng::new(5);
        check::<1>(&mut rng);
        check::<8>(&mut rng);
        check::<16>(&mut rng);
        check::<32>(&mut rng);
        check::<64>(&mut rng);
    }

    /// `tanh` applied by a dense kernel before its store gives what `dense` followed by
    /// `tanh_inplace` gives, to the bit, for every width and kernel (the narrow ones, the wide
    /// AVX-512 one, sgemm's), with row counts that leave every tail of the row blocks.
    #[test]
    fn the_tanh_epilogue_matches_dense_then_tanh_to_the_bit() {
        let mut rng = crate::Rng::new(11);
        for n in [1usize, 3, 8, 16, 32, 64, 100, 128, 256] {
            for m in [1usize, 2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 15, 100] {
                let k = 1 + (m * 7 + n) % 40;
                let mut a = vec![0.0; m * k];
                let mut w = vec![0.0; k * n];
                let mut b = vec![0.0; n];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut w);
                rng.fill_normal(&mut b);
                let mut fused = vec![f32::NAN; m * n];
                dense_with(m, k, n, &a, &w, &b, &mut fused, Epilogue::Tanh);
                let mut apart = vec![f32::NAN; m * n];
                dense(m, k, n, &a, &w, &b, &mut apart);
                super::super::tanh::tanh_inplace(&mut apart);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&fused), bits(&apart), "m {m} k {k} n {n}");
            }
        }
    }

    /// The row blocks' tails: every row count up to two blocks gives the portable kernel's
    /// bits, with and without `tanh`.
    #[test]
    fn every_row_count_matches_the_portable_kernel_to_the_bit() {
        fn check<const N: usize>(rng: &mut crate::Rng) {
            for m in 0..=17 {
                let k = 32;
                let mut a = vec![0.0; m * k];
                let mut w = vec![0.0; k * N];
                let mut b = vec![0.0; N];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut w);
                rng.fill_normal(&mut b);
                for then in [Epilogue::Linear, Epilogue::Tanh] {
                    let mut fast = vec![f32::NAN; m * N];
                    dense_with(m, k, N, &a, &w, &b, &mut fast, then);
                    let mut portable = vec![f32::NAN; m * N];
                    if then == Epilogue::Tanh {
                        dense_kernel::<N, true>(m, k, &a, &w, &b, &mut portable);
                    } else {
                        dense_kernel::<N, false>(m, k, &a, &w, &b, &mut portable);
                    }
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&fast), bits(&portable), "m {m} n {N} {then:?}");
                }
            }
        }
        let mut rng = crate::Rng::new(12);
        check::<16>(&mut rng);
        check::<32>(&mut rng);
        check::<64>(&mut rng);
    }

    /// matrixmultiply's sgemm itself: the reference the products must match to the bit.
    #[allow(clippy::too_many_arguments)]
    fn sgemm(
        shape: (usize, usize, usize),
        a: &[f32],
        a_strides: (usize, usize),
        b: &[f32],
        b_strides: (usize, usize),
        beta: f32,
        c: &mut [f32],
    ) {
        // SAFETY: the callers pass buffers holding every element the strides reach.
        unsafe { super::sgemm(shape, a, a_strides, b, b_strides, beta, c) }
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// `A·B` (from zero and onto `c`), `Aᵀ·B` and `A·Bᵀ`, wherever they do not go to the wide
    /// kernels, give sgemm's bits: with `k` past sgemm's block of 256 (so in two or three
    /// blocks), widths that leave every column remainder, and row counts that leave every row
    /// remainder (on AVX-512, `A·Bᵀ` goes through the tiled transpose, so every edge of its
    /// tiles is here too). With the portable kernels the dense shortcut of `A·B` (widths 8 to
    /// 64, from zero) is the portable loop and the rest is sgemm on both sides; `avx2.rs` holds
    /// its kernel to sgemm's bits whatever `PSQD_KERNELS` selects.
    #[test]
    fn the_products_match_sgemm_to_the_bit() {
        let mut rng = crate::Rng::new(14);
        for (m, k) in [
            (1usize, 1usize),
            (5, 2),
            (6, 9),
            (7, 64),
            (13, 300),
            (32, 520),
            (9, 700),
            (11, 256),
        ] {
            for n in [1usize, 2, 3, 9, 16, 17, 33, 64, 65, 100, 128, 256] {
                let mut a = vec![0.0; m * k];
                let mut b = vec![0.0; k * n];
                let mut c0 = vec![0.0; m * n];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut b);
                rng.fill_normal(&mut c0);
                let what = format!("m {m} k {k} n {n}");
                for beta in [0.0, 1.0] {
                    let (mut ours, mut theirs) = (c0.clone(), c0.clone());
                    gemm_nn(m, k, n, &a, &b, beta, &mut ours);
                    sgemm((m, k, n), &a, (k, 1), &b, (n, 1), beta, &mut theirs);
                    assert_eq!(bits(&ours), bits(&theirs), "nn, beta {beta}, {what}");
                }
                // Aᵀ·B with A stored k×m.
                let at = transpose(m, k, &a);
                let (mut ours, mut theirs) = (vec![f32::NAN; m * n], vec![0.0; m * n]);
                gemm_tn(m, k, n, &at, &b, 0.0, &mut ours);
                sgemm((m, k, n), &at, (1, m), &b, (n, 1), 0.0, &mut theirs);
                assert_eq!(bits(&ours), bits(&theirs), "tn, {what}");
                // A·Bᵀ with B stored n×k (k of 256 and of 64: the wide layers' and the
                // narrow ones' input gradients).
                let bt = transpose(k, n, &b);
                let (mut ours, mut theirs) = (vec![f32::NAN; m * n], vec![0.0; m * n]);
                gemm_nt(m, k, n, &a, &bt, 0.0, &mut ours);
                sgemm((m, k, n), &a, (k, 1), &bt, (1, k), 0.0, &mut theirs);
                assert_eq!(bits(&ours), bits(&theirs), "nt, {what}");
            }
        }
    }

    /// A dense layer of any width but the narrow ones (8 to 64, which have their own kernels
    /// and bits, held to the portable kernel's above) gives, under any kernels, the bits of
    /// copying the bias into every row, sgemm onto it and `tanh_inplace`: so a 256-wide net
    /// computes the same under the AVX-512, the AVX2 and the portable kernels (CI runs this
    /// under each). `k` in one and two of sgemm's blocks; with and without `tanh`.
    #[test]
    fn wide_layers_are_bias_then_sgemm_then_tanh_under_any_kernels() {
        let mut rng = crate::Rng::new(24);
        for (m, k) in [(1usize, 1usize), (7, 9), (13, 256), (6, 300)] {
            for n in [3usize, 24, 100, 128, 136, 256] {
                let (mut a, mut w, mut bias) = (vec![0.0; m * k], vec![0.0; k * n], vec![0.0; n]);
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut w);
                rng.fill_normal(&mut bias);
                for then in [Epilogue::Tanh, Epilogue::Linear] {
                    let mut ours = vec![f32::NAN; m * n];
                    dense_with(m, k, n, &a, &w, &bias, &mut ours, then);
                    let mut theirs: Vec<f32> = bias.iter().copied().cycle().take(m * n).collect();
                    sgemm((m, k, n), &a, (k, 1), &w, (n, 1), 1.0, &mut theirs);
                    if then == Epilogue::Tanh {
                        super::super::tanh::tanh_inplace(&mut theirs);
                    }
                    assert_eq!(bits(&ours), bits(&theirs), "{then:?}, m {m} k {k} n {n}");
                }
            }
        }
    }

    /// A product from zero gives sgemm's bits where the dense kernels take it over, and is
    /// sgemm's own elsewhere.
    #[test]
    fn the_product_without_packing_matches_sgemm_to_the_bit() {
        let mut rng = crate::Rng::new(13);
        for n in [1usize, 8, 16, 24, 32, 64, 128, 256] {
            for (m, k) in [
                (1usize, 1usize),
                (100, 2),
                (400, 2),
                (13, 3),
                (9, 6),
                (5, 300),
            ] {
                let mut a = vec![0.0; m * k];
                let mut b = vec![0.0; k * n];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut b);
                let mut ours = vec![f32::NAN; m * n];
                gemm_nn(m, k, n, &a, &b, 0.0, &mut ours);
                let mut theirs = vec![f32::NAN; m * n];
                sgemm((m, k, n), &a, (k, 1), &b, (n, 1), 0.0, &mut theirs);
                assert_eq!(bits(&ours), bits(&theirs), "m {m} k {k} n {n}");
            }
        }
    }

    #[test]
    fn an_empty_inner_dimension_gives_the_bias() {
        let bias = [1.0f32, -2.0, 3.0, 0.5, 0.0, 7.0, -1.0, 2.0];
        for m in [0usize, 1, 2, 5] {
            let mut c = vec![f32::NAN; m * 8];
            dense_kernel::<8, false>(m, 0, &[], &[], &bias, &mut c);
            assert!(c.chunks_exact(8).all(|row| row == bias), "m {m}");
        }
    }

    /// The `cols × rows` transpose of the row-major `rows × cols` matrix `x`.
    fn transpose(rows: usize, cols: usize, x: &[f32]) -> Vec<f32> {
        let mut t = vec![0.0; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = x[r * cols + c];
            }
        }
        t
    }

    /// `C = A·B`, `Aᵀ·B` and `A·Bᵀ` against f64 sums, at the arm's widths and at shapes whose
    /// rows and columns leave remainders in every block (whichever kernels the CPU selects).
    #[test]
    fn wide_products_match_f64_sums_with_every_remainder() {
        let mut rng = crate::Rng::new(8);
        let close = |got: f32, want: f64| (got as f64 - want).abs() < 1e-4 * (1.0 + want.abs());
        for (m, k, n) in [
            (100usize, 256usize, 256usize),
            (9, 100, 256),
            (7, 256, 9),
            (13, 144, 208),
            (1, 128, 128),
        ] {
            let mut a = vec![0.0; m * k];
            let mut b = vec![0.0; k * n];
            rng.fill_normal(&mut a);
            rng.fill_normal(&mut b);
            let mut bias = vec![0.0; n];
            rng.fill_normal(&mut bias);
            // A·B in f64, and each product checked against it (plus `bias` where given).
            let exact = |r: usize, o: usize| {
                (0..k)
                    .map(|i| a[r * k + i] as f64 * b[i * n + o] as f64)
                    .sum::<f64>()
            };
            let check = |what: &str, c: &[f32], bias: Option<&[f32]>| {
                for r in 0..m {
                    for o in 0..n {
                        let want = exact(r, o) + bias.map_or(0.0, |b| b[o] as f64);
                        assert!(
                            close(c[r * n + o], want),
                            "{what} {m}×{k}×{n} at ({r}, {o})"
                        );
                    }
                }
            };
            let mut c = vec![f32::NAN; m * n];
            dense(m, k, n, &a, &b, &bias, &mut c);
            check("dense", &c, Some(&bias));
            // Aᵀ·B with A stored k×m: the same A read as its transpose.
            let at = transpose(m, k, &a);
            c.fill(f32::NAN);
            gemm_tn(m, k, n, &at, &b, 0.0, &mut c);
            check("tn", &c, None);
            // A·Bᵀ with B stored n×k.
            let bt = transpose(k, n, &b);
            c.fill(f32::NAN);
            gemm_nt(m, k, n, &a, &bt, 0.0, &mut c);
            check("nt", &c, None);
        }
    }

    /// The FMA copy the CPU selects gives the portable loop's bits (each step one rounding), for
    /// any width and input count, and only the first `x.len()` rows of `w` are read.
    #[test]
    fn row_times_is_the_portable_loop_to_the_bit() {
        let mut rng = crate::Rng::new(8);
        for (k, n) in [
            (0usize, 5usize),
            (1, 1),
            (2, 32),
            (3, 17),
            (6, 64),
            (9, 100),
        ] {
            let mut x = vec![0.0; k];
            let mut w = vec![0.0; (k + 1) * n];
            let mut start = vec![0.0; n];
            rng.fill_normal(&mut x);
            rng.fill_normal(&mut w);
            rng.fill_normal(&mut start);
            w[k * n..].fill(f32::NAN);
            let mut got = start.clone();
            row_times(&x, &w, &mut got);
            let mut want = start.clone();
            for i in 0..k {
                for o in 0..n {
                    want[o] = x[i].mul_add(w[i * n + o], want[o]);
                }
            }
            assert_eq!(
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "k {k}, n {n}"
            );
            if k > 0 {
                let hand: f32 = start[0] + (0..k).map(|i| x[i] * w[i * n]).sum::<f32>();
                assert!(
                    (got[0] - hand).abs() < 1e-4,
                    "k {k}: {} against {hand}",
                    got[0]
                );
            }
        }
    }

    #[test]
    #[should_panic(expected = "row_times: 5 weights for 2 inputs and 3 outputs")]
    fn row_times_refuses_too_few_weights() {
        row_times(&[1.0, 2.0], &[0.0; 5], &mut [0.0; 3]);
    }

    #[test]
    fn dense_kernels_match_sgemm_for_every_width() {
        let mut rng = crate::Rng::new(2);
        for n in [1usize, 3, 8, 16, 32, 64, 100] {
            for (m, k) in [(1usize, 1usize), (7, 5), (13, 32), (400, 34), (9, 9)] {
                let mut a = vec![0.0; m * k];
                let mut w = vec![0.0; k * n];
                let mut b = vec![0.0; n];
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut w);
                rng.fill_normal(&mut b);
                let mut c = vec![0.0; m * n];
                dense(m, k, n, &a, &w, &b, &mut c);
                for r in 0..m {
                    for o in 0..n {
                        let want: f64 = b[o] as f64
                            + (0..k)
                                .map(|i| a[r * k + i] as f64 * w[i * n + o] as f64)
                                .sum::<f64>();
                        assert!(
                            (c[r * n + o] as f64 - want).abs() < 1e-4 * (1.0 + want.abs()),
                            "m {m} k {k} n {n}"
                        );
                    }
                }
            }
        }
    }
}
