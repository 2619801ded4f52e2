//! The WebDataset layout: tar shards listed member by member without reading their data,
//! members grouped into samples, each sample checked against its JSON, the release's
//! samples table, manifest and checksums.

use super::*;

/// One file member of a tar.
#[derive(Debug, Clone)]
struct Member {
    name: String,
    offset: u64,
    size: u64,
}

/// Lists a tar's file members without reading their data (seeking over it). Returns the
/// members read before any error, and the error.
fn scan_members(path: &Path) -> (Vec<Member>, Option<String>) {
    let mut members = Vec::new();
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) => return (members, Some(e.to_string())),
    };
    let file_len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let mut archive = tar::Archive::new(file);
    let entries = match archive.entries_with_seek() {
        Ok(entries) => entries,
        Err(e) => return (members, Some(e.to_string())),
    };
    for entry in entries {
        let entry = match entry {
            Ok(entry) => entry,
            Err(e) => return (members, Some(format!("unreadable tar header: {e}"))),
        };
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let name = match entry.path() {
            Ok(p) => p.to_string_lossy().into_owned(),
            Err(e) => return (members, Some(format!("bad member name: {e}"))),
        };
        let (offset, size) = (entry.raw_file_position(), entry.size());
        if offset + size > file_len {
            return (
                members,
                Some(format!(
                    "truncated: member {name} needs bytes up to {} but the file has {file_len}",
                    offset + size
                )),
            );
        }
        members.push(Member { name, offset, size });
    }
    (members, None)
}

/// `dir/name.ext.more` -> (`dir/name`, `ext.more`).
fn split_member(name: &str) -> (String, String) {
    let (dir, base) = match name.rfind('/') {
        Some(i) => (&name[..=i], &name[i + 1..]),
        None => ("", name),
    };
    match base.find('.') {
        Some(dot) => (format!("{dir}{}", &base[..dot]), base[dot + 1..].to_string()),
        None => (format!("{dir}{base}"), String::new()),
    }
}

struct Sample {
    key: String,
    members: Vec<(String, Member)>,
}

fn group_samples(members: Vec<Member>) -> Vec<Sample> {
    let mut samples: Vec<Sample> = Vec::new();
    for member in members {
        let (key, field) = split_member(&member.name);
        match samples.last_mut() {
            Some(last) if last.key == key => last.members.push((field, member)),
            _ => samples.push(Sample { key, members: vec![(field, member)] }),
        }
    }
    samples
}

#[derive(Debug, Deserialize)]
struct SampleJson {
    identity: String,
    sample_key: String,
    num_expressions: usize,
    expressions: Vec<SampleExpression>,
}

#[derive(Debug, Deserialize)]
struct SampleExpression {
    expression: String,
    field: String,
}

#[derive(Debug, Deserialize)]
struct SamplesRow {
    sample_key: String,
    identity: String,
    shard: String,
    num_expressions: usize,
}

#[derive(Debug, Deserialize)]
struct ReleaseManifest {
    shards: Vec<ManifestShard>,
}

#[derive(Debug, Deserialize)]
struct ManifestShard {
    name: String,
    size: u64,
    sha256: String,
}

