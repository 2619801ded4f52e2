//! A child rhpipe process measured from outside: wall time and its own peak RSS.

use anyhow::bail;
use std::io::Read;
use std::time::Instant;

/// Runs the rhpipe binary `exe` with `words`: its wall time, peak RSS (KiB) and stdout.
pub fn measured(exe: &std::path::Path, words: &[&str]) -> anyhow::Result<(f64, i64, String)> {
    let started = Instant::now();
    // Warnings and errors only on stderr (inherited), so nothing can fill a pipe.
    let mut child = std::process::Command::new(exe)
        .args(words)
        .env("RHPIPE_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let mut stdout = String::new();
    child.stdout.take().map(|mut s| s.read_to_string(&mut stdout));
    let (status, rss) = wait_with_rusage(child.id())?;
    let seconds = started.elapsed().as_secs_f64();
    if status != 0 {
        bail!("rhpipe {} failed:\n{stdout}", words.join(" "));
    }
    Ok((seconds, rss, stdout))
}

/// `wait4`: the child's exit status and its own peak RSS (not the largest of all children).
fn wait_with_rusage(pid: u32) -> anyhow::Result<(i32, i64)> {
    let mut status = 0;
    // SAFETY: rusage is plain old data; wait4 fills it for the child we spawned and reap here.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let reaped = unsafe { libc::wait4(pid as libc::pid_t, &mut status, 0, &mut usage) };
    if reaped < 0 {
        bail!("wait4: {}", std::io::Error::last_os_error());
    }
    Ok((libc::WEXITSTATUS(status), usage.ru_maxrss))
}
