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

/// Hands the pages of `values` that hold only zero bits back to the OS (Linux: `MADV_DONTNEED` on whole
/// pages inside the slice); they read back as zeros, so no value changes, and they take no resident
/// memory until written. Elsewhere nothing.
#[cfg(target_os = "linux")]
pub(crate) fn release_zero_pages(values: &mut [f32]) {
    const MADV_DONTNEED: i32 = 4;
    const SC_PAGESIZE: i32 = 30;
    unsafe extern "C" {
        fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
        fn sysconf(name: std::ffi::c_int) -> std::ffi::c_long;
    }
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { sysconf(SC_PAGESIZE) };
    let Ok(page) = usize::try_from(page) else { return };
    let per_page = page / std::mem::size_of::<f32>();
    if per_page == 0 || !page.is_power_of_two() {
        return;
    }
    let base = values.as_mut_ptr() as usize;
    let first = base.div_ceil(page) * page;
    let skip = (first - base) / std::mem::size_of::<f32>();
    let mut run_start: Option<usize> = None;
    let flush = |from: usize, to: usize| {
        // SAFETY: `from..to` are whole pages inside `values`, which we hold exclusively; the global
        // allocator's memory is private and anonymous, so after MADV_DONTNEED those pages read back
        // as zeros, which is what they held. A failure leaves them as they were, so it is ignored.
        unsafe {
            madvise(from as *mut std::ffi::c_void, to - from, MADV_DONTNEED);
        }
    };
    let whole_pages = values.len().saturating_sub(skip) / per_page;
    for k in 0..whole_pages {
        let stretch = &values[skip + k * per_page..skip + (k + 1) * per_page];
        let zero = stretch.iter().all(|v| v.to_bits() == 0);
        match (zero, run_start) {
            (true, None) => run_start = Some(k),
            (false, Some(s)) => {
                flush(first + s * page, first + k * page);
                run_start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = run_start {
        flush(first + s * page, first + whole_pages * page);
    }
}

#[cfg(not(target_os = "linux"))]
pub(crate) fn release_zero_pages(_values: &mut [f32]) {}

#[cfg(test)]
mod tests {
    /// Released pages read back as the zeros they held; pages with a value, a −0.0 among them, and the
    /// partial pages at either end keep theirs.
    #[test]
    fn released_zero_pages_keep_every_value() {
        let n = 100_003;
        let mut v = vec![0.0f32; n];
        for (i, x) in [(1, 0.5f32), (5000, -0.0), (5001, 1.0), (70_000, -2.0), (n - 1, 3.0)] {
            v[i] = x;
        }
        let before: Vec<u32> = v.iter().map(|x| x.to_bits()).collect();
        let mut released = v.clone();
        super::release_zero_pages(&mut released);
        assert!(released.iter().map(|x| x.to_bits()).eq(before.iter().copied()));
        // Writing after the release works as on any memory.
        released[30_000] = 7.0;
        assert_eq!(released[30_000], 7.0);
        assert_eq!(released[30_001].to_bits(), 0);
    }
}
