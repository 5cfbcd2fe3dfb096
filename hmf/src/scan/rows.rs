//! Row-parallel loops for the scan kernels on libtorch's own OpenMP threads (through
//! csrc/selective_scan.cpp's `hmf_parallel_rows`). Threads of our own would share the cores
//! with OpenMP workers that keep spinning between libtorch's ops: measured here, a backward on
//! two such threads was no faster than on one.

use super::PARALLEL_WORK;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::marker::PhantomData;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};

extern "C" {
    fn hmf_parallel_rows(
        rows: i64,
        grain: i64,
        body: extern "C" fn(*mut c_void, i64, i64),
        ctx: *mut c_void,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
}

struct Ctx<'a, F> {
    body: &'a F,
    panicked: AtomicBool,
}

extern "C" fn trampoline<F: Fn(usize, usize) + Sync>(ctx: *mut c_void, begin: i64, end: i64) {
    // SAFETY: `ctx` is the `Ctx<F>` that `parallel_rows` passed, alive for the whole call.
    let ctx = unsafe { &*(ctx as *const Ctx<F>) };
    let run = catch_unwind(AssertUnwindSafe(|| {
        (ctx.body)(begin as usize, end as usize)
    }));
    if run.is_err() {
        ctx.panicked.store(true, Ordering::Relaxed);
    }
}

/// `body(begin, end)` over disjoint row ranges that cover `0..rows`: split over libtorch's
/// threads where the call does at least [`PARALLEL_WORK`] updates, in one piece on this thread
/// below (where starting threads costs more than it saves).
pub(super) fn parallel_rows<F: Fn(usize, usize) + Sync>(rows: usize, work: usize, body: F) {
    if rows == 0 {
        return;
    }
    let grain = if work < PARALLEL_WORK { rows } else { 1 };
    let ctx = Ctx {
        body: &body,
        panicked: AtomicBool::new(false),
    };
    let mut err = [0 as c_char; 512];
    // SAFETY: `ctx` outlives the call, which returns only after every range has run.
    let status = unsafe {
        hmf_parallel_rows(
            rows as i64,
            grain as i64,
            trampoline::<F>,
            &ctx as *const Ctx<F> as *mut c_void,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    if status != 0 {
        // SAFETY: the glue wrote a NUL-terminated message.
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy();
        panic!("parallel rows: {msg}");
    }
    assert!(
        !ctx.panicked.load(Ordering::Relaxed),
        "a scan kernel panicked"
    );
}

/// A buffer of whole rows that the bodies of one [`parallel_rows`] write, each its own rows.
pub(super) struct Rows<'a> {
    ptr: *mut f32,
    len: usize,
    per_row: usize,
    _buffer: PhantomData<&'a mut [f32]>,
}

// SAFETY: the bodies of one `parallel_rows` call write disjoint row ranges.
unsafe impl Sync for Rows<'_> {}

impl<'a> Rows<'a> {
    pub(super) fn new(buffer: &'a mut [f32], per_row: usize) -> Self {
        Rows {
            ptr: buffer.as_mut_ptr(),
            len: buffer.len(),
            per_row,
            _buffer: PhantomData,
        }
    }

    /// Rows `begin..end`.
    ///
    /// # Safety
    /// No two live slices from one `Rows` overlap: each body takes only its own range.
    #[allow(clippy::mut_from_ref)]
    pub(super) unsafe fn rows(&self, begin: usize, end: usize) -> &'a mut [f32] {
        let (start, stop) = (begin * self.per_row, end * self.per_row);
        assert!(
            start <= stop && stop <= self.len,
            "rows {begin}..{end} out of range"
        );
        std::slice::from_raw_parts_mut(self.ptr.add(start), stop - start)
    }
}
