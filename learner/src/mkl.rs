//! Which of MKL's kernels libtorch's CPU matrix products run on x86 CPUs not made by Intel.
//!
//! The MKL inside libtorch (`libtorch_cpu.so`) asks `mkl_serv_intel_cpu_true` whether the CPU
//! is Intel's; where it is not, every sgemm runs MKL's generic `def` kernels whatever vector
//! units the CPU has. On the 2-core AMD EPYC of 2026-12-23 that was 40% of a minatar
//! attacker's samples (docs/measurements.md). libtorch exports the function and calls it
//! through its PLT, so a definition in the executable's dynamic symbol table takes its
//! place: this one answers yes, and MKL then picks its kernels by the CPU's feature flags
//! (AVX2 there) as it does on Intel's. `RDATTACK_MKL_VENDOR_CHECK=1` gives MKL's own answer
//! back (the CPUID vendor string), which is how `bench sps` measures the difference.
//!
//! The linker puts the symbol in the dynamic table because `libtorch_cpu.so`, linked into
//! every binary that holds this crate, defines it too; [`vendor_check_kept`] is the call that
//! keeps this object in the link, and [`kernels`] names the answer for the logs.

use std::os::raw::c_int;
use std::sync::OnceLock;

/// The environment variable that keeps MKL's own vendor check.
pub const VENDOR_CHECK_VAR: &str = "RDATTACK_MKL_VENDOR_CHECK";

fn keep_vendor_check() -> bool {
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

/// MKL's question, answered for the whole process (see the module's text).
#[no_mangle]
pub extern "C" fn mkl_serv_intel_cpu_true() -> c_int {
    c_int::from(!keep_vendor_check() || is_genuine_intel())
}

/// Whether MKL's vendor check is kept (`RDATTACK_MKL_VENDOR_CHECK=1`); referencing the
/// hook here keeps it in every binary that calls this.
pub fn vendor_check_kept() -> bool {
    std::hint::black_box(mkl_serv_intel_cpu_true as extern "C" fn() -> c_int);
    keep_vendor_check()
}

/// How MKL chooses its kernels in this process, for logs and benchmark tables.
pub fn kernels() -> &'static str {
    match (vendor_check_kept(), is_genuine_intel()) {
        (_, true) => "MKL: Intel CPU, kernels by its feature flags",
        (false, false) => "MKL: vendor check bypassed, kernels by the CPU's feature flags",
        (true, false) => "MKL: vendor check kept, generic kernels",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_executable_hook_is_the_one_mkl_finds() {
        // What libtorch's PLT call binds to: the first definition in the process's global
        // scope. Without the hook in the test binary's dynamic table this is libtorch's own.
        crate::mkl::vendor_check_kept();
        let name = std::ffi::CString::new("mkl_serv_intel_cpu_true").unwrap();
        let found = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
        assert!(!found.is_null(), "libtorch_cpu.so defines mkl_serv_intel_cpu_true");
        assert_eq!(found as usize, mkl_serv_intel_cpu_true as usize, "the process's mkl_serv_intel_cpu_true is not this crate's");
        let answer = unsafe { std::mem::transmute::<*mut libc::c_void, extern "C" fn() -> c_int>(found)() };
        assert_eq!(answer == 1, !vendor_check_kept() || is_genuine_intel());
    }
}