/// Scans a WebDataset release. `known_sha256` returns the hash the engine already computed
/// for an input file, so shards are hashed once.
pub fn scan_release(
    root: &Path,
    verify_checksums: bool,
    vocabulary: &Vocabulary,
    known_sha256: impl Fn(&Path) -> Option<String>,
) -> Result<ReleaseIndex, ReleaseError> {
    let mut index = ReleaseIndex::default();
    let samples_rows = read_samples_jsonl(root);
    let sums = read_sha256sums(root);
    let manifest: BTreeMap<String, ManifestShard> = std::fs::read(root.join(RELEASE_MANIFEST))
        .ok()
        .and_then(|bytes| serde_json::from_slice::<ReleaseManifest>(&bytes).ok())
        .map(|m| m.shards.into_iter().map(|s| (s.name.clone(), s)).collect())
        .unwrap_or_default();
    let mut seen_keys: BTreeSet<String> = BTreeSet::new();
    let mut seen_identities: BTreeMap<String, String> = BTreeMap::new();

    for tar in tar_shards(root)? {
        let shard_name = tar.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let shown = tar.display().to_string();
        let (members, scan_error) = scan_members(&tar);
        let samples = group_samples(members);
        let checksum_problem =
            if verify_checksums { checksum_problem(&tar, &shard_name, &sums, &manifest, &known_sha256) } else { None };
        let listed_here: Vec<&SamplesRow> = samples_rows.values().filter(|r| r.shard == shard_name).collect();

        if let Some(problem) = &checksum_problem {
            // Nothing of a shard that fails its checksum can be trusted, not even its names.
            let mut identities: BTreeSet<String> = listed_here.iter().map(|r| r.identity.clone()).collect();
            if identities.is_empty() {
                identities.extend(samples.iter().map(|s| s.key.clone()));
            }
            let rejection = |identity: String| {
                Rejection::identity(
                    &identity,
                    Code::ChecksumMismatch,
                    format!("{shown}: identity {identity}: {problem}"),
                )
                .with_source(&shown)
            };
            index.rejections.extend(identities.into_iter().map(rejection));
            seen_keys
                .extend(samples.iter().map(|s| s.key.clone()).chain(listed_here.iter().map(|r| r.sample_key.clone())));
            continue;
        }

        let sample_count = samples.len();
        for (position, sample) in samples.into_iter().enumerate() {
            let identity_hint =
                samples_rows.get(&sample.key).map(|r| r.identity.clone()).unwrap_or_else(|| sample.key.clone());
            if !seen_keys.insert(sample.key.clone()) {
                index.rejections.push(Rejection::identity(
                    &identity_hint,
                    Code::DuplicateSample,
                    format!("{shown}: sample key {} appears again after other samples (members of a sample must be consecutive)", sample.key),
                ).with_source(&shown));
                continue;
            }
            let (identity, images, mut rejections) = check_sample(
                &tar,
                &shard_name,
                &sample,
                samples_rows.get(&sample.key),
                !samples_rows.is_empty(),
                vocabulary,
            );
            // The last sample before a scan error may be cut short: if it is incomplete, the
            // break in the tar is the reason, not the member that happens to be missing.
            if let Some(error) =
                scan_error.as_deref().filter(|_| position + 1 == sample_count && !rejections.is_empty())
            {
                rejections = vec![Rejection::identity(
                    &identity,
                    Code::TruncatedTar,
                    format!("{shown}: identity {identity} (sample {}): {error}", sample.key),
                )
                .with_source(&shown)];
            }
            if let Some(first_key) = seen_identities.get(&identity) {
                index.rejections.push(
                    Rejection::identity(
                        &identity,
                        Code::DuplicateIdentity,
                        format!(
                            "{shown}: identity {identity} in sample {} was already ingested from sample {first_key}",
                            sample.key
                        ),
                    )
                    .with_source(&shown),
                );
                continue;
            }
            seen_identities.insert(identity.clone(), sample.key.clone());
            index.accept(identity, images, rejections, &format!("{shown}!{}.json", sample.key));
        }
        if let Some(error) = &scan_error {
            index.rejections.extend(unreached_samples(&listed_here, &mut seen_keys, &shown, error));
        }
    }
    for row in samples_rows.values().filter(|r| !seen_keys.contains(&r.sample_key)) {
        index.rejections.push(Rejection::identity(
            &row.identity,
            Code::MissingSample,
            format!(
                "{}: identity {} (sample {}) is listed in {SAMPLES_JSONL} but shard {} has no such sample",
                root.display(),
                row.identity,
                row.sample_key,
                row.shard
            ),
        ));
    }
    Ok(index)
}

/// The samples `webdataset_samples.jsonl` lists in a tar that breaks before reaching them.
fn unreached_samples(
    listed_here: &[&SamplesRow],
    seen_keys: &mut BTreeSet<String>,
    shown: &str,
    error: &str,
) -> Vec<Rejection> {
    let unreached: Vec<&&SamplesRow> = listed_here.iter().filter(|r| !seen_keys.contains(&r.sample_key)).collect();
    let mut rejections = Vec::new();
    for row in unreached {
        seen_keys.insert(row.sample_key.clone());
        let message = format!(
            "{shown}: identity {} (sample {}) is past the point where the tar breaks: {error}",
            row.identity, row.sample_key
        );
        rejections.push(Rejection::identity(&row.identity, Code::TruncatedTar, message).with_source(shown));
    }
    rejections
}

fn read_samples_jsonl(root: &Path) -> BTreeMap<String, SamplesRow> {
    let path = root.join(SAMPLES_JSONL);
    let Ok(text) = std::fs::read_to_string(&path) else { return BTreeMap::new() };
    let mut rows = BTreeMap::new();
    for (line_no, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match serde_json::from_str::<SamplesRow>(line) {
            Ok(row) => {
                rows.insert(row.sample_key.clone(), row);
            }
            Err(e) => tracing::warn!("{}:{}: unreadable sample row ({e}); ignored", path.display(), line_no + 1),
        }
    }
    rows
}

