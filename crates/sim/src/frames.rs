//! A view of a numpy uint8 array that the Python side renders into in place.
//!
//! The adapters allocate their frame buffers once and overwrite them on every
//! reset/step (`Renderer.render(out=...)`, or a shared-memory block filled by the
//! workers), so the pointer taken here stays valid for the life of the owner, and
//! the bytes only change during calls that take the owner by `&mut`. That is what
//! lets `as_slice` hand out `&[u8]` without copying and without the GIL.

use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;

pub struct FrameBuffer {
    // Keeps the array (and so its memory) alive.
    _array: Py<PyArrayDyn<u8>>,
    ptr: *const u8,
    len: usize,
    shape: Vec<usize>,
}

// SAFETY: the memory is owned by a Python object we keep alive; it is only read
// through `&self` and only written by Python during `&mut` calls of the owner.
unsafe impl Send for FrameBuffer {}

impl FrameBuffer {
    /// Wraps `array`, which must be a C-contiguous uint8 array that is never reallocated.
    pub fn new(array: &Bound<'_, PyAny>) -> PyResult<Self> {
        let array = array.cast::<PyArrayDyn<u8>>().map_err(PyErr::from)?;
        if !array.is_c_contiguous() {
            return Err(pyo3::exceptions::PyValueError::new_err("frame buffer is not C-contiguous"));
        }
        let shape = array.shape().to_vec();
        let len = array.len();
        let ptr = array.data() as *const u8;
        Ok(FrameBuffer { _array: array.clone().unbind(), ptr, len, shape })
    }

    pub fn as_slice(&self) -> &[u8] {
        if self.len == 0 {
            return &[];
        }
        // SAFETY: see the module comment.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
}
