//! Real-time helpers for the loops: their settings, absolute-deadline sleep, SCHED_FIFO, CPU
//! pinning, mlockall.

use std::time::Duration;

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute, so lateness does not accumulate).
/// Returns at once if the deadline has passed.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = nix::sys::time::TimeSpec::new(
        (deadline_ns / 1_000_000_000) as _,
        (deadline_ns % 1_000_000_000) as _,
    );
    loop {
        match nix::time::clock_nanosleep(
            nix::time::ClockId::CLOCK_MONOTONIC,
            nix::time::ClockNanosleepFlags::TIMER_ABSTIME,
            &ts,
        ) {
            Err(nix::errno::Errno::EINTR) => continue,
            _ => return,
        }
    }
}

/// Waits until `deadline_ns` with `wait` (given the time left; `Some(true)` if it was woken
/// early because an input may be there, `None` if it cannot wait, such as a port without a
/// file descriptor, and then this sleeps): for [`crate::executor::Ports::wait_until`].
pub fn wait_until_ns(deadline_ns: u64, wait: impl FnOnce(Duration) -> Option<bool>) -> bool {
    let left = Duration::from_nanos(deadline_ns.saturating_sub(crate::now_ns()));
    match wait(left) {
        Some(woken) => woken,
        None => {
            sleep_until_ns(deadline_ns);
            false
        }
    }
}

/// Sets the calling thread's timer slack to 1 ns. A sleep of a normal (not SCHED_FIFO)
/// thread may end up to its timer slack late, 50 us by default; with 1 ns the loop's
/// deadlines are as exact as the kernel's timers allow.
#[allow(unsafe_code)]
pub fn fine_timer_slack() -> std::io::Result<()> {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and touches only this thread.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// What the scheduling request got.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtOutcome {
    /// The policy the thread really runs with, as the kernel reports it ("SCHED_FIFO", ...).
    pub policy: &'static str,
    /// The priority the kernel reports.
    pub priority: i32,
    /// What was refused, each with the kernel's reason.
    pub refused: Vec<String>,
}

fn policy_name(p: i32) -> &'static str {
    match p {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "unknown",
    }
}

/// Applies the requested real-time settings to the calling thread (and a fine timer slack,
/// [`fine_timer_slack`]); what the kernel refuses
/// is reported (and logged as a warning), never fatal: a bench rig without CAP_SYS_NICE
/// still runs, and says so.
#[allow(unsafe_code)]
pub fn apply(fifo_priority: u8, cpu: Option<usize>, lock_memory: bool) -> RtOutcome {
    let mut refused = Vec::new();
    if let Err(e) = fine_timer_slack() {
        refused.push(format!("timer slack of 1 ns: {e}"));
    }
    if let Some(cpu) = cpu {
        let mut set = nix::sched::CpuSet::new();
        let r = set
            .set(cpu)
            .and_then(|_| nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set));
        if let Err(e) = r {
            refused.push(format!("CPU pinning to {cpu}: {e}"));
        }
    }
    if lock_memory {
        use nix::sys::mman::{mlockall, MlockAllFlags};
        if let Err(e) = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
            refused.push(format!("mlockall: {e}"));
        }
    }
    if fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: i32::from(fifo_priority),
        };
        // SAFETY: sched_setscheduler on pid 0 (this thread) with a valid, initialised param.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc != 0 {
            refused.push(format!(
                "SCHED_FIFO priority {fifo_priority}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    // SAFETY: sched_getscheduler(0) only reads this thread's policy.
    let policy = unsafe { libc::sched_getscheduler(0) };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_getparam(0, &mut param) writes one initialised sched_param.
    let _ = unsafe { libc::sched_getparam(0, &mut param) };
    for r in &refused {
        tracing::warn!("real-time setting refused: {r}");
    }
    RtOutcome {
        policy: policy_name(policy),
        priority: param.sched_priority,
        refused,
    }
}
