//! A small hand-written binding of Embree 3's `rtcore.h` (3.13, `RTC_MAX_INSTANCE_LEVEL_COUNT
//! = 1`, `RTC_MIN_WIDTH = 0`, as Debian builds it): only what rhpipe calls. Struct layouts
//! are checked at compile time against the sizes the C header gives (measured with a C
//! program on Debian 12's `libembree-dev`), and wrapped in `Send + Sync` device and scene
//! types: Embree allows concurrent queries on a committed scene.

use rhpipe_geometry::{Mesh, Vec3};
use std::ffi::{c_char, c_void};
use std::ptr;

pub const INVALID_ID: u32 = u32::MAX;
const RTC_FORMAT_UINT3: u32 = 0x5003;
const RTC_FORMAT_FLOAT3: u32 = 0x9003;
const RTC_BUFFER_TYPE_INDEX: u32 = 0;
const RTC_BUFFER_TYPE_VERTEX: u32 = 1;
const RTC_GEOMETRY_TYPE_TRIANGLE: u32 = 0;
const RTC_SCENE_FLAG_ROBUST: u32 = 1 << 2;
const RTC_BUILD_QUALITY_HIGH: u32 = 2;
pub(crate) const RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT: u32 = 0;
pub(crate) const RTC_INTERSECT_CONTEXT_FLAG_COHERENT: u32 = 1;

type RtcDevice = *mut c_void;
type RtcScene = *mut c_void;
type RtcGeometry = *mut c_void;

#[repr(C, align(16))]
#[derive(Clone, Copy, Debug)]
pub(crate) struct RtcRayHit {
    pub org: [f32; 3],
    pub tnear: f32,
    pub dir: [f32; 3],
    pub time: f32,
    pub tfar: f32,
    pub mask: u32,
    pub id: u32,
    pub flags: u32,
    pub ng: [f32; 3],
    pub u: f32,
    pub v: f32,
    pub prim_id: u32,
    pub geom_id: u32,
    pub inst_id: u32,
}

#[repr(C, align(64))]
pub(crate) struct RtcRayHit16 {
    pub org_x: [f32; 16],
    pub org_y: [f32; 16],
    pub org_z: [f32; 16],
    pub tnear: [f32; 16],
    pub dir_x: [f32; 16],
    pub dir_y: [f32; 16],
    pub dir_z: [f32; 16],
    pub time: [f32; 16],
    pub tfar: [f32; 16],
    pub mask: [u32; 16],
    pub id: [u32; 16],
    pub flags: [u32; 16],
    pub ng_x: [f32; 16],
    pub ng_y: [f32; 16],
    pub ng_z: [f32; 16],
    pub u: [f32; 16],
    pub v: [f32; 16],
    pub prim_id: [u32; 16],
    pub geom_id: [u32; 16],
    pub inst_id: [u32; 16],
}

#[repr(C, align(64))]
pub(crate) struct Valid16(pub [i32; 16]);

#[repr(C)]
pub(crate) struct RtcIntersectContext {
    pub flags: u32,
    pub filter: *const c_void,
    pub inst_id: [u32; 1],
}

#[repr(C, align(16))]
struct RtcPointQuery {
    x: f32,
    y: f32,
    z: f32,
    time: f32,
    radius: f32,
}

#[repr(C, align(16))]
struct RtcPointQueryContext {
    world2inst: [[f32; 16]; 1],
    inst2world: [[f32; 16]; 1],
    inst_id: [u32; 1],
    inst_stack_size: u32,
}

#[repr(C, align(16))]
struct RtcPointQueryFunctionArguments {
    query: *mut RtcPointQuery,
    user_ptr: *mut c_void,
    prim_id: u32,
    geom_id: u32,
    context: *mut RtcPointQueryContext,
    similarity_scale: f32,
}

type RtcPointQueryFunction = unsafe extern "C" fn(args: *mut RtcPointQueryFunctionArguments) -> bool;

// The sizes `sizeof` gives for these structs in Embree 3.13.5's headers.
const _: () = assert!(size_of::<RtcRayHit>() == 80 && align_of::<RtcRayHit>() == 16);
const _: () = assert!(size_of::<RtcRayHit16>() == 1280 && align_of::<RtcRayHit16>() == 64);
const _: () = assert!(size_of::<RtcIntersectContext>() == 24);
const _: () = assert!(size_of::<RtcPointQuery>() == 32);
const _: () = assert!(size_of::<RtcPointQueryContext>() == 144);
const _: () = assert!(size_of::<RtcPointQueryFunctionArguments>() == 48);
const _: () = assert!(std::mem::offset_of!(RtcPointQueryFunctionArguments, prim_id) == 16);
const _: () = assert!(std::mem::offset_of!(RtcPointQueryFunctionArguments, context) == 24);
const _: () = assert!(std::mem::offset_of!(RtcPointQueryFunctionArguments, similarity_scale) == 32);