fn read_sha256sums(root: &Path) -> BTreeMap<String, String> {
    let Ok(text) = std::fs::read_to_string(root.join(SHA256SUMS)) else { return BTreeMap::new() };
    text.lines()
        .filter_map(|line| {
            let (hash, name) = line.trim().split_once(char::is_whitespace)?;
            Some((name.trim().trim_start_matches('*').to_string(), hash.to_lowercase()))
        })
        .collect()
}

fn checksum_problem(
    tar: &Path,
    shard_name: &str,
    sums: &BTreeMap<String, String>,
    manifest: &BTreeMap<String, ManifestShard>,
    known_sha256: &impl Fn(&Path) -> Option<String>,
) -> Option<String> {
    let expected_sum = sums.get(&format!("data/{shard_name}"));
    let expected_manifest = manifest.get(shard_name);
    if expected_sum.is_none() && expected_manifest.is_none() {
        return None;
    }
    let actual = known_sha256(tar).or_else(|| rhpipe_engine::fingerprint::sha256_file(tar).ok())?;
    if let Some(expected) = expected_sum.filter(|e| **e != actual) {
        return Some(format!("SHA-256 is {actual} but {SHA256SUMS} says {expected}"));
    }
    if let Some(shard) = expected_manifest {
        let size = std::fs::metadata(tar).map(|m| m.len()).unwrap_or(0);
        if shard.sha256.to_lowercase() != actual {
            return Some(format!("SHA-256 is {actual} but {RELEASE_MANIFEST} says {}", shard.sha256));
        }
        if shard.size != size {
            return Some(format!("size is {size} bytes but {RELEASE_MANIFEST} says {}", shard.size));
        }
    }
    None
}

/// Validates one sample; returns its identity, its vocabulary images and its problems.
fn check_sample(
    tar: &Path,
    shard_name: &str,
    sample: &Sample,
    listed: Option<&SamplesRow>,
    have_listing: bool,
    vocabulary: &Vocabulary,
) -> (String, Vec<ImageRef>, Vec<Rejection>) {
    let shown = tar.display().to_string();
    let key = &sample.key;
    let mut identity = listed.map(|r| r.identity.clone()).unwrap_or_else(|| key.clone());
    let mut problems = Vec::new();
    let whole =
        |identity: &str, code: Code, message: String| Rejection::identity(identity, code, message).with_source(&shown);

    let mut fields: BTreeMap<&str, &Member> = BTreeMap::new();
    for (field, member) in &sample.members {
        if fields.insert(field.as_str(), member).is_some() {
            problems.push(whole(
                &identity,
                Code::DuplicateMember,
                format!("{shown}!{}: identity {identity}: field `{field}` appears twice in sample {key}", member.name),
            ));
        }
    }
    let Some(json_member) = fields.get("json") else {
        let dotted = fields.keys().find(|f| f.ends_with(".json"));
        let (code, message) = match dotted {
            Some(f) => (
                Code::KeyContainsDot,
                format!("{shown}: sample key `{key}` has a field `{f}`: WebDataset keys must not contain dots (the key was probably `{key}.{}`)", f.trim_end_matches(".json")),
            ),
            None => (Code::MissingJson, format!("{shown}: sample {key} (identity {identity}) has no `{key}.json` member")),
        };
        problems.push(whole(&identity, code, message));
        return (identity, Vec::new(), problems);
    };
    let parsed = read_member(tar, json_member)
        .map_err(|e| e.to_string())
        .and_then(|bytes| serde_json::from_slice::<SampleJson>(&bytes).map_err(|e| e.to_string()));
    let json = match parsed {
        Ok(json) => json,
        Err(e) => {
            problems.push(whole(
                &identity,
                Code::BadSampleJson,
                format!("{shown}!{}: identity {identity}: {e}", json_member.name),
            ));
            return (identity, Vec::new(), problems);
        }
    };
    identity = json.identity.clone();
    let json_name = &json_member.name;
    let whole = |code: Code, message: String| whole(&identity, code, message);
    let site = SampleSite { shown: &shown, shard_name, key, listed, have_listing };
    problems.extend(json_problems(&json, json_name, &fields, &site, whole));
    let mut found: BTreeMap<String, ImageRef> = BTreeMap::new();
    for entry in &json.expressions {
        let Some(member) = fields.get(entry.field.as_str()) else {
            problems.push(
                Rejection::expression(&identity, &entry.expression, Code::MissingMember, format!("{shown}: identity {identity}, expression {}: {json_name} lists field `{}` but the tar has no member {key}.{}", entry.expression, entry.field, entry.field))
                    .with_source(&shown)
                    .whole_identity(),
            );
            continue;
        };
        let member_shown = format!("{shown}!{}", member.name);
        if !vocabulary.contains(&entry.expression) {
            problems.push(unknown_expression(&identity, &entry.expression, &member_shown, vocabulary));
            continue;
        }
        found.insert(
            entry.expression.clone(),
            ImageRef {
                expression: entry.expression.clone(),
                source: tar.to_path_buf(),
                member: Some(member.name.clone()),
                offset: member.offset,
                length: member.size,
            },
        );
    }
    let present: BTreeSet<String> = found.keys().cloned().collect();
    let missing = missing_expressions(&identity, &format!("{shown} (sample {key})"), &present, vocabulary);
    // A listed-but-absent member already explains its expression; don't report it twice.
    let explained: BTreeSet<Option<String>> =
        problems.iter().filter(|p| p.code == Code::MissingMember).map(|p| p.expression.clone()).collect();
    problems.extend(missing.into_iter().filter(|m| !explained.contains(&m.expression)));
    let images = vocabulary.expressions.iter().filter_map(|e| found.remove(e)).collect();
    (identity, images, problems)
}

