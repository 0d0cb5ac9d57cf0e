//! Large parameter buffers backed by transparent huge pages (docs/model.md §Performance model: the table
//! lookups are the top of the profile). Tables are tens of MB and read at random; with 4 KiB pages nearly
//! every fine-level lookup misses the TLB, and under virtualisation a page walk is expensive. This host has
//! THP in `madvise` mode, so the buffers ask for it before their first touch.

/// A `Vec` of `n` copies of `fill`, its pages advised as huge before they are first written.
pub(crate) fn huge_vec<T: Copy>(n: usize, fill: T) -> Vec<T> {
    let mut v: Vec<T> = Vec::with_capacity(n);
    advise_huge(v.as_mut_ptr() as *mut u8, n * std::mem::size_of::<T>());
    v.resize(n, fill);
    v
}

/// A huge-page-backed copy of `src`.
pub(crate) fn huge_copy<T: Copy>(src: &[T]) -> Vec<T> {
    let mut v: Vec<T> = Vec::with_capacity(src.len());
    advise_huge(v.as_mut_ptr() as *mut u8, std::mem::size_of_val(src));
    v.extend_from_slice(src);
    v
}

#[cfg(target_os = "linux")]
fn advise_huge(ptr: *mut u8, len: usize) {
    const MADV_HUGEPAGE: i32 = 14;
    const HUGE: usize = 2 << 20;
    unsafe extern "C" {
        fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
    }
    // Only the whole 2 MiB pages inside the allocation; small buffers are left alone.
    let start = (ptr as usize).div_ceil(HUGE) * HUGE;
    let end = (ptr as usize + len) / HUGE * HUGE;
    if end > start {
        // SAFETY: the range lies inside an allocation we own; madvise only changes paging policy and
        // its failure (e.g. THP disabled) is harmless, so the result is ignored.
        unsafe {
            madvise(start as *mut std::ffi::c_void, end - start, MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge(_ptr: *mut u8, _len: usize) {}
