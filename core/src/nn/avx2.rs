//! AVX2+FMA kernels for the products that sgemm took on CPUs without AVX-512: sgemm's arithmetic
//! without its packing, 8 lanes wide, and the 8×8 tiled transpose that lays out `Bᵀ` for it
//! (AVX instructions only, so the AVX-512 path uses it too).
//!
//! matrixmultiply's sgemm packs both operands into a buffer it allocates on every call; at the
//! nets' sizes (inner dimensions of 32 to 256, a few dozen rows) that packing cost more than
//! the multiply-adds. Its FMA kernel sums `k` in blocks of [`SGEMM_KC`]: within a block each
//! output's products are multiply-added in order from +0, and the block's sum is stored, or
//! added to what the output holds. [`sgemm_order`] gives every output the same operations in
//! the same order, reading the operands where they lie, so the two agree to the bit (tested
//! below against sgemm). Callers check AVX2 and FMA at run time.

use std::arch::x86_64::*;

/// Where [`sgemm_order`] starts each output: from nothing (sgemm's `beta = 0`), from what `c`
/// already holds (`beta = 1`), or from a row every output row shares (a dense layer's bias, as
/// if it had been copied into `c` first: the same operations, without the copy).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Start<'a> {
    Zero,
    C,
    Row(&'a [f32]),
}

/// How one block of `k` meets the output: stored as it is, added to what `c` holds, or added
/// to the start row (its columns from the block's first on).
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum Meet {
    Store,
    AddC,
    AddRow(*const f32),
}

impl Meet {
    /// How block `k0` (its first index) meets the outputs from column `j` on, for outputs that
    /// start at `start`.
    pub(super) fn of(k0: usize, start: Start<'_>, j: usize) -> Meet {
        match start {
            _ if k0 > 0 => Meet::AddC,
            Start::Zero => Meet::Store,
            Start::C => Meet::AddC,
            Start::Row(row) => Meet::AddRow(row[j..].as_ptr()),
        }
    }
}

/// The k-blocks of matrixmultiply's sgemm (its `S_KC`): it sums `k` in blocks of this many.
pub(super) const SGEMM_KC: usize = 256;

/// The first `n` of 8 lanes, as the mask `_mm256_maskload_ps` takes (`n ≤ 8`).
#[inline]
#[target_feature(enable = "avx2")]
fn first_lanes(n: usize) -> __m256i {
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lane)
}

