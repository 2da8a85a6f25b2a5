//! The three RGB cameras (overhead, left wrist, right wrist), rendered offscreen by MuJoCo
//! (headless through Mesa's EGL) from the physics state at capture time.
//!
//! Every OpenGL call of every renderer in the process (building one, rendering and reading
//! back, dropping one) holds one process-wide lock. Mesa's software rasteriser (llvmpipe,
//! 22.3 in Debian 12) is not safe with contexts used on several threads at once: mapping a
//! resource for read-back walks the scenes of *every* context of the screen (all contexts of
//! a process share the one EGL display and screen) without those contexts' locks, so a read
//! on one worker while another worker's context resets its scene reads freed memory. That
//! crashed `sim demo` (a segfault in `swrast_dri.so`, `lp_scene_is_resource_referenced`) about
//! once in a few hundred parallel rollouts. llvmpipe rasterises each frame on its own threads
//! (one per core), so serialising the frames costs the parallel rollouts little.

use crate::mjcf;
use crate::world::World;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use robot::camera::{CameraError, Frame};
use std::mem::ManuallyDrop;
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

/// The process-wide lock of every OpenGL call (module docs).
static GL: Mutex<()> = Mutex::new(());

fn gl_lock() -> MutexGuard<'static, ()> {
    // The lock guards no data; a panic while holding it leaves nothing inconsistent.
    GL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Camera names in the order the sim delivers them (the policy package's camera order).
pub const CAMERA_NAMES: [&str; 3] = ["overhead", "left_wrist", "right_wrist"];
const MODEL_CAMERAS: [&str; 3] = ["overhead", "l_wrist", "r_wrist"];

/// An offscreen renderer of the scene's cameras. Not `Send`: render on the thread that made it.
pub struct Cameras {
    /// Dropped under the GL lock ([`Drop`]).
    renderer: ManuallyDrop<MjRenderer>,
    ids: [usize; 3],
    names: Vec<String>,
    width: usize,
    height: usize,
    seq: u64,
}

impl Cameras {
    /// Cameras of `width x height` pixels (at most [`mjcf::MAX_IMAGE`]).
    pub fn new(world: &World, width: usize, height: usize) -> Result<Cameras, CameraError> {
        let (mw, mh) = mjcf::MAX_IMAGE;
        if width == 0 || height == 0 || width > mw || height > mh {
            return Err(CameraError::Open {
                camera: "sim".into(),
                reason: format!("image size {width}x{height} outside 1x1..{mw}x{mh}"),
            });
        }
        let mut ids = [0; 3];
        for (i, n) in MODEL_CAMERAS.iter().enumerate() {
            ids[i] = world
                .model
                .name_to_id(MjtObjBase::mjOBJ_CAMERA, n)
                .ok_or_else(|| CameraError::Open {
                    camera: n.to_string(),
                    reason: "not in the model".into(),
                })?;
        }
        // Built last: nothing after it can fail and drop it outside the GL lock.
        let renderer = {
            let _gl = gl_lock();
            MjRenderer::builder()
                .width(width as u32)
                .height(height as u32)
                .build(&world.model)
                .map_err(|e| CameraError::Open {
                    camera: "sim".into(),
                    reason: format!("offscreen OpenGL (EGL) renderer: {e}"),
                })?
        };
        Ok(Cameras {
            renderer: ManuallyDrop::new(renderer),
            ids,
            names: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
            width,
            height,
            seq: 0,
        })
    }

    /// Camera names.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Image size (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Render every camera of `world` now into `out` (one slot per camera), stamped `time`.
    pub fn render(
        &mut self,
        world: &mut World,
        time: Duration,
        out: &mut [Frame],
    ) -> Result<(), CameraError> {
        if out.len() != 3 {
            return Err(CameraError::BadFrame {
                reason: format!("{} frame slots for 3 cameras", out.len()),
            });
        }
        self.seq += 1;
        for (k, slot) in out.iter_mut().enumerate() {
            self.render_one(world, k, time, slot)?;
        }
        Ok(())
    }

    /// Render camera `k` (index into [`CAMERA_NAMES`]) into `slot`.
    pub fn render_one(
        &mut self,
        world: &mut World,
        k: usize,
        time: Duration,
        slot: &mut Frame,
    ) -> Result<(), CameraError> {
        let dev = |reason: String| CameraError::Device {
            camera: CAMERA_NAMES[k].to_string(),
            reason,
        };
        self.renderer.set_camera(MjvCamera::new_fixed(self.ids[k]));
        {
            // The scene update can rebuild the model's GL resources (a changed model), so it
            // takes the lock too.
            let _gl = gl_lock();
            self.renderer
                .sync_data(&mut world.data)
                .map_err(|e| dev(format!("scene update: {e}")))?;
            self.renderer
                .render()
                .map_err(|e| dev(format!("render: {e}")))?;
        }
        let rgb = self
            .renderer
            .rgb_flat()
            .ok_or_else(|| dev("no RGB buffer".into()))?;
        slot.rgb.clear();
        slot.rgb.extend_from_slice(rgb);
        slot.width = self.width;
        slot.height = self.height;
        slot.time = time;
        slot.seq = self.seq;
        slot.check()
    }
}

impl Drop for Cameras {
    fn drop(&mut self) {
        let _gl = gl_lock();
        // SAFETY: `renderer` is dropped once, here, and never used after.
        unsafe { ManuallyDrop::drop(&mut self.renderer) };
    }
}
