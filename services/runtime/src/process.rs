//! Stopping gecko's child processes: SIGTERM (they drop their iceoryx2 nodes and leave
//! nothing behind), then SIGKILL if they do not stop in time.

use std::process::Child;
use std::time::{Duration, Instant};

/// Asks `child` to stop with SIGTERM and waits up to `grace`; then kills it. Returns whether
/// it stopped by itself (true also when it had already exited).
pub fn terminate(child: &mut Child, grace: Duration) -> bool {
    if let Ok(Some(_)) = child.try_wait() {
        return true;
    }
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
    let until = Instant::now() + grace;
    while Instant::now() < until {
        if let Ok(Some(_)) = child.try_wait() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    false
}
