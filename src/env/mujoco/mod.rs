//! A small safe layer over MuJoCo 2.2: [`Model`] and [`Data`] own their C pointers and free them
//! on drop; model loading reports MuJoCo's own message. Every `unsafe` block of the crate is in
//! this module.
#![allow(unsafe_code)]

mod ffi;

use std::ffi::{CStr, CString};
use std::os::raw::{c_char, c_int};
use std::path::Path;
use std::ptr::NonNull;

/// Errors from loading a MuJoCo model.
#[derive(Debug, thiserror::Error)]
pub enum MujocoError {
    #[error("MuJoCo could not load model {name}: {message}")]
    Load { name: String, message: String },
    #[error("model file name {0:?} contains a NUL byte")]
    BadName(String),
    #[error("model XML {name} is too large for MuJoCo's virtual file system")]
    TooLarge { name: String },
    #[error(
        "MuJoCo library version {lib} does not match the 2.2 header this crate was built against ({header})"
    )]
    Version { lib: i32, header: i32 },
}

/// The version of the linked MuJoCo library, e.g. 222 for 2.2.2.
pub fn version() -> i32 {
    // SAFETY: mj_version has no preconditions.
    unsafe { ffi::mj_version() }
}

/// A compiled MuJoCo model (`mjModel`). Read-only after loading.
pub struct Model {
    ptr: NonNull<ffi::mjModel>,
}

// SAFETY: an mjModel is never mutated after loading; MuJoCo documents it as shareable across
// threads as long as each thread has its own mjData.
unsafe impl Send for Model {}
unsafe impl Sync for Model {}

impl Model {
    /// Compiles a model from XML text held in memory (no file on disk is read). `name` is the
    /// virtual file name used in MuJoCo's messages.
    pub fn from_xml_str(name: &str, xml: &str) -> Result<Model, MujocoError> {
        let lib = version();
        if lib / 10 != ffi::mjVERSION_HEADER as i32 / 10 {
            return Err(MujocoError::Version {
                lib,
                header: ffi::mjVERSION_HEADER as i32,
            });
        }
        let cname = CString::new(name).map_err(|_| MujocoError::BadName(name.to_string()))?;
        let size = c_int::try_from(xml.len()).map_err(|_| MujocoError::TooLarge {
            name: name.to_string(),
        })?;
        let layout = std::alloc::Layout::new::<ffi::mjVFS>();
        // SAFETY: mjVFS is plain old data (ints, chars, pointers), so all-zero is a valid value;
        // it is ~2 MB, hence the heap. mj_defaultVFS initialises it, mj_makeEmptyFileVFS
        // allocates one buffer of `size` bytes that we fill, and mj_deleteVFS frees it.
        unsafe {
            let vfs = std::alloc::alloc_zeroed(layout) as *mut ffi::mjVFS;
            if vfs.is_null() {
                std::alloc::handle_alloc_error(layout);
            }
            ffi::mj_defaultVFS(vfs);
            let rc = ffi::mj_makeEmptyFileVFS(vfs, cname.as_ptr(), size);
            if rc != 0 {
                ffi::mj_deleteVFS(vfs);
                std::alloc::dealloc(vfs as *mut u8, layout);
                return Err(MujocoError::TooLarge {
                    name: name.to_string(),
                });
            }
            let slot = ((*vfs).nfile - 1) as usize;
            std::ptr::copy_nonoverlapping(
                xml.as_ptr(),
                (*vfs).filedata[slot] as *mut u8,
                xml.len(),
            );
            let result = Self::load(name, &cname, vfs);
            ffi::mj_deleteVFS(vfs);
            std::alloc::dealloc(vfs as *mut u8, layout);
            result
        }
    }

    /// Compiles a model from an XML file on disk.
    pub fn from_xml_file(path: &Path) -> Result<Model, MujocoError> {
        let name = path.display().to_string();
        let cname = CString::new(name.clone()).map_err(|_| MujocoError::BadName(name.clone()))?;
        // SAFETY: a null VFS tells MuJoCo to read from disk.
        unsafe { Self::load(&name, &cname, std::ptr::null()) }
    }

    /// # Safety
    /// `vfs` is null or points to an initialised mjVFS that outlives the call.
    unsafe fn load(name: &str, cname: &CStr, vfs: *const ffi::mjVFS) -> Result<Model, MujocoError> {
        let mut err = [0 as c_char; 1000];
        // SAFETY: the caller guarantees `vfs`; `err` is a writable buffer of the stated size.
        let ptr =
            unsafe { ffi::mj_loadXML(cname.as_ptr(), vfs, err.as_mut_ptr(), err.len() as c_int) };
        match NonNull::new(ptr) {
            Some(ptr) => Ok(Model { ptr }),
            None => {
                // SAFETY: MuJoCo writes a NUL-terminated message into `err`.
                let message = unsafe { CStr::from_ptr(err.as_ptr()) }
                    .to_string_lossy()
                    .into_owned();
                Err(MujocoError::Load {
                    name: name.to_string(),
                    message,
                })
            }
        }
    }

    fn raw(&self) -> &ffi::mjModel {
        // SAFETY: the pointer is valid for the lifetime of self.
        unsafe { self.ptr.as_ref() }
    }

