//! Signals between the project's own processes: the one binding of kill(2) and prctl(2)
//! that the supervisor, the experiment runner, the soak and the tests share.

/// A signal the project sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// SIGHUP (the terminal went away).
    Hup,
    /// SIGINT (Ctrl-C): a learner stops at a tick boundary and saves; an attacker detaches.
    Int,
    /// SIGKILL (`kill -9`).
    Kill,
    /// SIGTERM.
    Term,
    /// SIGCONT.
    Cont,
    /// SIGSTOP.
    Stop,
}

impl Signal {
    /// The signal's number.
    pub fn number(self) -> i32 {
        match self {
            Signal::Hup => libc::SIGHUP,
            Signal::Int => libc::SIGINT,
            Signal::Kill => libc::SIGKILL,
            Signal::Term => libc::SIGTERM,
            Signal::Cont => libc::SIGCONT,
            Signal::Stop => libc::SIGSTOP,
        }
    }
}

/// Sends `sig` to the one process `pid`; false if there is no such process.
///
/// Panics on pid 0 or 1, which would name this process group or every process.
pub fn signal(pid: u32, sig: Signal) -> bool {
    assert!(pid > 1, "refusing to signal process {pid}");
    // SAFETY: kill(2) with a positive pid signals exactly that process.
    unsafe { libc::kill(pid as libc::pid_t, sig.number()) == 0 }
}

/// Whether the process `pid` exists (kill(2) with signal 0: nothing is sent).
pub fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists and may be signalled.
    pid > 0 && unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
}

/// Sends `sig` to every process of the group `pgid` (led by a process started with
/// `process_group(0)`); false if the group is empty.
pub fn signal_group(pgid: u32, sig: Signal) -> bool {
    assert!(pgid > 1, "refusing to signal process group {pgid}");
    // SAFETY: kill(2) with a negative pid signals exactly that process group.
    unsafe { libc::kill(-(pgid as libc::pid_t), sig.number()) == 0 }
}

/// Marks this process non-dumpable (prctl `PR_SET_DUMPABLE` 0): no core dumps, and another
/// process of the same user can no longer ptrace it or read its memory through /proc, so
/// the run key it holds stays in it (root can still read it).
pub fn no_dump() -> std::io::Result<()> {
    // SAFETY: prctl(2) with PR_SET_DUMPABLE touches no memory of ours.
    if unsafe { libc::prctl(libc::PR_SET_DUMPABLE, 0 as libc::c_ulong, 0, 0, 0) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// For `Command::pre_exec` in a supervisor: the child gets SIGTERM when the supervisor
/// dies (even by SIGKILL), so no pipeline process outlives it. Fails if the supervisor
/// is already gone.
pub fn stop_with_parent(parent: u32) -> std::io::Result<()> {
    // SAFETY: prctl(2) and getppid(2) are async-signal-safe and touch no memory of ours.
    unsafe {
        if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        if libc::getppid() as u32 != parent {
            return Err(std::io::Error::other("the supervisor died while starting this process"));
        }
    }
    Ok(())
}

/// Every process with `arg` as a word of its command line (an argument, or a word of one),
/// as (pid, its arguments, the program first), read from `/proc`.
pub fn processes_with_arg(arg: &str) -> Vec<(u32, Vec<String>)> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    let mut found = Vec::new();
    for e in entries.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).filter(|a| !a.is_empty()).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if args.iter().any(|a| a.split(' ').any(|w| w == arg)) {
            found.push((pid, args));
        }
    }
    found
}
