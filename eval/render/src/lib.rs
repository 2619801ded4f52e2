//! rhpipe's renderer: an Embree 3 ray caster.
//!
//! - [`Device::scene`] builds a BVH once per mesh; [`Scene`] is queried many times from
//!   many threads.
//! - [`cast_rays`]: Open3D `RaycastingScene.cast_rays`-shaped batches: per ray `t_hit`
//!   (`inf` for a miss), triangle id ([`INVALID_ID`] for a miss), barycentrics and the unit
//!   geometric normal; 16-ray packets (`rtcIntersect16`) on a rayon pool.
//! - [`render`]: a [`Frame`] per camera: hit mask, z-buffer depth, world position,
//!   interpolated shading normal, triangle id, barycentrics, unlit RGB on white, label.
//!   [`render_into`] reuses a frame's buffers; [`render_buffers_into`] with
//!   [`Buffers::Surface`] fills only hit, depth, position, normal and RGB (what the metrics read).
//!   Pixels outside the projection of the scene's bounding box are written as misses
//!   without tracing (`reach`).
//! - [`Scene::closest_point`]: closest point on the surface (`rtcPointQuery`).

pub mod embree;
pub mod frame;
pub mod raycast;
mod reach;

pub use embree::{set_flush_denormals, Device, EmbreeError, Scene, INVALID_ID};
pub use frame::{Buffers, Frame};
pub use raycast::{
    camera_rays, cast_rays, cast_rays_packets, cast_rays_single, render, render_buffers_into, render_into, Ray, RayHit,
    UNTEXTURED_ALBEDO,
};
