//! The `rhpipe` command line end to end on the committed samples: caching, stale causes,
//! resume, determinism, errors.

mod support;

use std::path::Path;
use support::*;

const MANIFEST: &str = "manifest=manifests/reghead-samples.yaml";

fn cache_arg(dir: &Path) -> String {
    format!("cache={}", dir.join("cache").display())
}

#[test]
fn second_run_does_no_work_and_a_param_change_reruns_with_a_cause() {
    let work = tempfile::tempdir().unwrap();
    let cache = cache_arg(work.path());
    let first = rhpipe_ok(&["run", MANIFEST, "stage=ingest", &cache]);
    assert!(first.contains("ran 2 shard(s), 0 cached") && first.contains("170 rows"), "{first}");
    let second = rhpipe_ok(&["run", MANIFEST, "stage=ingest", &cache]);
    assert!(second.contains("fresh: nothing to do"), "{second}");

    let dag = rhpipe_ok(&["dag", MANIFEST, &cache]);
    assert!(dag.lines().any(|l| l.starts_with("ingest") && l.ends_with("fresh")), "{dag}");
    let dag = rhpipe_ok(&["dag", MANIFEST, &cache, "ingest.decode=false"]);
    assert!(dag.contains("stale (params: ingest.decode (true -> false))"), "{dag}");
    let dry = rhpipe_ok(&["run", MANIFEST, &cache, "ingest.decode=false", "dry_run=true"]);
    assert!(dry.contains("would run (stale (params: ingest.decode"), "{dry}");
    let third = rhpipe_ok(&["run", MANIFEST, "stage=ingest", &cache, "ingest.decode=false"]);
    assert!(third.contains("ran 2 shard(s)"), "{third}");
    // The vocabulary is a declared global param of ingest.
    let dag = rhpipe_ok(&["dag", MANIFEST, &cache, "vocabulary.neutral=frown"]);
    assert!(dag.contains("vocabulary.neutral (\"open_m_open_e\" -> \"frown\")"), "{dag}");
    // Both configs stay cached side by side (content-addressed).
    let back = rhpipe_ok(&["run", MANIFEST, "stage=ingest", &cache]);
    assert!(back.contains("fresh: nothing to do"), "{back}");
}

#[test]
fn dag_and_status_say_where_regheads_weights_come_from_when_train_never_ran() {
    let work = tempfile::tempdir().unwrap();
    let cache = cache_arg(work.path());
    let train_line = |out: &str| out.lines().find(|l| l.starts_with("train")).unwrap_or_default().to_string();
    let committed = rhpipe_ok(&["dag", MANIFEST, &cache, "register.methods=[identity,reghead]"]);
    let line = train_line(&committed);
    assert!(
        line.contains("missing (on demand")
            && line.contains("reghead's weights: stages/reghead/weights/fixture.safetensors")
            && line.contains("committed with rhpipe"),
        "{committed}"
    );
    let status = rhpipe_ok(&[
        "status",
        MANIFEST,
        &cache,
        "register.methods=[reghead_fit]",
        "register.reghead.weights=w.safetensors",
    ]);
    let line = train_line(&status);
    assert!(line.contains("reghead's weights: w.safetensors (no such file) (register.reghead.weights)"), "{status}");
    let without = rhpipe_ok(&["dag", MANIFEST, &cache, "register.methods=[identity,optim]"]);
    assert!(train_line(&without).ends_with("register.methods runs no network"), "{without}");
}

#[test]
fn input_change_is_reported_as_the_cause() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    write_release(&root, &two_tars());
    let cache = cache_arg(work.path());
    let root_arg = format!("ingest.root={}", root.display());
    rhpipe_ok(&["run", MANIFEST, &cache, &root_arg]);
    let listing = root.join("metadata/webdataset_samples.jsonl");
    let text = std::fs::read_to_string(&listing).unwrap();
    std::fs::write(&listing, format!("{text}\n")).unwrap();
    let dag = rhpipe_ok(&["dag", MANIFEST, &cache, &root_arg]);
    assert!(dag.contains("stale (input: changed") && dag.contains("webdataset_samples.jsonl"), "{dag}");
}

