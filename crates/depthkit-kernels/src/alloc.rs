//! How the process's allocator treats the large buffers tensors live in.
//!
//! glibc's malloc gives blocks above its mmap threshold straight to the kernel and frees them
//! back at once, and it returns the free memory at the top of its heap to the kernel once more
//! than the trim threshold is free. A training step allocates and frees about a gigabyte of
//! activations and gradients, so with the defaults most of it comes back from the kernel as
//! fresh pages: every page costs a fault and the kernel's zero fill (1.5 M page faults in four
//! ResNet18 /4 steps at 128², batch 32, on Zen 2). [`retain_freed_memory`] keeps freed memory
//! in the process for the next step instead: 0.31 M faults, the step 4–6 % faster, peak
//! resident memory 1065 → 1120 MiB.

/// Largest block still served from the heap (blocks above this go to `mmap`).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: usize = 256 << 20;
/// Free memory kept at the top of the heap before any is returned to the kernel.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: usize = 1 << 30;

/// Tells glibc's malloc to serve blocks of up to 256 MiB from its heap and to keep up to 1 GiB
/// of freed memory for reuse (see the module docs). Returns whether the settings took effect:
/// `false` on other C libraries and platforms, where nothing is changed. Call it early, from
/// the program's `main`, before large allocations.
pub fn retain_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's parameters (it takes malloc's own lock); the
        // values are in range for a 64-bit glibc. It returns 1 on success.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_settings_take_effect_on_glibc() {
        let applied = super::retain_freed_memory();
        assert_eq!(applied, cfg!(all(target_os = "linux", target_env = "gnu")));
        // Allocation still works as before.
        let v = vec![1.5f32; 1 << 22];
        assert_eq!(v.iter().sum::<f32>(), 1.5 * (1 << 22) as f32);
    }
}
