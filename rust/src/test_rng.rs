//! The tests' random numbers: Knuth's MMIX linear congruential generator, so that the kernels'
//! tests need no crate and every run draws the same numbers.

/// The generator's state; each draw advances it once.
pub struct Lcg(pub u64);

impl Lcg {
    /// The next state (all 64 bits; the low ones are weak, so callers take high bits).
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0
    }

    /// Uniform in [0, 1), from the top 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}