/// Where a sample is: its tar (as shown in messages), shard and key, and its row of
/// `webdataset_samples.jsonl` (`have_listing`: whether the release has that file at all).
#[derive(Clone, Copy)]
struct SampleSite<'a> {
    shown: &'a str,
    shard_name: &'a str,
    key: &'a str,
    listed: Option<&'a SamplesRow>,
    have_listing: bool,
}

/// The sample JSON's disagreements with its tar members and with `webdataset_samples.jsonl`.
fn json_problems(
    json: &SampleJson,
    json_name: &str,
    fields: &BTreeMap<&str, &Member>,
    at: &SampleSite,
    whole: impl Fn(Code, String) -> Rejection,
) -> Vec<Rejection> {
    let SampleSite { shown, shard_name, key, listed, have_listing } = *at;
    let identity = &json.identity;
    let mut problems = Vec::new();
    if json.sample_key != *key {
        problems.push(whole(
            Code::JsonMismatch,
            format!(
                "{shown}!{json_name}: identity {identity}: sample_key is `{}` but the members say `{key}`",
                json.sample_key
            ),
        ));
    }
    if json.num_expressions != json.expressions.len() {
        problems.push(whole(
            Code::JsonMismatch,
            format!(
                "{shown}!{json_name}: identity {identity}: num_expressions is {} but {} expressions are listed",
                json.num_expressions,
                json.expressions.len()
            ),
        ));
    }
    match listed {
        Some(row) if row.identity != *identity || row.shard != shard_name || row.num_expressions != json.num_expressions => problems.push(whole(
            Code::MetadataMismatch,
            format!(
                "{SAMPLES_JSONL}: sample {key} says identity {} in {} with {} expressions; the shard says identity {identity} in {shard_name} with {}",
                row.identity, row.shard, row.num_expressions, json.num_expressions
            ),
        )),
        None if have_listing => problems.push(whole(Code::MetadataMismatch, format!("{shown}: sample {key} (identity {identity}) is not listed in {SAMPLES_JSONL}"))),
        _ => {}
    }
    let listed_fields: BTreeSet<&str> = json.expressions.iter().map(|e| e.field.as_str()).collect();
    for field in fields.keys().filter(|f| **f != "json" && !listed_fields.contains(**f)) {
        problems.push(whole(
            Code::JsonMismatch,
            format!("{shown}!{key}.{field}: identity {identity}: member is not listed in {json_name}"),
        ));
    }
    problems
}

fn read_member(tar: &Path, member: &Member) -> std::io::Result<Vec<u8>> {
    read_range(tar, member.offset, member.size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_plus_ext_splitting() {
        assert_eq!(split_member("00000000_id000.close_m_o_e.jpg"), ("00000000_id000".into(), "close_m_o_e.jpg".into()));
        assert_eq!(split_member("dir/a.b/k.x.y"), ("dir/a.b/k".into(), "x.y".into()));
        assert_eq!(split_member("noext"), ("noext".into(), "".into()));
    }
}
