//! The engine on a toy three-stage DAG (source -> double -> total): upstream resolution,
//! accepted-only downstream items, global stages, stale causes through the DAG, `only`,
//! shard selectors and determinism across shard counts.

mod toy;

use rhpipe_engine::*;
use toy::*;

#[test]
fn downstream_sees_accepted_items_and_global_stage_reads_everything() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(dir.path(), &[]);
    let reports = e.run(&RunOptions::default()).unwrap();
    assert_eq!(reports.len(), 3);
    let source = output(&e, "source");
    assert_eq!(source.len(), 19 * 3, "id004 rejected at discovery");
    let double = output(&e, "double");
    assert_eq!(double.len(), 19 * 3 - 1, "id007/b rejected, id007's other rows kept");
    assert!(!double.iter().any(|r| r.0 == "id007" && r.1 == "b"));
    let total = output(&e, "total");
    let expected_sum: u64 = double.iter().map(|r| r.2).sum();
    assert_eq!(total, vec![("all".into(), "19 identities".into(), expected_sum), ("all".into(), "rows".into(), 56)]);
    assert_eq!(e.output_parts("total", false).unwrap().len(), 1);
    assert_eq!(reports[1].rejected_by_code.get("planted"), Some(&1));
}

#[test]
fn a_param_change_upstream_makes_everything_below_stale_with_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    engine(dir.path(), &[]).run(&RunOptions::default()).unwrap();
    let changed = engine(dir.path(), &["source.salt=1"]);
    let states = freshness(&changed);
    assert_eq!(states[0].1, Freshness::Stale(vec![StaleCause::Params(vec!["source.salt (0 -> 1)".into()])]));
    assert_eq!(states[1].1, Freshness::Stale(vec![StaleCause::Upstream(vec!["source".into()])]));
    assert_eq!(states[2].1, Freshness::Stale(vec![StaleCause::Upstream(vec!["double".into()])]));
    // A param of the last stage leaves the others fresh.
    let states = freshness(&engine(dir.path(), &["double.reject=[]"]));
    assert!(states[0].1.is_fresh());
    assert!(matches!(states[1].1, Freshness::Stale(_)));
    assert!(matches!(states[2].1, Freshness::Stale(_)));
}

#[test]
fn stage_target_runs_missing_upstream_and_only_refuses_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(dir.path(), &[]);
    let err = e.run(&RunOptions { target: Some("total".into()), only: true, ..Default::default() }).unwrap_err();
    assert!(matches!(err, EngineError::UpstreamNotCached { ref upstream, .. } if upstream == "double"), "{err}");
    let reports = e.run(&RunOptions { target: Some("double".into()), ..Default::default() }).unwrap();
    assert_eq!(reports.iter().map(|r| r.name).collect::<Vec<_>>(), vec!["source", "double"]);
    let e = engine(dir.path(), &[]);
    let states = freshness(&e);
    assert!(states[0].1.is_fresh() && states[1].1.is_fresh());
    assert_eq!(states[2].1, Freshness::Missing);
    let reports = e.run(&RunOptions { target: Some("total".into()), only: true, ..Default::default() }).unwrap();
    assert_eq!(reports.len(), 1);
    assert!(matches!(reports[0].outcome, StageOutcome::Ran { shards_run: 1, .. }));
    // Forcing reruns only the target.
    let reports = e.run(&RunOptions { target: Some("double".into()), force: true, ..Default::default() }).unwrap();
    assert!(matches!(reports[0].outcome, StageOutcome::Fresh));
    assert!(matches!(reports[1].outcome, StageOutcome::Ran { shards_run: 3, shards_cached: 0 }));
}

#[test]
fn shard_selector_runs_one_shard_per_stage_like_a_cluster_task() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(dir.path(), &[]);
    let one = |stage: &str, i: u32| RunOptions {
        target: Some(stage.into()),
        only: true,
        shard: Some(ShardSpec { index: i, count: 3 }),
        ..Default::default()
    };
    // Downstream shard 1 before upstream shard 1: refused.
    e.run(&one("source", 0)).unwrap();
    assert!(e.run(&one("double", 1)).is_err());
    e.run(&one("double", 0)).unwrap();
    assert_eq!(freshness(&engine(dir.path(), &[]))[1].1, Freshness::Partial { done: 1, total: 3 });
    for i in 1..3 {
        e.run(&one("source", i)).unwrap();
        e.run(&one("double", i)).unwrap();
    }
    let e = engine(dir.path(), &[]);
    assert!(freshness(&e)[..2].iter().all(|(_, f)| f.is_fresh()));
    e.run(&RunOptions::default()).unwrap();
    // Same result as an all-at-once run.
    let fresh = tempfile::tempdir().unwrap();
    let all = engine(fresh.path(), &[]);
    all.run(&RunOptions::default()).unwrap();
    assert_eq!(output(&e, "double"), output(&all, "double"));
}

#[test]
fn the_global_output_is_bit_identical_for_any_shard_count_and_thread_count() {
    let mut files = Vec::new();
    for (shards, threads) in [(1, 1), (3, 2), (7, 1), (16, 2)] {
        let dir = tempfile::tempdir().unwrap();
        let e = engine(dir.path(), &[&format!("shards={shards}"), &format!("threads={threads}")]);
        e.run(&RunOptions::default()).unwrap();
        files.push(std::fs::read(&e.output_parts("total", false).unwrap()[0]).unwrap());
    }
    assert!(files.windows(2).all(|w| w[0] == w[1]));
}

#[test]
fn unknown_config_in_a_typed_section_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mut registry = toy_registry();
    registry.register(Source);
    let mut tree = ConfigTree::new(registry.default_config());
    tree.apply(&overrides::parse_override(&format!("cache={}", dir.path().display())).unwrap()).unwrap();
    tree.apply(&overrides::parse_override("+source.extra=1").unwrap()).unwrap();
    let err = Engine::new(registry, tree, Vec::new()).err().expect("must fail").to_string();
    assert!(err.contains("source") && err.contains("extra"), "{err}");
}

#[test]
fn a_cancelled_run_starts_no_new_shard_and_says_interrupted() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(dir.path(), &[]);
    e.cancel_flag().store(true, std::sync::atomic::Ordering::SeqCst);
    let err = e.run(&RunOptions::default()).unwrap_err();
    assert!(matches!(err, EngineError::Interrupted), "{err}");
    assert_eq!(freshness(&engine(dir.path(), &[]))[0].1, Freshness::Missing);
}
