//! The proptest config of every fuzz target in the workspace (included by path from each
//! crate's `tests/fuzz.rs`).

use proptest::test_runner::{Config, RngSeed};

/// `cases` cases from a fixed seed, so CI runs the same inputs every time;
/// `PROPTEST_CASES` / `PROPTEST_RNG_SEED` explore further.
pub fn fixed_seed(cases: u32) -> Config {
    let from_env = Config::default();
    Config {
        cases: if std::env::var_os("PROPTEST_CASES").is_some() { from_env.cases } else { cases },
        rng_seed: if std::env::var_os("PROPTEST_RNG_SEED").is_some() {
            from_env.rng_seed
        } else {
            RngSeed::Fixed(20_261_216)
        },
        failure_persistence: None,
        ..from_env
    }
}
