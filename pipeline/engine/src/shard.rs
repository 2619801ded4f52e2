//! Which shard an identity belongs to.
//!
//! Rule: `shard = u64::from_be_bytes(sha256(identity)[0..8]) % count`. It depends on
//! nothing but the identity's name and the shard count, so the same identity lands in the
//! same shard on every machine, in every run, and in every stage: a downstream shard `i`
//! needs only upstream shard `i` when both use the same count.

use crate::error::EngineError;
use sha2::{Digest, Sha256};
use std::fmt;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ShardSpec {
    pub index: u32,
    pub count: u32,
}

impl ShardSpec {
    pub const GLOBAL: ShardSpec = ShardSpec { index: 0, count: 1 };

    /// Parses the `shard=I/N` selector.
    pub fn parse(text: &str) -> Result<ShardSpec, EngineError> {
        let bad = || EngineError::BadShardSelector { text: text.to_string() };
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let index: u32 = i.trim().parse().map_err(|_| bad())?;
        let count: u32 = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(ShardSpec { index, count })
    }

    pub fn all(count: u32) -> impl Iterator<Item = ShardSpec> {
        (0..count).map(move |index| ShardSpec { index, count })
    }

    pub fn contains(&self, identity: &str) -> bool {
        shard_of(identity, self.count) == self.index
    }

    /// `part-<i>-of-<n>`, the stem of the shard's files.
    pub fn file_stem(&self) -> String {
        format!("part-{}-of-{}", self.index, self.count)
    }
}

impl fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

pub fn shard_of(identity: &str, count: u32) -> u32 {
    let digest = Sha256::digest(identity.as_bytes());
    let mut head = [0u8; 8];
    head.copy_from_slice(&digest[..8]);
    (u64::from_be_bytes(head) % u64::from(count.max(1))) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partition_is_frozen() {
        // These values are part of the on-disk contract (cluster jobs of one run may be
        // built by different rhpipe binaries): they must never change.
        let got: Vec<u32> = ["id000", "id001", "id017", "00000000_id000"].iter().map(|id| shard_of(id, 4)).collect();
        assert_eq!(got, FROZEN_PARTITION);
    }
    // Cross-checked with Python: int.from_bytes(hashlib.sha256(id.encode()).digest()[:8], "big") % 4
    const FROZEN_PARTITION: [u32; 4] = [2, 2, 3, 2];

    #[test]
    fn every_identity_lands_in_exactly_one_shard() {
        for count in [1u32, 2, 3, 7, 64] {
            for n in 0..200 {
                let id = format!("identity-{n}");
                let owners = ShardSpec::all(count).filter(|s| s.contains(&id)).count();
                assert_eq!(owners, 1);
            }
        }
    }

    #[test]
    fn shards_are_roughly_balanced() {
        let mut sizes = [0usize; 4];
        for n in 0..4000 {
            sizes[shard_of(&format!("id{n:05}"), 4) as usize] += 1;
        }
        assert!(sizes.iter().all(|&s| (850..1150).contains(&s)), "{sizes:?}");
    }

    #[test]
    fn selector_parsing() {
        assert_eq!(ShardSpec::parse("2/8").unwrap(), ShardSpec { index: 2, count: 8 });
        for bad in ["8/8", "1", "a/2", "0/0", "-1/3"] {
            assert!(ShardSpec::parse(bad).is_err(), "{bad}");
        }
    }
}
