//! rhpipe's generic engine. It knows stages, items (identities with their expressions),
//! config, cache keys, Parquet shards and a local executor — nothing about meshes or
//! images, which live in the `rhpipe-stages` and `rhpipe-eval` crates.
//!
//! | module        | job                                                         |
//! |---------------|-------------------------------------------------------------|
//! | `stage`       | the [`Stage`] trait a stage implements                      |
//! | `cache_key`   | stable hashing ([`CacheKey`]) for keys                      |
//! | `config`      | the layered config tree (defaults, manifest, overrides)     |
//! | `overrides`   | the Hydra override grammar                                  |
//! | `shard`       | the identity -> shard partition rule                        |
//! | `store`       | the on-disk cache layout and atomic Parquet writes          |
//! | `streamed`    | upstream columns read one value at a time                   |
//! | `verification`| a shard's tables checked against its record, memoized       |
//! | `fingerprint` | memoized SHA-256 of input files                             |
//! | `plan`        | keys, freshness and stale causes                            |
//! | `engine`      | running a plan on a rayon pool                              |
//! | `rejections`  | the `rejections` table                                      |
//! | `names`       | names safe to become path parts, paths kept under a root    |

pub mod cache_key;
pub mod config;
pub mod context;
pub mod engine;
pub mod error;
pub mod fingerprint;
pub mod layout;
pub mod names;
pub mod overrides;
pub mod plan;
pub mod registry;
pub mod rejections;
pub mod shard;
pub mod stage;
pub mod store;
pub mod streamed;
pub mod verification;

pub use cache_key::{cache_digest, CacheKey, KeyHasher};
pub use config::ConfigTree;
pub use context::{RunContext, ShardContext, UndeclaredStreamed, UndeclaredUpstream, Vocabulary};
pub use engine::{Engine, PendingStage, RunOptions, StageOutcome, StagePlan, StageReport, Totals};
pub use error::{ConfigError, EngineError, StageError, StagePhase};
pub use plan::{Freshness, StaleCause};
pub use registry::{EngineConfig, Registry};
pub use shard::{shard_of, ShardSpec};
pub use stage::{Discovery, Item, Rejection, ShardOutput, Stage, StageKind, EXPRESSION_COLUMN, IDENTITY_COLUMN};

/// Re-exported so stages build tables with the same arrow version as the engine.
pub use arrow;