#[link(name = "embree3")]
unsafe extern "C" {
    fn rtcNewDevice(config: *const c_char) -> RtcDevice;
    fn rtcReleaseDevice(device: RtcDevice);
    fn rtcGetDeviceError(device: RtcDevice) -> u32;
    fn rtcNewScene(device: RtcDevice) -> RtcScene;
    fn rtcSetSceneFlags(scene: RtcScene, flags: u32);
    fn rtcSetSceneBuildQuality(scene: RtcScene, quality: u32);
    fn rtcCommitScene(scene: RtcScene);
    fn rtcReleaseScene(scene: RtcScene);
    fn rtcNewGeometry(device: RtcDevice, kind: u32) -> RtcGeometry;
    fn rtcSetNewGeometryBuffer(
        geometry: RtcGeometry,
        kind: u32,
        slot: u32,
        format: u32,
        stride: usize,
        count: usize,
    ) -> *mut c_void;
    fn rtcCommitGeometry(geometry: RtcGeometry);
    fn rtcAttachGeometry(scene: RtcScene, geometry: RtcGeometry) -> u32;
    fn rtcReleaseGeometry(geometry: RtcGeometry);
    fn rtcIntersect1(scene: RtcScene, context: *mut RtcIntersectContext, rayhit: *mut RtcRayHit);
    fn rtcIntersect16(valid: *const i32, scene: RtcScene, context: *mut RtcIntersectContext, rayhit: *mut RtcRayHit16);
    fn rtcPointQuery(
        scene: RtcScene,
        query: *mut RtcPointQuery,
        context: *mut RtcPointQueryContext,
        func: Option<RtcPointQueryFunction>,
        user_ptr: *mut c_void,
    ) -> bool;
}

#[derive(Debug, thiserror::Error)]
pub enum EmbreeError {
    #[error("Embree: cannot create a device (error code {0}); is libembree3 installed?")]
    Device(u32),
    #[error("Embree: {what} failed (error code {code})")]
    Call { what: &'static str, code: u32 },
}

/// Sets flush-to-zero and denormals-are-zero on the calling thread, as Embree asks of
/// every thread that calls it (it warns and slows down without them).
pub fn set_flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: reads and writes the calling thread's MXCSR register only.
    unsafe {
        let mut csr: u32 = 0;
        std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
        let wanted = csr | 0x8040; // FTZ (bit 15) | DAZ (bit 6)
        if wanted != csr {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &wanted, options(nostack));
        }
    }
}

pub struct Device {
    raw: RtcDevice,
}

// SAFETY: an Embree device may be used from any thread.
unsafe impl Send for Device {}
unsafe impl Sync for Device {}

impl Device {
    /// `config` is Embree's device configuration string (e.g. `"threads=2,verbose=0"`).
    pub fn new(config: &str) -> Result<Device, EmbreeError> {
        let text = std::ffi::CString::new(config).unwrap_or_default();
        // SAFETY: a valid NUL-terminated string; a null result is checked.
        let raw = unsafe { rtcNewDevice(text.as_ptr()) };
        if raw.is_null() {
            // SAFETY: null device queries the thread-local error of rtcNewDevice.
            return Err(EmbreeError::Device(unsafe { rtcGetDeviceError(ptr::null_mut()) }));
        }
        Ok(Device { raw })
    }

    fn check(&self, what: &'static str) -> Result<(), EmbreeError> {
        // SAFETY: valid device.
        match unsafe { rtcGetDeviceError(self.raw) } {
            0 => Ok(()),
            code => Err(EmbreeError::Call { what, code }),
        }
    }

    /// Builds the BVH of a triangle mesh (robust mode: no missed hits on shared edges).
    pub fn scene(&self, mesh: &Mesh) -> Result<Scene, EmbreeError> {
        set_flush_denormals();
        // SAFETY: every pointer comes from Embree and is checked through the device error;
        // the buffers are sized exactly to the mesh before being filled.
        unsafe {
            let scene = rtcNewScene(self.raw);
            rtcSetSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
            rtcSetSceneBuildQuality(scene, RTC_BUILD_QUALITY_HIGH);
            if !mesh.triangles.is_empty() {
                let geometry = rtcNewGeometry(self.raw, RTC_GEOMETRY_TYPE_TRIANGLE);
                let vertices = rtcSetNewGeometryBuffer(
                    geometry,
                    RTC_BUFFER_TYPE_VERTEX,
                    0,
                    RTC_FORMAT_FLOAT3,
                    12,
                    mesh.positions.len(),
                ) as *mut f32;
                let indices = rtcSetNewGeometryBuffer(
                    geometry,
                    RTC_BUFFER_TYPE_INDEX,
                    0,
                    RTC_FORMAT_UINT3,
                    12,
                    mesh.triangles.len(),
                ) as *mut u32;
                self.check("allocating geometry buffers")?;
                ptr::copy_nonoverlapping(mesh.positions.as_ptr() as *const f32, vertices, mesh.positions.len() * 3);
                ptr::copy_nonoverlapping(mesh.triangles.as_ptr() as *const u32, indices, mesh.triangles.len() * 3);
                rtcCommitGeometry(geometry);
                rtcAttachGeometry(scene, geometry);
                rtcReleaseGeometry(geometry);
            }
            rtcCommitScene(scene);
            self.check("building the scene")?;
            let bounds = (!mesh.triangles.is_empty()).then(|| {
                let (lo, hi) = mesh.bounds();
                [lo, hi]
            });
            Ok(Scene { raw: scene, positions: mesh.positions.clone(), triangles: mesh.triangles.clone(), bounds })
        }
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        // SAFETY: released once; scenes hold their own reference.
        unsafe { rtcReleaseDevice(self.raw) }
    }
}

