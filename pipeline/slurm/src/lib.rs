//! Runs rhpipe's DAG on a Slurm cluster. rhpipe does not schedule: it submits, for every
//! stage that lacks shards, one job array whose tasks each run
//! `rhpipe run config=<run>/config.yaml only=true stage=S shard=I/N`, chained to the
//! upstream stages' arrays with `--dependency=afterok:...` and `--kill-on-invalid-dep=yes`,
//! and lets Slurm run them. The tasks write the same completion records as a local run,
//! so progress and success are read from the cache first and from Slurm second.
//!
//! | module     | job                                                     |
//! |------------|---------------------------------------------------------|
//! | `profile`  | the `slurm:` config section, with per-stage layers      |
//! | `commands` | `sbatch` (with retries), `squeue`, `scontrol`, `scancel` |
//! | `backend`  | submit a run, wait for it, report its status, cancel it |

pub mod backend;
pub mod commands;
pub mod profile;

pub use backend::{cancel_latest, latest_status, submit, wait_for, RunRecord, ShardState, StageState};
pub use profile::{Resources, SlurmProfile};

#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("`{command}` failed: {message}")]
    Command { command: String, message: String },
    #[error(transparent)]
    Engine(#[from] rhpipe_engine::EngineError),
    #[error("{path}: {message}")]
    RunFolder { path: std::path::PathBuf, message: String },
}
