//! The floating-point environment every process that trains runs in: subnormal (denormal)
//! floats flushed to zero.
//!
//! Adam's first moment of a weight whose gradient stays zero (a dead ReLU unit, a pixel
//! that never changes) decays by `beta1` each step into the subnormal range, and there it
//! stops: `0.9` times the smallest subnormal rounds back to itself. Arithmetic on
//! subnormals takes a microcode assist on x86, tens to hundreds of cycles an operation. A
//! Pong checkpoint at 300k steps held 1.16M subnormal floats, 815k of them one layer's
//! 1.6M first moments, and its learner, resumed, trained at half the speed it has with
//! them flushed (`docs/measurements.md`, 2026-12-17). With flush-to-zero and denormals-are-zero such a value is 0.
//!
//! The setting belongs to a thread; a thread created afterwards inherits it (`pthread_create`
//! copies the creator's floating-point environment), while a thread that already exists
//! keeps its own: libgomp's workers are made at their master's first parallel region and
//! keep the setting they had then. So each process sets it first thing in `main`, before
//! libtorch starts a thread, the learner's agent before it sets libtorch's thread count,
//! and the networks' constructor for the thread that runs the optimizer.
//!
//! Rust's own float code is compiled for the default environment (its documentation calls
//! changing it undefined behaviour, since the compiler may fold or move float arithmetic
//! across the change). The setting is therefore made once, before the training code runs,
//! as libtorch's `set_flush_denormal` does; a Rust computation that must see a change made
//! in the same function goes through `std::hint::black_box`.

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
/// zero, or keep them (`on` false). Returns whether the thread now does as asked (false on
/// a CPU whose setting this module cannot change).
pub fn set_flushing(on: bool) -> bool {
    #[cfg(target_arch = "x86_64")]
    set_mxcsr_bits(X86_FTZ_DAZ, on);
    #[cfg(target_arch = "aarch64")]
    {
        let cr = fpcr();
        set_fpcr(if on { cr | ARM_FZ } else { cr & !ARM_FZ });
    }
    flushing() == on
}

/// [`set_flushing`]`(true)`.
pub fn flush_denormals() -> bool {
    set_flushing(true)
}

/// Runs `f` with subnormals kept (`flush` false) or flushed on this thread, then restores
/// the setting it found, also when `f` panics.
pub fn with_flushing<T>(flush: bool, f: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            set_flushing(self.0);
        }
    }
    let _restore = Restore(flushing());
    set_flushing(flush);
    f()
}

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr: u32 = 0;
    // SAFETY: stmxcsr stores the 32-bit control register into the given location.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr as *mut u32, options(nostack, preserves_flags)) };
    csr
}

/// Sets (`on`) or clears `bits` of MXCSR in one read-modify-write, so that no float
/// operation's exception flags are lost between the read and the write.
#[cfg(target_arch = "x86_64")]
fn set_mxcsr_bits(bits: u32, on: bool) {
    let mut scratch: u32 = 0;
    let (set, keep) = if on { (bits, u32::MAX) } else { (0, !bits) };
    // SAFETY: the block stores MXCSR into `scratch`, changes only the given control bits
    // (FTZ and DAZ, never a reserved bit) and loads it back; it touches no other memory
    // and no stack. Changing the rounding of subnormals is the point (see the module's
    // note on the compiler's view of it).
    unsafe {
        std::arch::asm!(
            "stmxcsr [{p}]",
            "and dword ptr [{p}], {keep:e}",
            "or dword ptr [{p}], {set:e}",
            "ldmxcsr [{p}]",
            p = in(reg) &mut scratch as *mut u32,
            keep = in(reg) keep,
            set = in(reg) set,
            options(nostack),
        )
    };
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
    // SAFETY: writes back a value read from FPCR with only FZ changed (see the module's
    // note on the compiler's view of it).
    unsafe { std::arch::asm!("msr fpcr, {}", in(reg) cr, options(nomem, nostack, preserves_flags)) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hint::black_box;

    /// The smallest normal f32 times 1/1024: a subnormal unless flushed to zero (FTZ).
    /// Its bits: compared as a float on a thread with denormals-are-zero, a subnormal
    /// equals 0.
    fn tiny_product() -> u32 {
        black_box(black_box(f32::MIN_POSITIVE) * black_box(1.0 / 1024.0)).to_bits()
    }

    /// The smallest subnormal times 2^30: a normal float (about 1.5e-36) unless the
    /// subnormal input is read as zero (DAZ).
    fn from_subnormal() -> u32 {
        black_box(black_box(f32::from_bits(1)) * black_box(2f32.powi(30))).to_bits()
    }

    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn a_flushing_thread_and_the_threads_it_creates_give_zero_for_a_subnormal_result() {
        std::thread::spawn(|| {
            assert!(set_flushing(false));
            assert!(!flushing());
            let kept = f32::from_bits(tiny_product());
            assert!(kept > 0.0 && !kept.is_normal(), "kept: {kept:e}");
            assert_eq!(from_subnormal(), 2f32.powi(-119).to_bits(), "2^-149 times 2^30");
            assert!(flush_denormals());
            assert!(flushing());
            assert_eq!(tiny_product(), 0, "a subnormal result is flushed to zero");
            assert_eq!(from_subnormal(), 0, "a subnormal input is read as zero");
            let child = std::thread::spawn(|| (flushing(), tiny_product(), from_subnormal())).join().unwrap();
            assert_eq!(child, (true, 0, 0), "a thread created after the setting inherits it");
            let inside = with_flushing(false, tiny_product);
            assert_ne!(inside, 0, "with_flushing(false) keeps subnormals");
            assert!(flushing(), "with_flushing restores the setting it found");
            let after_panic = std::panic::catch_unwind(|| with_flushing(false, || panic!("inside")));
            assert!(after_panic.is_err());
            assert!(flushing(), "with_flushing restores the setting when its closure panics");
        })
        .join()
        .unwrap();
    }
}