/// A committed BVH over one triangle mesh; queries are thread-safe.
pub struct Scene {
    raw: RtcScene,
    positions: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    /// The (min, max) corners of the vertices; `None` for a scene without triangles.
    bounds: Option<[Vec3; 2]>,
}

// SAFETY: Embree permits concurrent intersect and point queries on a committed scene.
unsafe impl Send for Scene {}
unsafe impl Sync for Scene {}

impl Drop for Scene {
    fn drop(&mut self) {
        // SAFETY: released once.
        unsafe { rtcReleaseScene(self.raw) }
    }
}

fn context(flags: u32) -> RtcIntersectContext {
    RtcIntersectContext { flags, filter: ptr::null(), inst_id: [INVALID_ID] }
}

impl Scene {
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// The (min, max) corners of the scene's vertices; `None` without triangles.
    pub fn bounds(&self) -> Option<[Vec3; 2]> {
        self.bounds
    }

    pub(crate) fn intersect1(&self, ray: &mut RtcRayHit) {
        let mut ctx = context(RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT);
        // SAFETY: valid scene, context and aligned ray.
        unsafe { rtcIntersect1(self.raw, &mut ctx, ray) }
    }

    pub(crate) fn intersect16(&self, valid: &Valid16, rays: &mut RtcRayHit16, coherent: bool) {
        let flags = if coherent { RTC_INTERSECT_CONTEXT_FLAG_COHERENT } else { RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT };
        let mut ctx = context(flags);
        // SAFETY: valid scene; valid mask and packet are 64-byte aligned as Embree requires.
        unsafe { rtcIntersect16(valid.0.as_ptr(), self.raw, &mut ctx, rays) }
    }

    /// The closest surface point to `point` within `max_distance`: (point, triangle, distance).
    pub fn closest_point(&self, point: Vec3, max_distance: f32) -> Option<(Vec3, u32, f32)> {
        struct Best<'a> {
            scene: &'a Scene,
            query: Vec3,
            point: Vec3,
            triangle: u32,
        }
        unsafe extern "C" fn visit(args: *mut RtcPointQueryFunctionArguments) -> bool {
            // SAFETY: Embree passes the arguments of our own rtcPointQuery call; user_ptr is
            // the `Best` below, alive for the whole call.
            let args = unsafe { &mut *args };
            let best = unsafe { &mut *(args.user_ptr as *mut Best) };
            let query = unsafe { &mut *args.query };
            let Some(tri) = best.scene.triangles.get(args.prim_id as usize) else { return false };
            let [a, b, c] = tri.map(|i| best.scene.positions[i as usize]);
            let p = closest_point_on_triangle(best.query, a, b, c);
            let d = rhpipe_geometry::mesh::norm(rhpipe_geometry::mesh::sub(p, best.query));
            if d < query.radius {
                query.radius = d;
                best.point = p;
                best.triangle = args.prim_id;
                return true;
            }
            false
        }
        if self.triangles.is_empty() {
            return None;
        }
        let mut best = Best { scene: self, query: point, point: [0.0; 3], triangle: INVALID_ID };
        let mut query = RtcPointQuery { x: point[0], y: point[1], z: point[2], time: 0.0, radius: max_distance };
        let mut ctx = RtcPointQueryContext {
            world2inst: [[0.0; 16]],
            inst2world: [[0.0; 16]],
            inst_id: [INVALID_ID],
            inst_stack_size: 0,
        };
        // SAFETY: valid scene, query, context and callback; `best` outlives the call.
        unsafe { rtcPointQuery(self.raw, &mut query, &mut ctx, Some(visit), &mut best as *mut Best as *mut c_void) };
        (best.triangle != INVALID_ID).then_some((best.point, best.triangle, query.radius))
    }
}

/// Closest point of triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5).
pub fn closest_point_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    use rhpipe_geometry::mesh::{dot, sub};
    let add_scaled = |o: Vec3, d: Vec3, s: f32| [o[0] + d[0] * s, o[1] + d[1] * s, o[2] + d[2] * s];
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return add_scaled(a, ab, d1 / (d1 - d3));
    }
    let cp = sub(p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return add_scaled(a, ac, d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return add_scaled(b, sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    add_scaled(add_scaled(a, ab, v), ac, w)
}
