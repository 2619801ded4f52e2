//! Splits the command line into run-control keys and config overrides.

use rhpipe_engine::overrides::{parse_override, Override};
use rhpipe_engine::ShardSpec;
use std::path::PathBuf;

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    #[default]
    Local,
    Slurm,
}

/// The keys that steer a command rather than configure stages.
#[derive(Debug, Default)]
pub struct Control {
    pub manifest: Option<PathBuf>,
    /// A resolved config (a run folder's `config.yaml`): used as it is, without defaults
    /// or manifest layering, so cluster tasks see exactly what was submitted.
    pub config: Option<PathBuf>,
    pub backend: Backend,
    /// Slurm backend: wait for the jobs (default when stdout is a terminal).
    pub wait: Option<bool>,
    pub stage: Option<String>,
    pub only: bool,
    pub shard: Option<ShardSpec>,
    pub force: bool,
    pub dry_run: bool,
    pub strict: bool,
    pub limit: Option<usize>,
    pub table: Option<String>,
    /// `export` / `blend`: the registration method, the output path, the identity and the
    /// blend weights (`name:w,name:w`).
    pub method: Option<String>,
    pub out: Option<PathBuf>,
    pub identity: Option<String>,
    pub weights: Option<String>,
    /// `bench evaluate`: LPIPS weights to time with, and the Python of the reference.
    pub lpips: Option<PathBuf>,
    pub python: Option<PathBuf>,
    /// `bench train`: another rhpipe binary (e.g. an older build) timed beside this one.
    pub baseline: Option<PathBuf>,
}

impl Control {
    /// ` manifest=PATH` when one was given, to complete printed commands.
    pub fn manifest_arg(&self) -> String {
        self.manifest.as_ref().map(|m| format!(" manifest={}", m.display())).unwrap_or_default()
    }
}

pub struct CommandArgs {
    pub control: Control,
    pub overrides: Vec<Override>,
}

impl CommandArgs {
    pub fn parse(args: &[String]) -> anyhow::Result<CommandArgs> {
        let mut control = Control::default();
        let mut overrides = Vec::new();
        for arg in args {
            let (key, value) = arg.split_once('=').unwrap_or((arg.as_str(), ""));
            let flag = || -> anyhow::Result<bool> {
                match value {
                    "true" | "True" | "" => Ok(true),
                    "false" | "False" => Ok(false),
                    other => anyhow::bail!("{key}={other}: expected true or false"),
                }
            };
            match key {
                "manifest" => control.manifest = Some(PathBuf::from(value)),
                "config" => control.config = Some(PathBuf::from(value)),
                "wait" => control.wait = Some(flag()?),
                "backend" => {
                    control.backend = match value {
                        "local" => Backend::Local,
                        "slurm" => Backend::Slurm,
                        other => anyhow::bail!("backend={other}: expected local or slurm"),
                    }
                }
                "stage" => control.stage = Some(value.to_string()),
                "only" => control.only = flag()?,
                "force" => control.force = flag()?,
                "dry_run" => control.dry_run = flag()?,
                "strict" => control.strict = flag()?,
                "shard" => control.shard = Some(ShardSpec::parse(value)?),
                "limit" => {
                    control.limit =
                        Some(value.parse().map_err(|_| anyhow::anyhow!("limit={value}: expected a number of rows"))?)
                }
                "table" => control.table = Some(value.to_string()),
                "method" => control.method = Some(value.to_string()),
                "out" => control.out = Some(PathBuf::from(value)),
                "identity" => control.identity = Some(value.to_string()),
                "weights" => control.weights = Some(value.to_string()),
                "lpips" => control.lpips = Some(PathBuf::from(value)),
                "python" => control.python = Some(PathBuf::from(value)),
                "baseline" => control.baseline = Some(PathBuf::from(value)),
                _ => overrides.push(parse_override(arg)?),
            }
        }
        if control.config.is_some() && control.manifest.is_some() {
            anyhow::bail!("config=PATH is a resolved config; it cannot be combined with manifest=PATH");
        }
        if control.only && control.stage.is_none() {
            anyhow::bail!("only=true needs stage=NAME");
        }
        Ok(CommandArgs { control, overrides })
    }
}

/// A command's own `key=value`s (`retarget`'s `input=`, `view`'s `serve=`, ...), taken out
/// of the arguments before the rest are parsed as control keys and config overrides.
#[derive(Default)]
pub struct CommandKeys(std::collections::BTreeMap<String, String>);

impl CommandKeys {
    /// Splits `raw` into the keys named in `keys` and the rest.
    pub fn split(raw: &[String], keys: &[&str]) -> (CommandKeys, Vec<String>) {
        let mut own = std::collections::BTreeMap::new();
        let mut rest = Vec::new();
        for arg in raw {
            match arg.split_once('=') {
                Some((k, v)) if keys.contains(&k) => {
                    own.insert(k.to_string(), v.to_string());
                }
                _ => rest.push(arg.clone()),
            }
        }
        (CommandKeys(own), rest)
    }

    pub fn text(&self, key: &str) -> Option<&str> {
        self.0.get(key).map(String::as_str)
    }

    pub fn path(&self, key: &str) -> Option<PathBuf> {
        self.text(key).map(PathBuf::from)
    }

    pub fn number<T: std::str::FromStr>(&self, key: &str) -> anyhow::Result<Option<T>> {
        self.text(key).map(|v| v.parse::<T>().map_err(|_| anyhow::anyhow!("{key}={v}: expected a number"))).transpose()
    }

    pub fn flag(&self, key: &str) -> anyhow::Result<bool> {
        match self.text(key) {
            None | Some("false") => Ok(false),
            Some("true") | Some("") => Ok(true),
            Some(other) => anyhow::bail!("{key}={other}: expected true or false"),
        }
    }

    /// A comma-separated list.
    pub fn list(&self, key: &str) -> Option<Vec<String>> {
        self.text(key).map(|v| v.split(',').filter(|s| !s.is_empty()).map(String::from).collect())
    }
}
