//! A small, seedable, allocation-free random number generator.
//!
//! Determinism is a contract in psqd (same seed → same bytes), so the generator is written out
//! here rather than borrowed from a crate whose stream may change between versions:
//! xoshiro256++ seeded through SplitMix64, with Box–Muller normals.

/// xoshiro256++ (Blackman & Vigna), 256 bits of state, period 2^256 − 1.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
    /// Second Box–Muller normal, kept so that normals cost one transcendental pair per two draws.
    spare_normal: Option<u64>,
}

/// SplitMix64 step: used to expand a 64-bit seed into the xoshiro state and to derive streams.
#[inline]
pub fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator whose whole stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
        ];
        Self {
            s,
            spare_normal: None,
        }
    }

    /// An independent generator for sub-stream `stream` of `seed` (actor `j`, subtask `i`, …).
    pub fn derive(seed: u64, stream: u64) -> Self {
        let mut x = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        Self::new(splitmix64(&mut x))
    }

    /// Bytes in [`to_bytes`](Self::to_bytes): the four state words, a flag and the spare normal.
    pub const STATE_BYTES: usize = 41;

    /// The whole generator state (little endian), so a checkpoint can resume the exact stream.
    pub fn to_bytes(&self) -> [u8; Self::STATE_BYTES] {
        let mut out = [0u8; Self::STATE_BYTES];
        for (chunk, w) in out[..32].chunks_exact_mut(8).zip(self.s) {
            chunk.copy_from_slice(&w.to_le_bytes());
        }
        if let Some(bits) = self.spare_normal {
            out[32] = 1;
            out[33..].copy_from_slice(&bits.to_le_bytes());
        }
        out
    }

    /// The generator [`to_bytes`](Self::to_bytes) wrote; `None` for a wrong length, a flag other
    /// than 0/1, or the all-zero state (a fixed point xoshiro never reaches).
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != Self::STATE_BYTES {
            return None;
        }
        let word = |i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&bytes[i..i + 8]);
            u64::from_le_bytes(w)
        };
        let s = [word(0), word(8), word(16), word(24)];
        if s == [0; 4] {
            return None;
        }
        let spare_normal = match bytes[32] {
            0 if bytes[33..].iter().all(|&b| b == 0) => None,
            1 => Some(word(33)),
            _ => return None,
        };
        Some(Self { s, spare_normal })
    }

    /// Next 64 uniformly distributed bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 53 bits of precision.
    #[inline]
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[0, 1)` with 24 bits of precision.
    #[inline]
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u32 << 24) as f32)
    }

    /// Uniform in `[lo, hi)`.
    #[inline]
    pub fn uniform_range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform_f32()
    }

    /// Uniform integer in `[0, n)` (Lemire's multiply-shift; bias below 2^-32 for n < 2^32).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        debug_assert!(n > 0, "below(0) has no valid output");
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// Standard normal N(0, 1) in f64 (Box–Muller, both outputs used).
    #[inline]
    pub fn normal_f64(&mut self) -> f64 {
        if let Some(bits) = self.spare_normal.take() {
            return f64::from_bits(bits);
        }
        // 1 − u is in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.uniform_f64();
        let u2 = self.uniform_f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (sin, cos) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some((r * sin).to_bits());
        r * cos
    }

    /// Standard normal N(0, 1) in f32.
    #[inline]
    pub fn normal_f32(&mut self) -> f32 {
        self.normal_f64() as f32
    }

    /// Fills `out` with independent N(0, 1) values.
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        for x in out {
            *x = self.normal_f32();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        for _ in 0..1000 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert_ne!(Rng::new(1).next_u64(), Rng::new(2).next_u64());
        assert_ne!(Rng::derive(7, 0).next_u64(), Rng::derive(7, 1).next_u64());
    }

    /// Mid-stream (with and without a spare normal) the bytes restore the exact generator.
    #[test]
    fn state_bytes_round_trip_and_reject_bad_input() {
        let mut r = Rng::new(11);
        for _ in 0..2 {
            r.normal_f64();
            let mut back = Rng::from_bytes(&r.to_bytes()).unwrap();
            assert_eq!(back, r);
            for _ in 0..10 {
                assert_eq!(back.normal_f64().to_bits(), r.normal_f64().to_bits());
            }
        }
        let bytes = r.to_bytes();
        assert!(Rng::from_bytes(&bytes[..40]).is_none());
        assert!(Rng::from_bytes(&[0u8; Rng::STATE_BYTES]).is_none());
        let mut flag = bytes;
        flag[32] = 2;
        assert!(Rng::from_bytes(&flag).is_none());
    }

    #[test]
    fn uniform_moments() {
        let mut r = Rng::new(3);
        let n = 200_000;
        let (mut sum, mut sq) = (0.0f64, 0.0f64);
        for _ in 0..n {
            let u = r.uniform_f64();
            assert!((0.0..1.0).contains(&u));
            sum += u;
            sq += u * u;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!((mean - 0.5).abs() < 5e-3, "mean {mean}");
        assert!((var - 1.0 / 12.0).abs() < 2e-3, "var {var}");
    }

    #[test]
    fn normal_moments() {
        let mut r = Rng::new(5);
        let n = 200_000;
        let (mut sum, mut sq, mut quad) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let z = r.normal_f64();
            sum += z;
            sq += z * z;
            quad += z * z * z * z;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        let kurt = quad / n as f64;
        assert!(mean.abs() < 1e-2, "mean {mean}");
        assert!((var - 1.0).abs() < 2e-2, "var {var}");
        assert!((kurt - 3.0).abs() < 0.1, "fourth moment {kurt}");
    }

    #[test]
    fn below_covers_range_uniformly() {
        let mut r = Rng::new(9);
        let mut counts = [0usize; 7];
        for _ in 0..70_000 {
            counts[r.below(7)] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
    }
}
