//! The Slurm client commands rhpipe uses: `sbatch`, `squeue`, `scontrol show job` and
//! `scancel`. Not `sacct`: many clusters (and Debian's package) run without the
//! accounting database it needs.

use crate::SlurmError;
use std::collections::BTreeMap;
use std::process::Command;
use std::time::Duration;

/// A task's state as far as the scheduler still knows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskState {
    /// `PENDING`, `RUNNING`, `COMPLETED`, `FAILED`, `CANCELLED`, `TIMEOUT`, ...
    pub state: String,
    /// Slurm's reason (`Dependency`, `DependencyNeverSatisfied`, `NonZeroExitCode`, ...).
    pub reason: String,
}

fn run(program: &str, args: &[String]) -> Result<String, SlurmError> {
    let output = Command::new(program).args(args).output().map_err(|e| SlurmError::Command {
        command: format!("{program} {}", args.join(" ")),
        message: e.to_string(),
    })?;
    if !output.status.success() {
        return Err(SlurmError::Command {
            command: format!("{program} {}", args.join(" ")),
            message: String::from_utf8_lossy(&output.stderr).trim().to_string(),
        });
    }
    Ok(String::from_utf8_lossy(&output.stdout).into_owned())
}

/// Whether the Slurm client is installed here.
pub fn available() -> bool {
    Command::new("sbatch").arg("--version").output().is_ok_and(|o| o.status.success())
}

/// Submits a batch script; returns the job id. Retries with doubling back-off, because a
/// busy controller answers "Socket timed out" or "Resource temporarily unavailable".
pub fn sbatch(args: &[String], tries: u32) -> Result<String, SlurmError> {
    let mut full = vec!["--parsable".to_string()];
    full.extend_from_slice(args);
    let mut delay = Duration::from_secs(1);
    let mut attempt = 1;
    loop {
        match run("sbatch", &full) {
            Ok(out) => {
                // `--parsable` prints `jobid` or `jobid;cluster`.
                let id = out.trim().split(';').next().unwrap_or_default().to_string();
                if id.chars().all(|c| c.is_ascii_digit()) && !id.is_empty() {
                    return Ok(id);
                }
                return Err(SlurmError::Command {
                    command: "sbatch".into(),
                    message: format!("unexpected output `{}`", out.trim()),
                });
            }
            Err(e) if attempt >= tries.max(1) => return Err(e),
            Err(e) => {
                tracing::warn!("sbatch failed (try {attempt}/{tries}): {e}; retrying in {}s", delay.as_secs());
                std::thread::sleep(delay);
                delay *= 2;
                attempt += 1;
            }
        }
    }
}

/// The queued and running tasks of these jobs: (job id, array index) -> state. One
/// `squeue` call for all of them.
pub fn squeue(job_ids: &[String]) -> Result<BTreeMap<(String, u32), TaskState>, SlurmError> {
    let mut tasks = BTreeMap::new();
    if job_ids.is_empty() {
        return Ok(tasks);
    }
    // `--me` rather than `-j`: `-j` fails outright once one of the ids has left the queue.
    let out = run("squeue", &["--me".into(), "-h".into(), "-r".into(), "-o".into(), "%F|%K|%T|%r".into()])?;
    for line in out.lines() {
        let fields: Vec<&str> = line.trim().split('|').collect();
        let [job, index, state, reason] = fields[..] else { continue };
        if job_ids.iter().any(|j| j == job) {
            let index = index.parse().unwrap_or(0);
            tasks.insert((job.to_string(), index), TaskState { state: state.to_string(), reason: reason.to_string() });
        }
    }
    Ok(tasks)
}

/// Final states of a job's tasks while the controller still remembers them
/// (`MinJobAge`, 300 s by default): array index -> state.
pub fn scontrol_show_job(job_id: &str) -> BTreeMap<u32, TaskState> {
    let Ok(out) = run("scontrol", &["show".into(), "job".into(), "-o".into(), job_id.into()]) else {
        return BTreeMap::new();
    };
    let mut tasks = BTreeMap::new();
    for line in out.lines() {
        let field = |name: &str| {
            line.split_whitespace()
                .find_map(|kv| kv.strip_prefix(name).and_then(|rest| rest.strip_prefix('=')))
                .unwrap_or_default()
                .to_string()
        };
        let index = field("ArrayTaskId").parse().unwrap_or(0);
        tasks.insert(index, TaskState { state: field("JobState"), reason: field("Reason") });
    }
    tasks
}

pub fn scancel(job_ids: &[String]) -> Result<(), SlurmError> {
    if job_ids.is_empty() {
        return Ok(());
    }
    run("scancel", job_ids).map(|_| ())
}

/// `0-3`, `1,3,5-7`: the `--array` list of these indices (sorted, distinct).
pub fn array_spec(indices: &[u32]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let start = indices[i];
        let mut end = start;
        while i + 1 < indices.len() && indices[i + 1] == end + 1 {
            i += 1;
            end = indices[i];
        }
        parts.push(if start == end { start.to_string() } else { format!("{start}-{end}") });
        i += 1;
    }
    parts.join(",")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_specs() {
        assert_eq!(array_spec(&[0, 1, 2, 3]), "0-3");
        assert_eq!(array_spec(&[1, 3, 5, 6, 7]), "1,3,5-7");
        assert_eq!(array_spec(&[2]), "2");
    }
}
