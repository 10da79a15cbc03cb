//! gecko's runtime: what every process needs between its node's decisions and the machine.
//!
//! * [`ports`]: typed topics ([`Topic`] binds a service name to its payload), one
//!   [`Publisher::publish`], one [`PortError`];
//! * [`executor`]: the one loop that reads a node's ports, calls its `update(now, inputs)` and
//!   writes its outputs, clocked in real time or in lockstep;
//! * [`rt`]: absolute-deadline sleep, SCHED_FIFO, CPU pinning, mlockall;
//! * [`notify`]: systemd's sd_notify (ready, watchdog, stopping);
//! * [`preflight`]: the start-up checks every node runs when it is created ([`make_node`]);
//! * [`ratelimit`]: one log line per reason per second for warnings that fire per event;
//! * [`process`]: stopping child processes; [`main_loop::main`]: logging and exit codes of
//!   every binary.
//!
//! The decisions (watchdogs, failsafe, holds) are not here: they are the nodes', with time
//! injected, so that they are unit-tested without a clock.

pub mod executor;
pub mod main_loop;
pub mod notify;
pub mod ports;
pub mod preflight;
pub mod process;
pub mod ratelimit;
pub mod rt;

pub use ports::{
    make_node, open_topic, publisher, quiet_iceoryx2, subscriber, topic, IpcNode, PortError,
    Publisher, Received, Subscriber, Topic, MAX_BUFFER,
};

/// Now on CLOCK_MONOTONIC \[ns\].
pub fn now_ns() -> u64 {
    match nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC) {
        Ok(ts) => (ts.tv_sec() as u64)
            .saturating_mul(1_000_000_000)
            .saturating_add(ts.tv_nsec() as u64),
        // CLOCK_MONOTONIC cannot fail on Linux; 0 reads as "infinitely old" to every watchdog.
        Err(_) => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_is_monotonic() {
        let a = now_ns();
        let b = now_ns();
        assert!(a > 0 && b >= a);
    }
}
