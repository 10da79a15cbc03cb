//! A small deterministic generator (SplitMix64): the sweep's draws depend on nothing but the
//! scenario's seed, on every machine and thread count.

/// SplitMix64 (Steele, Lea, Flood 2014): 64 bits of state, passes BigCrush, and its
/// output function is a good seed mixer on its own.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

/// The SplitMix64 output function: a bijective mix of one word.
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of scenario `index` of a sweep with seed `sweep_seed`. A scenario is a function
/// of its own seed alone, so `--only SEED` reruns it without the rest of the sweep.
pub fn scenario_seed(sweep_seed: u64, index: u64) -> u64 {
    mix(sweep_seed ^ mix(index.wrapping_add(0x9e37_79b9_7f4a_7c15)))
}

impl Rng {
    /// A generator whose whole sequence is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Rng { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix(self.state)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi] (exactly lo when lo == hi).
    pub fn uniform(&mut self, [lo, hi]: [f64; 2]) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in [lo, hi].
    pub fn int(&mut self, [lo, hi]: [u32; 2]) -> u32 {
        let span = u64::from(hi.saturating_sub(lo)) + 1;
        lo + (self.next_u64() % span) as u32
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_stay_in_range_and_cover_it() {
        let mut r = Rng::new(7);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut ints = [0u32; 4];
        for _ in 0..20_000 {
            let x = r.uniform([-2.0, 3.0]);
            assert!((-2.0..=3.0).contains(&x));
            lo = lo.min(x);
            hi = hi.max(x);
            ints[(r.int([1, 4]) - 1) as usize] += 1;
        }
        assert!(lo < -1.99 && hi > 2.99, "{lo} {hi}");
        // Each of 1..=4 within 5 % of a quarter.
        for c in ints {
            assert!((c as f64 / 5000.0 - 1.0).abs() < 0.05, "{ints:?}");
        }
        assert_eq!(r.uniform([0.5, 0.5]), 0.5);
    }

    #[test]
    fn scenario_seeds_are_distinct_and_depend_on_the_sweep_seed() {
        let a: Vec<u64> = (0..1000).map(|i| scenario_seed(1, i)).collect();
        let mut sorted = a.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), a.len());
        assert_ne!(scenario_seed(1, 0), scenario_seed(2, 0));
    }
}