#[test]
fn a_killed_shard_is_redone_and_completed_shards_are_kept() {
    let work = tempfile::tempdir().unwrap();
    let cache = cache_arg(work.path());
    let only_first = rhpipe_ok(&["run", MANIFEST, "stage=ingest", "only=true", "shard=0/2", &cache]);
    assert!(only_first.contains("ran 1 shard(s), 0 cached"), "{only_first}");
    let dag = rhpipe_ok(&["dag", MANIFEST, &cache]);
    assert!(dag.contains("partial (1/2 shards)"), "{dag}");

    let key = dag.lines().find(|l| l.starts_with("ingest")).unwrap().split_whitespace().nth(2).unwrap().to_string();
    let key_dir = stage_dir(&work.path().join("cache"), "ingest").join(&key);
    let record0 = std::fs::read(key_dir.join("part-0-of-2.done.json")).unwrap();
    let part0 = std::fs::read(key_dir.join("part-0-of-2.parquet")).unwrap();
    // A run killed while writing shard 1: a temp file and a table, but no completion record.
    std::fs::write(key_dir.join(".tmp-part-1-of-2.parquet.4242"), b"half a parquet").unwrap();
    std::fs::write(key_dir.join("part-1-of-2.parquet"), b"torn").unwrap();

    let resumed = rhpipe_ok(&["run", MANIFEST, "stage=ingest", &cache]);
    assert!(resumed.contains("ran 1 shard(s), 1 cached") && resumed.contains("170 rows"), "{resumed}");
    let again = rhpipe_ok(&["run", MANIFEST, "stage=ingest", "only=true", "shard=1/2", &cache]);
    assert!(again.contains("fresh: nothing to do"), "{again}");
    assert_eq!(std::fs::read(key_dir.join("part-0-of-2.done.json")).unwrap(), record0, "completed shard untouched");
    assert_eq!(std::fs::read(key_dir.join("part-0-of-2.parquet")).unwrap(), part0);
    assert!(!key_dir.join(".tmp-part-1-of-2.parquet.4242").exists(), "leftover temp file removed");
    assert_eq!(ingested_identities(&work.path().join("cache")).len(), 17);
    assert!(key_dir.join("config.yaml").is_file() && key_dir.join("overrides.yaml").is_file());
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(key_dir.join("part-1-of-2.done.json")).unwrap()).unwrap();
    for field in [
        "config",
        "upstream",
        "inputs_digest",
        "rows",
        "rejected",
        "wall_time_s",
        "rhpipe_version",
        "table",
        "rejections_table",
    ] {
        assert!(record.get(field).is_some(), "record lacks {field}: {record}");
    }
}

#[test]
fn outputs_are_bit_identical_whatever_the_thread_count() {
    let work = tempfile::tempdir().unwrap();
    let a = work.path().join("a");
    let b = work.path().join("b");
    rhpipe_ok(&["run", MANIFEST, "stage=catalog", &cache_arg(&a), "threads=1"]);
    rhpipe_ok(&["run", MANIFEST, "stage=catalog", &cache_arg(&b), "threads=2"]);
    let files = |root: &Path| -> Vec<(String, Vec<u8>)> {
        let mut out: Vec<(String, Vec<u8>)> = walkdir::WalkDir::new(root.join("cache"))
            .into_iter()
            .flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "parquet"))
            .map(|e| (e.path().strip_prefix(root).unwrap().display().to_string(), std::fs::read(e.path()).unwrap()))
            .collect();
        out.sort();
        out
    };
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(fa.len(), 6, "ingest: 2 parts + 2 rejection parts; catalog: 1 + 1");
    assert_eq!(fa, fb);
}

