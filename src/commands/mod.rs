//! The CLI's commands, one file each (`main.rs` parses the command line and builds the
//! engine): `run` (and the fixture), `dag` / `status` / `show` / `clean` (`inspect`), the Slurm
//! backend and `cancel` (`slurm`), sweeps (`run -m`, `sweep`), `export` / `blend`
//! (`blendshapes`), `retarget*` and `view`. The benchmarks are the `rhpipe-bench` crate.

pub mod blendshapes;
pub mod inspect;
pub mod retarget;
mod run;
pub mod slurm;
pub mod sweep;
pub mod view;

pub(crate) use run::{fixture, run};
