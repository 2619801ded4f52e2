//! The DAG through `backend=slurm` against a live Slurm (`scripts/slurm.sh start`):
//! outputs identical to a local run, a failing shard reported with its log and its
//! dependants cancelled, a resubmission that finishes only what is missing, and `cancel`.
//! Skipped, with the reason printed, only where `sbatch` is absent — never in CI.

mod support;

use std::path::Path;
use std::time::{Duration, Instant};
use support::*;

fn slurm_here() -> bool {
    if rhpipe_slurm::commands::available() {
        return true;
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must run the Slurm tests: `sbatch` is not on PATH (scripts/test.sh starts a cluster)"
    );
    eprintln!("skipped: `sbatch` is not on PATH; start a cluster with `scripts/slurm.sh start` and export SLURM_CONF");
    false
}

/// The keys of every Slurm run of these tests: small tasks so several run at once.
fn slurm_args(work: &Path) -> Vec<String> {
    vec![
        "manifest=manifests/reghead-samples.yaml".into(),
        "stage=catalog".into(),
        format!("cache={}", work.join("cache").display()),
        format!("slurm.run_dir={}", work.join("runs").display()),
        "shards=4".into(),
        "slurm.cpus_per_task=1".into(),
        "slurm.mem=200M".into(),
        "slurm.poll_interval_s=0.3".into(),
    ]
}

fn parquet_files(cache: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = walkdir::WalkDir::new(cache)
        .into_iter()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "parquet"))
        .map(|e| (e.path().strip_prefix(cache).unwrap().display().to_string(), std::fs::read(e.path()).unwrap()))
        .collect();
    files.sort();
    files
}

#[test]
fn slurm_run_of_the_fixture_dag_gives_the_bytes_of_a_local_run() {
    if !slurm_here() {
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let fixture = work.path().join("fx");
    rhpipe_ok(&["fixture", &format!("out={}", fixture.display()), "identities=4", "resolution=40", "image_size=64"]);
    // The default (fixture) DAG up to voxelize (its upstream chain: catalog is not in it),
    // 4 shards, with the fixture made above; the stages after it carry measured wall
    // times, which no two runs share.
    let dag = |cache: &Path| -> Vec<String> {
        vec![
            "stage=voxelize".into(),
            format!("cache={}", cache.display()),
            "fixture.generate=false".into(),
            format!("ingest.root={}", fixture.join("release").display()),
            format!("import.root={}", fixture.join("meshes").display()),
            format!("filter.annotations=[{}]", fixture.join("annotations.csv").display()),
            "segment.image_size=96".into(),
            "shards=4".into(),
        ]
    };
    let local = work.path().join("local");
    let mut args = vec!["run".to_string()];
    args.extend(dag(&local));
    rhpipe_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let slurm = work.path().join("slurm");
    let mut args = vec![
        "run".to_string(),
        "backend=slurm".into(),
        "wait=true".into(),
        format!("slurm.run_dir={}", slurm.join("runs").display()),
    ];
    args.extend(["slurm.cpus_per_task=1", "slurm.mem=300M", "slurm.poll_interval_s=0.3"].map(String::from));
    args.extend(dag(&slurm.join("cache")));
    let out = rhpipe(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    let text = stdout(&out);
    for stage in ["ingest", "import", "filter", "align", "segment", "voxelize"] {
        assert!(text.contains(&format!("submitted {stage}")), "{stage}: {text}");
    }
    assert!(!text.contains(" failed,") || text.matches(" 0 failed").count() == 6, "{text}");
    let (a, b) = (parquet_files(&local), parquet_files(&slurm.join("cache")));
    assert_eq!(a.len(), 2 * (6 * 4), "6 sharded stages x 4 parts, each with its rejections");
    assert_eq!(a, b, "every Parquet output and rejection table bit-identical");
    // Nothing left to do: nothing submitted.
    let again = rhpipe(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(stdout(&again).contains("nothing submitted"), "{}", stdout(&again));
}

#[test]
fn a_failed_shard_is_reported_with_its_log_and_a_resubmission_finishes_only_it() {
    if !slurm_here() {
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let base = slurm_args(work.path());
    let mut args = vec!["run".to_string(), "backend=slurm".into(), "wait=true".into()];
    args.extend(base.clone());
    let args: Vec<&str> = args.iter().map(String::as_str).collect();

    // Make shard 2 of ingest fail: a directory where its table is to be renamed into place.
    let mut dag_args = vec!["dag"];
    dag_args.extend(args[3..].iter());
    let dag = rhpipe_ok(&dag_args);
    let key = dag.lines().find(|l| l.starts_with("ingest")).unwrap().split_whitespace().nth(2).unwrap().to_string();
    let blocker = stage_dir(&work.path().join("cache"), "ingest").join(&key).join("part-2-of-4.parquet");
    std::fs::create_dir_all(blocker.join("in-the-way")).unwrap();

    let out = rhpipe(&args);
    assert_eq!(out.status.code(), Some(1), "{}\n{}", stdout(&out), stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("3 done, 0 queued, 0 running, 1 failed"), "{text}");
    let failure = text.lines().find(|l| l.contains("shard 2/4")).unwrap_or_else(|| panic!("{text}"));
    assert!(failure.contains("FAILED"), "{failure}");
    let log = failure.split("log: ").nth(1).unwrap().trim();
    let log_text = std::fs::read_to_string(log).unwrap();
    assert!(log_text.contains("part-2-of-4.parquet"), "the log says what failed: {log_text}");
    let catalog = text.lines().find(|l| l.contains("shard 0/1")).unwrap_or_else(|| panic!("{text}"));
    assert!(
        catalog.contains("CANCELLED") || catalog.contains("DependencyNeverSatisfied"),
        "dependant cancelled: {catalog}"
    );
    assert!(stderr(&out).contains("hint: fix the cause, then resubmit"), "{}", stderr(&out));

    std::fs::remove_dir_all(&blocker).unwrap();
    let out = rhpipe(&args);
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("submitted ingest     job") && text.contains("(1 shard(s))"),
        "only the missing shard: {text}"
    );
    assert!(text.contains("1 done, 0 queued, 0 running, 0 failed"), "{text}");
    assert_eq!(ingested_identities(&work.path().join("cache")).len(), 17);
    let status = rhpipe_ok(&{
        let mut s = vec!["status"];
        s.extend(args[3..].iter());
        s
    });
    assert!(status.contains("ingest     4/4 shards") && status.contains("slurm run"), "{status}");
}

#[test]
fn cancel_leaves_no_job() {
    if !slurm_here() {
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let mut args = vec![
        "run".to_string(),
        "backend=slurm".into(),
        "wait=false".into(),
        "slurm.extra_args=[--begin=now+3600]".into(),
    ];
    args.extend(slurm_args(work.path()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = rhpipe(&args);
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    let ids: Vec<String> = stdout(&out)
        .lines()
        .filter_map(|l| l.split("job ").nth(1))
        .map(|rest| rest.split_whitespace().next().unwrap().to_string())
        .collect();
    assert_eq!(ids.len(), 2, "{}", stdout(&out));
    let status = rhpipe_ok(&{
        let mut s = vec!["status"];
        s.extend(args[4..].iter());
        s
    });
    assert!(status.contains("4 queued"), "{status}");
    let mut cancel = vec!["cancel"];
    cancel.extend(args[4..].iter());
    let out = rhpipe_ok(&cancel);
    assert!(out.contains(&format!("cancelled jobs {} {}", ids[0], ids[1])), "{out}");
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let queued = rhpipe_slurm::commands::squeue(&ids).unwrap();
        if queued.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "jobs still queued after cancel: {queued:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}
