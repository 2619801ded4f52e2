//! Rendering the evaluation views, once per mesh per identity, into reused frames.

use super::*;
use rhpipe_render::EmbreeError;

pub(super) fn maps(f: &Frame) -> Maps<'_> {
    Maps { hit: &f.hit, depth: &f.depth, rgb: &f.rgb }
}

/// A frame's surface points, for the visible Chamfer.
pub fn points(f: &Frame) -> rhpipe_metrics::Points<'_> {
    rhpipe_metrics::Points { position: &f.position, hit: &f.hit }
}

pub(super) fn png(frame: &Frame) -> Option<Vec<u8>> {
    let mut bytes = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut bytes),
        &frame.rgb8(),
        frame.width,
        frame.height,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .ok()?;
    Some(bytes)
}

/// Renders `mesh` from every camera.
pub fn render_all(device: &Device, mesh: &Mesh, cameras: &[Camera]) -> Result<Vec<Frame>, EmbreeError> {
    let mut frames = Vec::new();
    render_all_into(device, mesh, cameras, &mut frames)?;
    Ok(frames)
}

/// [`render_all`] into `frames` (one per camera, reused where they are already there): the
/// stage renders every view of every mesh into a few sets of buffers instead of faulting in
/// fresh memory for each (~70 bytes per pixel).
pub fn render_all_into(
    device: &Device,
    mesh: &Mesh,
    cameras: &[Camera],
    frames: &mut Vec<Frame>,
) -> Result<(), EmbreeError> {
    let scene = device.scene(mesh)?;
    frames.truncate(cameras.len());
    frames.resize_with(cameras.len(), || Frame::empty(0, 0));
    for (camera, frame) in cameras.iter().zip(frames.iter_mut()) {
        // The metrics, regions and amplitudes read the surface buffers only.
        rhpipe_render::render_buffers_into(&scene, mesh, camera, frame, rhpipe_render::Buffers::Surface);
    }
    Ok(())
}

/// Which of an identity's render buffers holds a mesh's renders.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum Slot {
    Target,
    Prediction,
    /// The target neutral's, kept for the identity once a prediction is that mesh.
    Neutral,
}

/// An identity's renders: one set of buffers for the target expressions, one for the
/// predictions (reused from mesh to mesh), and the target neutral's, rendered once and
/// kept when a prediction is that very mesh — every prediction of `identity`, the neutral
/// of `optim` — instead of once per expression. A prediction equal to its target is scored
/// on the target's renders (the same mesh renders the same frames).
pub(super) struct Renders<'a> {
    pub(super) device: &'a Device,
    /// The 8 evaluation views, then the front-view thumbnail.
    pub(super) passes: Vec<Camera>,
    pub(super) neutral: &'a Mesh,
    pub(super) frames: [Vec<Frame>; 3],
    pub(super) thumbnails: [Option<Vec<u8>>; 3],
}

impl<'a> Renders<'a> {
    pub(super) fn new(device: &'a Device, cameras: &[Camera], thumbnail: Camera, neutral: &'a Mesh) -> Self {
        let passes = cameras.iter().cloned().chain([thumbnail]).collect();
        Renders { device, passes, neutral, frames: Default::default(), thumbnails: Default::default() }
    }

    /// Renders a target expression's mesh; returns where its renders are.
    pub(super) fn target(&mut self, mesh: &Mesh) -> Result<Slot, EmbreeError> {
        if *mesh == *self.neutral {
            return self.neutral().map(|()| Slot::Neutral);
        }
        self.render(Slot::Target, mesh).map(|()| Slot::Target)
    }

    /// Renders a prediction of the target `target` whose renders are in `target_slot`.
    pub(super) fn prediction(&mut self, mesh: &Mesh, target: &Mesh, target_slot: Slot) -> Result<Slot, EmbreeError> {
        if *mesh == *target {
            return Ok(target_slot);
        }
        if *mesh == *self.neutral {
            return self.neutral().map(|()| Slot::Neutral);
        }
        self.render(Slot::Prediction, mesh).map(|()| Slot::Prediction)
    }

    pub(super) fn neutral(&mut self) -> Result<(), EmbreeError> {
        // Its frames are there once it has been rendered (a render fills one per pass).
        match self.frames[Slot::Neutral as usize].is_empty() {
            true => self.render(Slot::Neutral, self.neutral),
            false => Ok(()),
        }
    }

    pub(super) fn render(&mut self, slot: Slot, mesh: &Mesh) -> Result<(), EmbreeError> {
        let frames = &mut self.frames[slot as usize];
        render_all_into(self.device, mesh, &self.passes, frames)?;
        self.thumbnails[slot as usize] = frames.last().and_then(png);
        Ok(())
    }

    /// The evaluation views of `slot`'s last render.
    pub(super) fn views(&self, slot: Slot) -> &[Frame] {
        &self.frames[slot as usize][..self.passes.len() - 1]
    }

    pub(super) fn thumbnail(&self, slot: Slot) -> Option<Vec<u8>> {
        self.thumbnails[slot as usize].clone()
    }
}
