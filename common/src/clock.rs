//! The host's monotonic clock in nanoseconds (CLOCK_MONOTONIC), used for the one-way
//! latency stamps in every message header. Stamps from two hosts are never compared.

use std::sync::OnceLock;
use std::time::Instant;

static EPOCH: OnceLock<Instant> = OnceLock::new();

/// Nanoseconds on this host's monotonic clock. All processes on one host share the
/// kernel's CLOCK_MONOTONIC, so the difference of two stamps taken in two processes is a
/// one-way latency.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc_timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the struct we pass; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { clock_gettime(CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        // Fall back to a process-local clock; only reachable on a non-Linux kernel.
        return EPOCH.get_or_init(Instant::now).elapsed().as_nanos() as u64;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[repr(C)]
struct libc_timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

const CLOCK_MONOTONIC: i32 = 1;

extern "C" {
    fn clock_gettime(clk_id: i32, tp: *mut libc_timespec) -> i32;
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_clock_never_goes_back() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(b >= a && a > 0);
    }
}

/// Seconds since the Unix epoch by the wall clock (names of run folders and run ids).
pub fn unix_time() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}