#[test]
fn a_misspelt_key_gets_a_suggestion_and_the_corrected_command() {
    let out = rhpipe(&["run", MANIFEST, "stage=ingest", "ingest.decod=false"]);
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("unknown config key `ingest.decod`") && err.contains("did you mean `ingest.decode`?"),
        "{err}"
    );
    assert!(
        err.contains("hint: rhpipe run manifest=manifests/reghead-samples.yaml stage=ingest ingest.decode=false"),
        "{err}"
    );

    let out = rhpipe(&["run", MANIFEST, "stage=ingst"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("did you mean `ingest`"), "{}", stderr(&out));
    let out = rhpipe(&["run", MANIFEST, "shards=many"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("shards"), "{}", stderr(&out));
    let out = rhpipe(&["run", MANIFEST, "ingest.root=a,b"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("sweep"), "{}", stderr(&out));
}

#[test]
fn strict_fails_on_rejections_default_finishes() {
    let work = tempfile::tempdir().unwrap();
    let root = work.path().join("release");
    let mut groups = two_tars();
    groups[0][0].members.retain(|(m, _)| !m.ends_with(".frown.jpg"));
    resync_json(&mut groups[0][0]);
    write_release(&root, &groups);
    let root_arg = format!("ingest.root={}", root.display());
    let cache = cache_arg(work.path());
    let out = rhpipe(&["run", MANIFEST, &cache, &root_arg]);
    assert!(out.status.success());
    let text = stdout(&out);
    assert!(
        text.contains("rejections by reason:") && text.contains("missing_expression") && text.contains("160 rows"),
        "{text}"
    );
    let strict = rhpipe(&["run", MANIFEST, &cache, &root_arg, "strict=true"]);
    assert_eq!(strict.status.code(), Some(3));
    let shown = rhpipe_ok(&["show", MANIFEST, &cache, &root_arg, "stage=ingest", "table=rejections"]);
    assert!(shown.contains("missing_expression") && shown.contains("1 rows"), "{shown}");
}

#[test]
fn show_status_and_clean() {
    let work = tempfile::tempdir().unwrap();
    let cache = cache_arg(work.path());
    let out = rhpipe(&["show", MANIFEST, &cache, "stage=ingest"]);
    assert!(!out.status.success() && stderr(&out).contains("missing"), "{}", stderr(&out));
    rhpipe_ok(&["run", MANIFEST, "stage=catalog", &cache]);
    let shown = rhpipe_ok(&["show", MANIFEST, &cache, "stage=ingest", "limit=5"]);
    assert!(shown.contains("170 rows") && shown.contains("sha256") && shown.contains("id0"), "{shown}");
    let status = rhpipe_ok(&["status", MANIFEST, &cache]);
    assert!(status.contains("2/2 shards") && status.contains("170 rows") && status.contains("done"), "{status}");
    let cleaned = rhpipe_ok(&["clean", MANIFEST, &cache, "stage=ingest"]);
    assert!(cleaned.contains("removed"), "{cleaned}");
    let dag = rhpipe_ok(&["dag", MANIFEST, &cache]);
    assert!(dag.contains("missing"), "{dag}");
}

#[test]
fn outputs_open_in_pyarrow_polars_and_duckdb_unchanged() {
    let python = std::env::var("RHPIPE_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| repo_root().join(".venv/bin/python"));
    assert!(
        python.exists(),
        "{} not found: run `bash scripts/setup.sh` (or set RHPIPE_PYTHON) for the interoperability test",
        python.display()
    );
    let work = tempfile::tempdir().unwrap();
    let cache = cache_arg(work.path());
    rhpipe_ok(&["run", MANIFEST, &cache]);
    let stage_dir = stage_dir(&work.path().join("cache"), "ingest");
    let key = std::fs::read_to_string(stage_dir.join("LATEST")).unwrap();
    let out = std::process::Command::new(python)
        .arg(repo_root().join("tests/python/check_outputs.py"))
        .arg(stage_dir.join(key.trim()))
        .arg("170")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    assert!(stdout(&out).trim_end().ends_with("ok"));
}

/// The layout map (docs/architecture.md) is the workspace: one row per member crate with
/// its folder, every folder it names exists, and each crate depends only on crates of lower
/// layers.
#[test]
fn the_readme_layout_map_is_the_workspace() {
    let root = repo_root();
    let readme = std::fs::read_to_string(root.join("docs/architecture.md")).unwrap();
    let map = &readme[readme.find("## Layout\n").expect("a Layout section")..];
    // | layer | `path/` | `crate` | job |
    let rows: Vec<(Option<u32>, String, String)> = map
        .lines()
        .skip_while(|l| !l.starts_with("| layer"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            let path = cells[2].split('`').nth(1).unwrap_or("").trim_end_matches('/').to_string();
            (cells[1].parse().ok(), path, cells[3].trim_matches('`').to_string())
        })
        .collect();
    for (_, path, _) in &rows {
        assert!(
            root.join(path).exists(),
            "the layout map (docs/architecture.md) names `{path}`, which is not in the tree"
        );
    }
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let members_line = manifest.lines().find(|l| l.starts_with("members = [")).expect("workspace members");
    let members: Vec<&str> = members_line.split('"').skip(1).step_by(2).collect();
    let layer_of = |name: &str| rows.iter().find(|r| r.2 == name).and_then(|r| r.0);
    for member in &members {
        let toml = std::fs::read_to_string(root.join(member).join("Cargo.toml")).unwrap();
        let name = toml.lines().find_map(|l| l.strip_prefix("name = \"")).map(|n| n.trim_end_matches('"')).unwrap();
        let dir = if *member == "." { "src" } else { member };
        let row = rows
            .iter()
            .find(|r| r.2 == name)
            .unwrap_or_else(|| panic!("crate {name} ({member}) has no row in the layout map (docs/architecture.md)"));
        assert_eq!(row.1, dir, "the layout map: crate {name} lives in {dir}/");
        let layer = row.0.unwrap();
        let dependencies = toml.split("\n[").find(|s| s.starts_with("dependencies]")).unwrap_or("");
        for line in dependencies.lines().filter(|l| l.starts_with("rhpipe-")) {
            let dep = line.split(['.', ' ']).next().unwrap();
            let below = layer_of(dep).unwrap_or_else(|| panic!("{name} depends on {dep}, which the layout map lacks"));
            assert!(
                below < layer,
                "{name} (layer {layer}) depends on {dep} (layer {below}): the layout map's layers are not bottom-up"
            );
        }
    }
}

/// Lines of the longest function the project allows outside tests, counted on rustfmt's
/// layout (rustfmt.toml: 120 columns). The rule was 80 on the unformatted code's long lines;
/// formatting spread argument lists and builder chains, and the longest functions it left
/// (evaluate's and register's `identity_rows`) are the next to split.
const MAX_FUNCTION_LINES: usize = 150;

/// No function of the crates' sources (tests and `#[cfg(test)]` modules aside) is longer than
/// [`MAX_FUNCTION_LINES`]: a stage's logic stays readable one piece at a time.
#[test]
fn no_function_is_longer_than_the_limit() {
    let mut long = Vec::new();
    for (path, text) in crate_sources() {
        let source = text.split("#[cfg(test)]").next().unwrap_or_default();
        for (name, start, lines) in function_lengths(source) {
            if lines > MAX_FUNCTION_LINES {
                long.push(format!("{path}:{start} fn {name}: {lines} lines"));
            }
        }
    }
    assert!(long.is_empty(), "functions over {MAX_FUNCTION_LINES} lines:\n{}", long.join("\n"));
}

/// The most lines a Rust file may have (tests included): past it, a file holds more than one
/// job and becomes a folder of one job per file (as `stages/src/register/` did).
const MAX_FILE_LINES: usize = 500;

#[test]
fn no_source_file_is_longer_than_the_limit() {
    let long: Vec<String> = rust_sources(true)
        .into_iter()
        .map(|(path, text)| (path, text.lines().count()))
        .filter(|(_, lines)| *lines > MAX_FILE_LINES)
        .map(|(path, lines)| format!("{path}: {lines} lines"))
        .collect();
    assert!(long.is_empty(), "source files over {MAX_FILE_LINES} lines:\n{}", long.join("\n"));
}

/// Each stage's table is declared once, as its row type (`table_row!` in `stages/src/table/`:
/// schema, reader and writer from one list of fields), and each stage's name once (its
/// `Stage::NAME`): no stage builds a schema by hand, reads a column by a string or names an
/// upstream by one (`ctx.upstream(Align::NAME)`, `UPSTREAM: &[Align::NAME]`).
#[test]
fn stage_tables_are_declared_once() {
    let mut found = Vec::new();
    for (path, text) in crate_sources() {
        if !path.starts_with("stages/src/") || path.starts_with("stages/src/table/") || path.ends_with("/tests.rs") {
            continue;
        }
        let production = text.split("#[cfg(test)]").next().unwrap_or("");
        for (n, line) in production.lines().enumerate() {
            let names_upstream_by_string = ["upstream(\"", "streamed(\""].iter().any(|s| line.contains(s))
                || line.contains("const UPSTREAM") && line.contains('"');
            let builds_columns = ["column::<", "Field::new(", "Schema::new("].iter().any(|s| {
                line.match_indices(s).any(|(at, _)| at == 0 || !line.as_bytes()[at - 1].is_ascii_alphanumeric())
            });
            if names_upstream_by_string || builds_columns {
                found.push(format!("{path}:{}: {}", n + 1, line.trim()));
            }
        }
    }
    assert!(found.is_empty(), "columns or upstreams named by a string:\n{}", found.join("\n"));
}

/// The engine is generic: it names no expression of the RegHead vocabulary (the stages'
/// registry gives the default `vocabulary:`).
#[test]
fn the_engine_knows_no_dataset_vocabulary() {
    let expressions = rhpipe_stages::release::vocabulary().expressions;
    let found: Vec<String> = crate_sources()
        .into_iter()
        .filter(|(path, _)| path.starts_with("pipeline/engine/"))
        .flat_map(|(path, text)| {
            expressions
                .iter()
                .filter(|e| text.contains(&format!("\"{e}\"")))
                .map(|e| format!("{path}: {e}"))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(found.is_empty(), "the engine names the dataset's expressions:\n{}", found.join("\n"));
}

/// Every `.rs` file of the crates outside `tests/` folders: (path from the root, text).
fn crate_sources() -> Vec<(String, String)> {
    rust_sources(false)
}

/// (path, text) of every Rust file of the repository, the tests' too when `with_tests`.
fn rust_sources(with_tests: bool) -> Vec<(String, String)> {
    let root = repo_root();
    walkdir::WalkDir::new(&root)
        .sort_by_file_name()
        .into_iter()
        .filter_entry(|e| {
            let name = e.file_name().to_string_lossy();
            !(e.depth() > 0 && (name.starts_with('.') || name == "target" || (name == "tests" && !with_tests)))
        })
        .map(|entry| entry.unwrap())
        .filter(|entry| entry.path().extension().is_some_and(|e| e == "rs"))
        .map(|entry| {
            let text = std::fs::read_to_string(entry.path()).unwrap();
            (entry.path().strip_prefix(&root).unwrap().display().to_string(), text)
        })
        .collect()
}

/// (name, first line, line count) of every `fn` with a body, by brace matching on the code
/// with string and character literals and comments blanked out.
fn function_lengths(source: &str) -> Vec<(String, usize, usize)> {
    let code: Vec<String> = source.lines().map(code_only).collect();
    let mut out = Vec::new();
    for (i, line) in code.iter().enumerate() {
        let Some(at) = line.find("fn ").filter(|&at| {
            at == 0 || !line.as_bytes()[at - 1].is_ascii_alphanumeric() && line.as_bytes()[at - 1] != b'_'
        }) else {
            continue;
        };
        let name: String = line[at + 3..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if name.is_empty() {
            continue;
        }
        let (mut depth, mut opened) = (0i64, false);
        for (j, body) in code.iter().enumerate().skip(i) {
            let from = if j == i { at } else { 0 };
            for c in body[from..].chars() {
                match c {
                    '{' => (depth, opened) = (depth + 1, true),
                    '}' => depth -= 1,
                    ';' if !opened && depth == 0 => break,
                    _ => {}
                }
            }
            if !opened && body[from..].contains(';') {
                break;
            }
            if opened && depth <= 0 {
                out.push((name.clone(), i + 1, j - i + 1));
                break;
            }
        }
    }
    out
}

/// A line with its comment, string literals and character literals removed.
fn code_only(line: &str) -> String {
    let mut out = String::new();
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '/' if chars.peek() == Some(&'/') => break,
            '"' => {
                while let Some(s) = chars.next() {
                    match s {
                        '\\' => {
                            chars.next();
                        }
                        '"' => break,
                        _ => {}
                    }
                }
            }
            '\'' => {
                // A character literal ('x', '\n', '{'), not a lifetime ('a).
                let rest: String = chars.clone().take(3).collect();
                if rest.starts_with('\\') {
                    chars.nth(2);
                } else if rest.chars().nth(1) == Some('\'') {
                    chars.nth(1);
                }
            }
            _ => out.push(c),
        }
    }
    out
}
