//! The identities a training run reads (in memory, or wherever a [`TrainingSet`] keeps
//! them). Not behind the `torch` feature: the `train` stage builds its set either way.

use crate::neighbourhood::TokenField;
use crate::RegHeadError;
use rhpipe_geometry::Mesh;
use std::borrow::Cow;

/// One training identity: its aligned neutral and targets with their voxel tokens.
pub struct IdentityData {
    pub identity: String,
    pub neutral: Mesh,
    pub neutral_field: TokenField,
    pub targets: Vec<(String, Mesh, TokenField)>,
}

/// An aligned mesh and its voxel tokens, as a step reads them from a [`TrainingSet`].
pub struct Shape<'a> {
    pub mesh: Cow<'a, Mesh>,
    pub field: Cow<'a, TokenField>,
}

/// The identities a run trains on. A step reads the one it picks (its neutral and the
/// targets it draws), so a set may keep its data elsewhere (`train` reads it from the cache
/// when a step needs it: training holds one identity's meshes at a time, not the dataset's).
pub trait TrainingSet: Sync {
    /// How many identities.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Identity `i`'s name.
    fn name(&self, i: usize) -> &str;
    /// How many targets identity `i` has.
    fn targets(&self, i: usize) -> usize;
    /// Identity `i`'s neutral.
    fn neutral(&self, i: usize) -> Result<Shape<'_>, RegHeadError>;
    /// Identity `i`'s `t`-th target.
    fn target(&self, i: usize, t: usize) -> Result<Shape<'_>, RegHeadError>;
}

/// A set held in memory.
impl TrainingSet for [IdentityData] {
    fn len(&self) -> usize {
        <[IdentityData]>::len(self)
    }
    fn name(&self, i: usize) -> &str {
        &self[i].identity
    }
    fn targets(&self, i: usize) -> usize {
        self[i].targets.len()
    }
    fn neutral(&self, i: usize) -> Result<Shape<'_>, RegHeadError> {
        Ok(Shape { mesh: Cow::Borrowed(&self[i].neutral), field: Cow::Borrowed(&self[i].neutral_field) })
    }
    fn target(&self, i: usize, t: usize) -> Result<Shape<'_>, RegHeadError> {
        let (_, mesh, field) = &self[i].targets[t];
        Ok(Shape { mesh: Cow::Borrowed(mesh), field: Cow::Borrowed(field) })
    }
}
