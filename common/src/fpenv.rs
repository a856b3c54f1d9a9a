//! The floating-point environment every process that trains runs in: subnormal (denormal)
//! floats flushed to zero.
//!
//! Adam's first moment of a weight whose gradient stays zero (a dead ReLU unit, a pixel
//! that never changes) decays by `beta1` each step into the subnormal range, and there it
//! stops: `0.9` times the smallest subnormal rounds back to itself. Arithmetic on
//! subnormals takes a microcode assist on x86, tens to hundreds of cycles an operation. A
//! Pong checkpoint at 300k steps held 1.1M subnormal first moments out of 3.3M, and its
//! learner trained at less than half the speed of a fresh one (`docs/measurements.md`,
//! 2026-12-17). With flush-to-zero and denormals-are-zero such a value is 0.
//!
//! The setting belongs to a thread; a thread created afterwards inherits it (`pthread_create`
//! copies the creator's floating-point environment), so each process sets it first thing in
//! `main`, before libtorch starts its worker threads, and [`flush_denormals`] is also called
//! where the networks are built so that the thread which runs the optimizer always has it.

/// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6).
#[cfg(target_arch = "x86_64")]
const X86_FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

/// FPCR's flush-to-zero (bit 24).
#[cfg(target_arch = "aarch64")]
const ARM_FZ: u64 = 1 << 24;

/// Whether this thread flushes subnormal floats to zero.
pub fn flushing() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        mxcsr() & X86_FTZ_DAZ == X86_FTZ_DAZ
    }
    #[cfg(target_arch = "aarch64")]
    {
        fpcr() & ARM_FZ != 0
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Makes this thread (and the threads it creates from now on) flush subnormal floats to
/// zero, or keep them (`on` false). Returns whether the CPU's setting could be changed.
pub fn set_flushing(on: bool) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let csr = mxcsr();
        set_mxcsr(if on { csr | X86_FTZ_DAZ } else { csr & !X86_FTZ_DAZ });
        true
    }
    #[cfg(target_arch = "aarch64")]
    {
        let cr = fpcr();
        set_fpcr(if on { cr | ARM_FZ } else { cr & !ARM_FZ });
        true
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        let _ = on;
        false
    }
}

/// [`set_flushing`]`(true)`.
pub fn flush_denormals() -> bool {
    set_flushing(true)
}

/// Runs `f` with subnormals kept (`flush` false) or flushed on this thread, then restores
/// the setting it found.
pub fn with_flushing<T>(flush: bool, f: impl FnOnce() -> T) -> T {
    let before = flushing();
    set_flushing(flush);
    let out = f();
    set_flushing(before);
    out
}

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr: u32 = 0;
    // SAFETY: stmxcsr stores the 32-bit control register into the given location.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr as *mut u32, options(nostack, preserves_flags)) };
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(csr: u32) {
    // SAFETY: ldmxcsr loads a control word read by `mxcsr` with only FTZ/DAZ changed;
    // no reserved bit is set.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr as *const u32, options(nostack, preserves_flags)) };
}

#[cfg(target_arch = "aarch64")]
fn fpcr() -> u64 {
    let cr: u64;
    // SAFETY: reading FPCR has no side effect.
    unsafe { std::arch::asm!("mrs {}, fpcr", out(reg) cr, options(nomem, nostack, preserves_flags)) };
    cr
}

#[cfg(target_arch = "aarch64")]
fn set_fpcr(cr: u64) {
    // SAFETY: writes back a value read from FPCR with only FZ changed.
    unsafe { std::arch::asm!("msr fpcr, {}", in(reg) cr, options(nomem, nostack, preserves_flags)) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hint::black_box;

    /// The smallest normal f32 times 1/1024: a subnormal unless flushed.
    fn tiny_product() -> f32 {
        black_box(f32::MIN_POSITIVE) * black_box(1.0 / 1024.0)
    }

    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn a_flushing_thread_and_the_threads_it_creates_give_zero_for_a_subnormal_result() {
        std::thread::spawn(|| {
            assert!(set_flushing(false));
            assert!(!flushing());
            let kept = tiny_product();
            assert!(kept > 0.0 && !kept.is_normal(), "kept: {kept:e}");
            assert!(flush_denormals());
            assert!(flushing());
            assert_eq!(tiny_product(), 0.0);
            let child = std::thread::spawn(|| (flushing(), tiny_product())).join().unwrap();
            assert_eq!(child, (true, 0.0), "a thread created after the setting inherits it");
            let inside = with_flushing(false, tiny_product);
            // Its bits: compared as a float on this (flushing) thread it would equal 0.
            assert_ne!(inside.to_bits(), 0, "with_flushing(false) keeps subnormals");
            assert!(flushing(), "with_flushing restores the setting it found");
        })
        .join()
        .unwrap();
    }
}