    pub fn nq(&self) -> usize {
        self.raw().nq as usize
    }
    pub fn nv(&self) -> usize {
        self.raw().nv as usize
    }
    pub fn nu(&self) -> usize {
        self.raw().nu as usize
    }
    pub fn nbody(&self) -> usize {
        self.raw().nbody as usize
    }
    pub fn njnt(&self) -> usize {
        self.raw().njnt as usize
    }
    pub fn timestep(&self) -> f64 {
        self.raw().opt.timestep
    }
    /// The default pose `qpos0` (nq values).
    pub fn qpos0(&self) -> &[f64] {
        // SAFETY: qpos0 holds nq mjtNum values owned by the model.
        unsafe { std::slice::from_raw_parts(self.raw().qpos0, self.nq()) }
    }
    /// Total mass of all bodies.
    pub fn total_mass(&self) -> f64 {
        // SAFETY: body_mass holds nbody values owned by the model.
        unsafe { std::slice::from_raw_parts(self.raw().body_mass, self.nbody()) }
            .iter()
            .sum()
    }
    /// Actuator gears (first component per actuator).
    pub fn actuator_gear(&self) -> Vec<f64> {
        // SAFETY: actuator_gear holds nu × 6 values.
        let g = unsafe { std::slice::from_raw_parts(self.raw().actuator_gear, self.nu() * 6) };
        g.chunks(6).map(|c| c[0]).collect()
    }
}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: the pointer came from mj_loadXML and is freed exactly once.
        unsafe { ffi::mj_deleteModel(self.ptr.as_ptr()) }
    }
}

/// Simulation state (`mjData`) for one [`Model`]. Borrows nothing: it keeps the model alive
/// through an `Arc`.
pub struct Data {
    ptr: NonNull<ffi::mjData>,
    model: std::sync::Arc<Model>,
}

// SAFETY: an mjData is owned by exactly one Data and only touched through &mut self.
unsafe impl Send for Data {}

impl Data {
    pub fn new(model: std::sync::Arc<Model>) -> Data {
        // SAFETY: the model pointer is valid; mj_makeData returns null only when out of memory.
        let ptr = unsafe { ffi::mj_makeData(model.ptr.as_ptr()) };
        let ptr = NonNull::new(ptr).expect("MuJoCo could not allocate mjData (out of memory)");
        Data { ptr, model }
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    fn raw(&self) -> &ffi::mjData {
        // SAFETY: valid for the lifetime of self.
        unsafe { self.ptr.as_ref() }
    }

    fn raw_mut(&mut self) -> &mut ffi::mjData {
        // SAFETY: valid for the lifetime of self; &mut self gives exclusive access.
        unsafe { self.ptr.as_mut() }
    }

    pub fn qpos(&self) -> &[f64] {
        // SAFETY: qpos holds nq values owned by this mjData.
        unsafe { std::slice::from_raw_parts(self.raw().qpos, self.model.nq()) }
    }
    pub fn qpos_mut(&mut self) -> &mut [f64] {
        let n = self.model.nq();
        // SAFETY: as above, exclusive through &mut self.
        unsafe { std::slice::from_raw_parts_mut(self.raw_mut().qpos, n) }
    }
    pub fn qvel(&self) -> &[f64] {
        // SAFETY: qvel holds nv values.
        unsafe { std::slice::from_raw_parts(self.raw().qvel, self.model.nv()) }
    }
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        let n = self.model.nv();
        // SAFETY: as above.
        unsafe { std::slice::from_raw_parts_mut(self.raw_mut().qvel, n) }
    }
    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        let n = self.model.nu();
        // SAFETY: ctrl holds nu values.
        unsafe { std::slice::from_raw_parts_mut(self.raw_mut().ctrl, n) }
    }
    pub fn time(&self) -> f64 {
        self.raw().time
    }

    /// `mj_resetData`: back to qpos0, zero velocity, time 0.
    pub fn reset(&mut self) {
        // SAFETY: both pointers are valid and belong together.
        unsafe { ffi::mj_resetData(self.model.ptr.as_ptr(), self.ptr.as_ptr()) }
    }
    /// One `mj_step`.
    pub fn step(&mut self) {
        // SAFETY: as above.
        unsafe { ffi::mj_step(self.model.ptr.as_ptr(), self.ptr.as_ptr()) }
    }
    /// `mj_forward`: recompute derived quantities for the current state.
    pub fn forward(&mut self) {
        // SAFETY: as above.
        unsafe { ffi::mj_forward(self.model.ptr.as_ptr(), self.ptr.as_ptr()) }
    }
    /// `mj_rnePostConstraint`: cacc, cfrc_int, cfrc_ext (as Gymnasium calls after stepping).
    pub fn rne_post_constraint(&mut self) {
        // SAFETY: as above.
        unsafe { ffi::mj_rnePostConstraint(self.model.ptr.as_ptr(), self.ptr.as_ptr()) }
    }
}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: the pointer came from mj_makeData and is freed exactly once.
        unsafe { ffi::mj_deleteData(self.ptr.as_ptr()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_xml_reports_mujoco_message() {
        let err = Model::from_xml_str("broken.xml", "<mujoco><worldbody><body>")
            .err()
            .unwrap();
        let msg = err.to_string();
        assert!(msg.contains("broken.xml"), "{msg}");
        assert!(
            msg.len() > "MuJoCo could not load model broken.xml: ".len(),
            "{msg}"
        );
    }

    #[test]
    fn missing_file_is_an_error() {
        assert!(Model::from_xml_file(Path::new("/nonexistent/model.xml")).is_err());
    }

    #[test]
    fn library_is_2_2() {
        assert_eq!(version() / 10, 22);
    }
}
