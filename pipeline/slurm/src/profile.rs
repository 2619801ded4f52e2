//! `slurm:` — the cluster profile. Top-level keys apply to every stage; `slurm.stages.<name>`
//! layers per-stage values on top (a key left `null` there inherits the top-level one), in
//! the style of nextest's `[profile.X]` over its defaults:
//!
//! ```yaml
//! slurm:
//!   partition: cpu
//!   time: "02:00:00"
//!   cpus_per_task: 4
//!   mem: 16G
//!   stages:
//!     register: {partition: gpu, gres: "gpu:1"}
//! ```

use serde::{Deserialize, Serialize};
use serde_yaml::{Mapping, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Resources of one stage's array tasks; `None` inherits.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Resources {
    /// `--partition`.
    pub partition: Option<String>,
    /// `--time` (Slurm's formats, e.g. `01:00:00`).
    pub time: Option<String>,
    /// `--cpus-per-task`; also the task's worker threads (`RAYON_NUM_THREADS`).
    pub cpus_per_task: Option<u32>,
    /// `--mem` (e.g. `4G`).
    pub mem: Option<String>,
    /// `--gres` for GPU stages (e.g. `gpu:1`).
    pub gres: Option<String>,
    /// More `sbatch` arguments, verbatim (e.g. `[--account=lab, --qos=long]`).
    pub extra_args: Option<Vec<String>>,
    /// At most this many tasks of the array at once (`--array=...%P`); 0: no limit.
    pub max_parallel: Option<u32>,
}

impl Resources {
    /// `self` with every unset key taken from `base`.
    pub fn over(&self, base: &Resources) -> Resources {
        Resources {
            partition: self.partition.clone().or_else(|| base.partition.clone()),
            time: self.time.clone().or_else(|| base.time.clone()),
            cpus_per_task: self.cpus_per_task.or(base.cpus_per_task),
            mem: self.mem.clone().or_else(|| base.mem.clone()),
            gres: self.gres.clone().or_else(|| base.gres.clone()),
            extra_args: self.extra_args.clone().or_else(|| base.extra_args.clone()),
            max_parallel: self.max_parallel.or(base.max_parallel),
        }
    }

    /// The `sbatch` options these resources stand for.
    pub fn sbatch_args(&self) -> Vec<String> {
        let mut args = Vec::new();
        let mut push = |flag: &str, value: &Option<String>| {
            if let Some(v) = value {
                args.push(format!("--{flag}={v}"));
            }
        };
        push("partition", &self.partition);
        push("time", &self.time);
        push("cpus-per-task", &self.cpus_per_task.map(|c| c.to_string()));
        push("mem", &self.mem);
        push("gres", &self.gres);
        args.extend(self.extra_args.iter().flatten().cloned());
        args
    }
}

/// The profile. Its first seven keys are [`Resources`]' spelt out, not a
/// `#[serde(flatten)]` of it: serde cannot combine `flatten` with `deny_unknown_fields`, and
/// a misspelt `slurm.` key must fail at start-up, not be ignored on the cluster;
/// [`SlurmProfile::resources`] is the one place that maps them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmProfile {
    pub partition: Option<String>,
    pub time: Option<String>,
    pub cpus_per_task: Option<u32>,
    pub mem: Option<String>,
    pub gres: Option<String>,
    pub extra_args: Option<Vec<String>>,
    pub max_parallel: Option<u32>,
    /// Per-stage layers over the keys above.
    pub stages: BTreeMap<String, Resources>,
    /// Where run folders (resolved config, job ids, task logs) go.
    pub run_dir: PathBuf,
    /// Seconds between two `squeue` polls while waiting.
    pub poll_interval_s: f64,
    /// Tries of a failing `sbatch` (with doubling back-off from 1 s).
    pub submit_tries: u32,
    /// The rhpipe binary the tasks run (default: the one submitting). It must be reachable
    /// at that path from the compute nodes.
    pub rhpipe: Option<PathBuf>,
}

impl Default for SlurmProfile {
    fn default() -> Self {
        SlurmProfile {
            partition: None,
            time: Some("01:00:00".into()),
            cpus_per_task: Some(2),
            mem: Some("4G".into()),
            gres: None,
            extra_args: None,
            max_parallel: None,
            stages: BTreeMap::new(),
            run_dir: PathBuf::from(".rhpipe/runs"),
            poll_interval_s: 2.0,
            submit_tries: 4,
            rhpipe: None,
        }
    }
}

impl SlurmProfile {
    /// The effective resources of one stage.
    pub fn resources(&self, stage: &str) -> Resources {
        let base = Resources {
            partition: self.partition.clone(),
            time: self.time.clone(),
            cpus_per_task: self.cpus_per_task,
            mem: self.mem.clone(),
            gres: self.gres.clone(),
            extra_args: self.extra_args.clone(),
            max_parallel: self.max_parallel,
        };
        self.stages.get(stage).map(|layer| layer.over(&base)).unwrap_or(base)
    }

    /// The defaults as a config section, with an all-`null` layer for every stage so that
    /// `slurm.stages.<stage>.<key>=...` is a known key (and a typo in it is caught).
    pub fn default_section(stage_names: &[&str]) -> Value {
        let mut profile = SlurmProfile::default();
        for name in stage_names {
            profile.stages.insert(name.to_string(), Resources::default());
        }
        match serde_yaml::to_value(profile) {
            Ok(value) => value,
            Err(_) => Value::Mapping(Mapping::new()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_layers_inherit_unset_keys() {
        let yaml = "{partition: cpu, time: '02:00:00', cpus_per_task: 4, mem: 16G, stages: {register: {partition: gpu, gres: 'gpu:1'}}}";
        let profile: SlurmProfile = serde_yaml::from_str(yaml).unwrap();
        let register = profile.resources("register");
        assert_eq!(register.partition.as_deref(), Some("gpu"));
        assert_eq!(register.mem.as_deref(), Some("16G"));
        assert_eq!(
            register.sbatch_args(),
            vec!["--partition=gpu", "--time=02:00:00", "--cpus-per-task=4", "--mem=16G", "--gres=gpu:1"]
        );
        assert_eq!(profile.resources("ingest").partition.as_deref(), Some("cpu"));
        assert!(serde_yaml::from_str::<SlurmProfile>("{stages: {x: {memory: 1G}}}").is_err());
    }
}