/// `R` rows by `8·L` columns of one k-block of [`sgemm_order`]: the `kb` products of each
/// output multiply-added in order from +0, then met with the output as `meet` says, then
/// (`tanh`, on the last block) [`tanh8`]. With `MASKED` (and `L = 1`) only the lanes of `mask`
/// are read and written.
///
/// # Safety
/// The CPU supports AVX2 and FMA, and every offset the strides reach for `r < R`, `i < kb` and
/// the (masked) columns lies inside the caller's buffers.
#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // a GEMM block: three operands with their strides
unsafe fn sgemm_block<const L: usize, const R: usize, const MASKED: bool>(
    kb: usize,
    a: *const f32,
    (ars, acs): (usize, usize),
    b: *const f32,
    ldb: usize,
    mask: __m256i,
    (meet, tanh): (Meet, bool),
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY (every pointer below): the caller guarantees the offsets (a start row's too);
    // masked lanes are not touched.
    let load = |p: *const f32| unsafe {
        if MASKED {
            _mm256_maskload_ps(p, mask)
        } else {
            _mm256_loadu_ps(p)
        }
    };
    let mut acc = [[_mm256_setzero_ps(); L]; R];
    for i in 0..kb {
        let mut bi = [_mm256_setzero_ps(); L];
        for (j, v) in bi.iter_mut().enumerate() {
            *v = load(unsafe { b.add(i * ldb + 8 * j) });
        }
        for (rr, acc_r) in acc.iter_mut().enumerate() {
            let x = _mm256_set1_ps(unsafe { *a.add(rr * ars + i * acs) });
            for j in 0..L {
                acc_r[j] = _mm256_fmadd_ps(x, bi[j], acc_r[j]);
            }
        }
    }
    for (rr, acc_r) in acc.iter().enumerate() {
        for (j, &v) in acc_r.iter().enumerate() {
            let p = unsafe { c.add(rr * ldc + 8 * j) };
            let v = match meet {
                Meet::Store => v,
                Meet::AddC => _mm256_add_ps(v, load(p)),
                Meet::AddRow(row) => _mm256_add_ps(v, load(unsafe { row.add(8 * j) })),
            };
            let v = if tanh { tanh8(v) } else { v };
            unsafe {
                if MASKED {
                    _mm256_maskstore_ps(p, mask, v)
                } else {
                    _mm256_storeu_ps(p, v)
                }
            };
        }
    }
}

/// `c (m×n) = start + A·B` by sgemm's arithmetic, without its packing: `A` (`m×k`) read
/// through the strides `(ars, acs)`, `B` row-major with rows `ldb` apart, `c` row-major `m×n`;
/// with `tanh`, [`tanh8`] of each output after its last block, before it is stored (the bits of
/// `tanh_inplace` on the product). Panels of 16 columns (6 rows × 2 registers: 12
/// accumulators of AVX2's 16 registers), then of 8, then the last columns masked.
///
/// # Safety
/// The CPU supports AVX2 and FMA; `k > 0`; `A` holds every `a[r·ars + i·acs]` for `r < m`,
/// `i < k`; `b` every `b[i·ldb + j]` for `i < k`, `j < n`; `c.len() ≥ m·n`; a start row has
/// `n` values.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // the shape, three operands and their strides
pub(super) unsafe fn sgemm_order(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    strides: (usize, usize),
    b: &[f32],
    ldb: usize,
    start: Start<'_>,
    tanh: bool,
    c: &mut [f32],
) {
    debug_assert!(k > 0 && c.len() >= m * n);
    debug_assert!(!matches!(start, Start::Row(row) if row.len() < n));
    let (ars, acs) = strides;
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let all = first_lanes(8);
    let mut k0 = 0;
    // SAFETY (every call): offsets stay inside the buffers as the contract above states.
    while k0 < k {
        let kb = SGEMM_KC.min(k - k0);
        let last = tanh && k0 + kb == k;
        let (ak, bk) = unsafe { (ap.add(k0 * acs), bp.add(k0 * ldb)) };
        let mut j = 0;
        while j < n {
            let meet = (Meet::of(k0, start, j), last);
            let (bj, left) = (unsafe { bk.add(j) }, n - j);
            let mask = first_lanes(left.min(8));
            let mut r = 0;
            while r < m {
                let (ar, cr) = unsafe { (ak.add(r * ars), cp.add(r * n + j)) };
                let s = (ars, acs);
                let rows = match (left, m - r) {
                    (16.., 6..) => {
                        unsafe { sgemm_block::<2, 6, false>(kb, ar, s, bj, ldb, all, meet, cr, n) };
                        6
                    }
                    (16.., _) => {
                        unsafe { sgemm_block::<2, 1, false>(kb, ar, s, bj, ldb, all, meet, cr, n) };
                        1
                    }
                    (8.., 8..) => {
                        unsafe { sgemm_block::<1, 8, false>(kb, ar, s, bj, ldb, all, meet, cr, n) };
                        8
                    }
                    (8.., _) => {
                        unsafe { sgemm_block::<1, 1, false>(kb, ar, s, bj, ldb, all, meet, cr, n) };
                        1
                    }
                    (_, 8..) => {
                        unsafe { sgemm_block::<1, 8, true>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        8
                    }
                    (_, _) => {
                        unsafe { sgemm_block::<1, 1, true>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        1
                    }
                };
                r += rows;
            }
            j += match left {
                16.. => 16,
                8.. => 8,
                _ => left,
            };
        }
        k0 += kb;
    }
}

/// `tanh_f32` of `rational.rs` on 8 lanes, operation for operation (as `avx512::tanh16`), so
/// its bits are the scalar function's.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) fn tanh8(x: __m256) -> __m256 {
    use super::rational::coef::*;
    // `clamp`: NaN stays NaN (`max`/`min` return their second operand when either is NaN).
    let x = _mm256_min_ps(
        _mm256_set1_ps(CLAMP),
        _mm256_max_ps(_mm256_set1_ps(-CLAMP), x),
    );
    let x2 = _mm256_mul_ps(x, x);
    let mut p = _mm256_fmadd_ps(x2, _mm256_set1_ps(A13), _mm256_set1_ps(A11));
    for c in [A9, A7, A5, A3, A1] {
        p = _mm256_fmadd_ps(x2, p, _mm256_set1_ps(c));
    }
    p = _mm256_mul_ps(p, x);
    let mut q = _mm256_fmadd_ps(x2, _mm256_set1_ps(B6), _mm256_set1_ps(B4));
    q = _mm256_fmadd_ps(x2, q, _mm256_set1_ps(B2));
    q = _mm256_fmadd_ps(x2, q, _mm256_set1_ps(B0));
    _mm256_div_ps(p, q)
}

/// `dst (cols×rows) = srcᵀ` for a row-major `src (rows×cols)`: 8×8 tiles through the AVX
/// registers (unpack, shuffle, swap the lanes), the edges one by one.
///
/// # Safety
/// The CPU supports AVX, `src.len() ≥ rows·cols` and `dst.len() ≥ rows·cols`.
#[target_feature(enable = "avx")]
pub(super) unsafe fn transpose(rows: usize, cols: usize, src: &[f32], dst: &mut [f32]) {
    debug_assert!(src.len() >= rows * cols && dst.len() >= rows * cols);
    let (r8, c8) = (rows - rows % 8, cols - cols % 8);
    let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
    // SAFETY (every pointer below): tiles start below (r8, c8), so their 8 rows and 8 columns
    // lie inside both buffers.
    for i in (0..r8).step_by(8) {
        for j in (0..c8).step_by(8) {
            let mut r = [_mm256_setzero_ps(); 8];
            for (t, v) in r.iter_mut().enumerate() {
                *v = unsafe { _mm256_loadu_ps(s.add((i + t) * cols + j)) };
            }
            let t0 = _mm256_unpacklo_ps(r[0], r[1]);
            let t1 = _mm256_unpackhi_ps(r[0], r[1]);
            let t2 = _mm256_unpacklo_ps(r[2], r[3]);
            let t3 = _mm256_unpackhi_ps(r[2], r[3]);
            let t4 = _mm256_unpacklo_ps(r[4], r[5]);
            let t5 = _mm256_unpackhi_ps(r[4], r[5]);
            let t6 = _mm256_unpacklo_ps(r[6], r[7]);
            let t7 = _mm256_unpackhi_ps(r[6], r[7]);
            let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
            let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
            let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
            let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
            let out = [
                _mm256_permute2f128_ps::<0x20>(u0, u4),
                _mm256_permute2f128_ps::<0x20>(u1, u5),
                _mm256_permute2f128_ps::<0x20>(u2, u6),
                _mm256_permute2f128_ps::<0x20>(u3, u7),
                _mm256_permute2f128_ps::<0x31>(u0, u4),
                _mm256_permute2f128_ps::<0x31>(u1, u5),
                _mm256_permute2f128_ps::<0x31>(u2, u6),
                _mm256_permute2f128_ps::<0x31>(u3, u7),
            ];
            for (t, v) in out.iter().enumerate() {
                unsafe { _mm256_storeu_ps(d.add((j + t) * rows + i), *v) };
            }
        }
    }
    for r in 0..rows {
        let cols_left = if r < r8 { c8..cols } else { 0..cols };
        for c in cols_left {
            dst[c * rows + r] = src[r * cols + c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// These tests call the 8-lane kernels themselves, whatever `PSQD_KERNELS` says, so on a
    /// CPU without AVX2 and FMA they fail rather than pass untried.
    fn needs_avx2_and_fma() {
        assert!(
            std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
            "this test needs a CPU with AVX2 and FMA"
        );
    }

    /// This kernel against matrixmultiply's sgemm on `A·B` and `Aᵀ·B`, from zero and onto `c`,
    /// with `k` in one, two and three of sgemm's blocks, widths that end in every masked tail
    /// (0 to 7 columns) after panels of 16 and of 8, and heights that leave whole blocks of 6
    /// and 8 rows and single rows after them (tall ones too, with `k` past a block). Whatever
    /// `PSQD_KERNELS` says: this calls the kernel itself, so it fails on a CPU without AVX2 and
    /// FMA rather than pass untried.
    #[test]
    fn the_8_lane_product_matches_sgemm_to_the_bit() {
        needs_avx2_and_fma();
        let mut rng = crate::Rng::new(15);
        for (m, k) in [
            (1usize, 1usize),
            (5, 2),
            (7, 33),
            (13, 256),
            (9, 300),
            (32, 520),
            (17, 64),
            (96, 40),
            (101, 300),
        ] {
            for n in [
                1usize, 2, 3, 5, 6, 7, 8, 9, 13, 15, 16, 17, 24, 31, 33, 64, 100, 136, 263,
            ] {
                let (mut a, mut b, mut c0) = (vec![0.0; m * k], vec![0.0; k * n], vec![0.0; m * n]);
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut b);
                rng.fill_normal(&mut c0);
                for (start, beta) in [(Start::Zero, 0.0), (Start::C, 1.0)] {
                    for (strides, what) in [((k, 1), "A·B"), ((1, m), "Aᵀ·B")] {
                        let (mut ours, mut theirs) = (c0.clone(), c0.clone());
                        // SAFETY: the CPU has AVX2 and FMA (asserted) and the buffers hold
                        // every element the strides reach (A has m·k values either way).
                        unsafe {
                            sgemm_order(m, k, n, &a, strides, &b, n, start, false, &mut ours);
                            super::super::gemm::sgemm(
                                (m, k, n),
                                &a,
                                strides,
                                &b,
                                (n, 1),
                                beta,
                                &mut theirs,
                            );
                        }
                        assert_eq!(
                            bits(&ours),
                            bits(&theirs),
                            "{what}, {start:?}, m {m} k {k} n {n}"
                        );
                    }
                }
            }
        }
    }

    /// From a start row (a bias) and with `tanh` after the last block, the kernel gives what
    /// copying the row into every output row, sgemm onto it and `tanh_f32` of each give, with
    /// `k` in one and in two blocks and every kind of panel and tail.
    #[test]
    fn the_8_lane_product_from_a_row_with_tanh_is_copy_add_then_tanh() {
        needs_avx2_and_fma();
        let mut rng = crate::Rng::new(16);
        for (m, k) in [(1usize, 1usize), (7, 9), (13, 256), (9, 300)] {
            for n in [3usize, 8, 13, 16, 24, 100, 128, 263] {
                let (mut a, mut b, mut row) = (vec![0.0; m * k], vec![0.0; k * n], vec![0.0; n]);
                rng.fill_normal(&mut a);
                rng.fill_normal(&mut b);
                rng.fill_normal(&mut row);
                let mut theirs: Vec<f32> = row.iter().copied().cycle().take(m * n).collect();
                let mut ours = vec![f32::NAN; m * n];
                // SAFETY: the CPU has AVX2 and FMA (asserted) and the buffers fit.
                unsafe {
                    sgemm_order(
                        m,
                        k,
                        n,
                        &a,
                        (k, 1),
                        &b,
                        n,
                        Start::Row(&row),
                        true,
                        &mut ours,
                    );
                    super::super::gemm::sgemm((m, k, n), &a, (k, 1), &b, (n, 1), 1.0, &mut theirs);
                }
                theirs
                    .iter_mut()
                    .for_each(|x| *x = super::super::rational::tanh_f32(*x));
                assert_eq!(bits(&ours), bits(&theirs), "m {m} k {k} n {n}");
            }
        }
    }

    /// [`tanh8`] is the scalar function to the bit, NaN, infinities and signed zeros included.
    #[test]
    fn the_8_lane_tanh_is_the_scalar_one() {
        needs_avx2_and_fma();
        let mut xs: Vec<f32> = (0..=80_000).map(|i| -10.0 + i as f32 / 4_000.0).collect();
        xs.extend([0.0, -0.0, 1e-30, -1e-30, f32::MAX, f32::MIN, f32::INFINITY]);
        xs.extend([
            f32::NEG_INFINITY,
            f32::NAN,
            7.998_811_7,
            7.998_812,
            -7.998_812,
        ]);
        while !xs.len().is_multiple_of(8) {
            xs.push(0.5);
        }
        for chunk in xs.chunks_exact(8) {
            let mut got = [0.0f32; 8];
            // SAFETY: AVX2 and FMA (asserted); 8 values in, 8 out.
            unsafe { _mm256_storeu_ps(got.as_mut_ptr(), tanh8(_mm256_loadu_ps(chunk.as_ptr()))) };
            for (g, &x) in got.iter().zip(chunk) {
                let want = super::super::rational::tanh_f32(x);
                assert_eq!(
                    g.to_bits(),
                    want.to_bits(),
                    "tanh({x:e}): {g:e} against {want:e}"
                );
            }
        }
    }

    #[test]
    fn the_tiled_transpose_is_the_transpose() {
        assert!(
            std::is_x86_feature_detected!("avx"),
            "this test needs a CPU with AVX"
        );
        for (rows, cols) in [(0usize, 3usize), (1, 1), (8, 8), (9, 17), (16, 8), (23, 40)] {
            let src: Vec<f32> = (0..rows * cols).map(|x| x as f32).collect();
            let mut dst = vec![f32::NAN; rows * cols];
            // SAFETY: the CPU has AVX (asserted) and both buffers hold rows·cols values.
            unsafe { transpose(rows, cols, &src, &mut dst) };
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        dst[c * rows + r],
                        src[r * cols + c],
                        "{rows}×{cols} at ({r}, {c})"
                    );
                }
            }
        }
    }
}
