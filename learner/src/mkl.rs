//! Which MKL code path libtorch's CPU kernels take on x86 CPUs not made by Intel.
//!
//! The MKL inside libtorch (`libtorch_cpu.so`) asks `mkl_serv_intel_cpu_true` whether the CPU
//! is Intel's. Where it is not, MKL takes its non-Intel path: `def` kernels (on the AMD EPYC
//! of 2026-12-23 `mkl_blas_def_sgemm_kernel_0_zen` and its packing routines). Bypassing it
//! took 13-26% off a Pong attacker's time per tick there and nothing measurable off a
//! minatar-breakout one (docs/measurements.md, 2026-12-24). libtorch exports the function and
//! calls it through its PLT, so a definition in the executable's dynamic symbol table takes
//! its place: this one answers yes, and MKL then picks its kernels by the CPU's feature flags
//! as on Intel's (`mkl_blas_avx2_sgemm_*` on that EPYC). The answer holds for every MKL
//! routine of the process, not only sgemm. `RDATTACK_MKL_VENDOR_CHECK` set to anything but
//! empty or `0` gives MKL's own answer back (the CPUID vendor string); `bench sps` times both.
//! The two paths sum in other orders, so on such a CPU they give different bits: the learner
//! records which it ran from each step on ([`mode`]; the checkpoint's and `summary.json`'s
//! `mkl_from`, warning on a resume that changes it), and the runner's machine line shows it.
//!
//! The linker puts the symbol in the dynamic table because `libtorch_cpu.so`, linked into
//! every binary that holds this crate, defines it too; [`link_hook`] is the call that keeps
//! this object in the link.

use std::os::raw::c_int;
use std::sync::OnceLock;

/// The environment variable that keeps MKL's own vendor check.
pub const VENDOR_CHECK_VAR: &str = "RDATTACK_MKL_VENDOR_CHECK";

/// Whether `RDATTACK_MKL_VENDOR_CHECK` asks for MKL's own check (read once per process).
pub fn vendor_check_kept() -> bool {
    static KEEP: OnceLock<bool> = OnceLock::new();
    *KEEP.get_or_init(|| std::env::var_os(VENDOR_CHECK_VAR).is_some_and(|v| !v.is_empty() && v != "0"))
}

/// Whether the CPUID vendor string is "GenuineIntel" (what MKL's own check answers).
pub fn is_genuine_intel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUID leaf 0 exists on every x86-64 CPU.
        let r = std::arch::x86_64::__cpuid(0);
        let mut vendor = [0u8; 12];
        vendor[..4].copy_from_slice(&r.ebx.to_le_bytes());
        vendor[4..8].copy_from_slice(&r.edx.to_le_bytes());
        vendor[8..].copy_from_slice(&r.ecx.to_le_bytes());
        &vendor == b"GenuineIntel"
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the hook changes anything here: an x86-64 CPU not made by Intel.
pub fn applies() -> bool {
    cfg!(target_arch = "x86_64") && !is_genuine_intel()
}

/// MKL's question, answered once for the whole process (see the module's text).
#[no_mangle]
pub extern "C" fn mkl_serv_intel_cpu_true() -> c_int {
    static ANSWER: OnceLock<c_int> = OnceLock::new();
    *ANSWER.get_or_init(|| c_int::from(!vendor_check_kept() || is_genuine_intel()))
}

/// Keeps [`mkl_serv_intel_cpu_true`] in the binary: every binary that makes networks calls
/// this (`Nets::new`), so each holds the hook.
pub fn link_hook() {
    std::hint::black_box(mkl_serv_intel_cpu_true as extern "C" fn() -> c_int);
}

/// The process's MKL path in a word, for records: `intel` (an Intel CPU), `feature-flags`
/// (the hook's answer), `vendor-check` (MKL's own non-Intel path), `none` (not x86-64).
pub fn mode() -> &'static str {
    link_hook();
    match (cfg!(target_arch = "x86_64"), is_genuine_intel(), vendor_check_kept()) {
        (false, _, _) => "none",
        (true, true, _) => "intel",
        (true, false, false) => "feature-flags",
        (true, false, true) => "vendor-check",
    }
}

/// The same for logs and benchmark tables.
pub fn kernels() -> &'static str {
    match mode() {
        "none" => "MKL: not on this architecture",
        "intel" => "MKL: Intel CPU, kernels by its feature flags",
        "feature-flags" => "MKL: vendor check bypassed, kernels by the CPU's feature flags",
        _ => "MKL: vendor check kept, its non-Intel (def) kernels",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_process_wide_definition_is_this_crates() {
        // What libtorch's PLT call binds to: the first definition in the process's global
        // scope. Without the hook in the test binary's dynamic table this is libtorch's own.
        link_hook();
        let name = std::ffi::CString::new("mkl_serv_intel_cpu_true").unwrap();
        // SAFETY: a NUL-terminated name looked up in the process's global scope.
        let found = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
        assert!(!found.is_null(), "nothing in the global scope defines mkl_serv_intel_cpu_true: libtorch_cpu.so is not loaded and the hook is not exported");
        assert_eq!(found as usize, mkl_serv_intel_cpu_true as *const () as usize, "the process's mkl_serv_intel_cpu_true is libtorch's, not this crate's");
    }
}
