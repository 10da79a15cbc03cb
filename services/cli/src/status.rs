//! `gecko status`: the live health of a running stack.

use std::time::{Duration, Instant};

use anyhow::Result;

use gecko_msgs::{node_kind, run_state, HealthSample};
use gecko_runtime::{make_node, now_ns, subscriber, topic};

fn node_name(k: u8) -> &'static str {
    match k {
        node_kind::CONTROLLER => "controller",
        node_kind::PLANT => "plant",
        node_kind::BRIDGE => "bridge",
        _ => "unknown",
    }
}

fn state_name(s: u8) -> &'static str {
    match s {
        run_state::STARTING => "starting",
        run_state::RUNNING => "running",
        run_state::FAILSAFE => "FAILSAFE",
        run_state::STOPPING => "stopping",
        _ => "unknown",
    }
}

/// Listens to `<prefix>/health` for `wait_s` and prints the newest sample of each process.
pub fn print(prefix: &str, wait_s: f64) -> Result<std::process::ExitCode> {
    gecko_runtime::quiet_iceoryx2();
    let node = make_node("gecko-status")?;
    let sub = subscriber::<topic::Health>(&node, prefix, 64)?;
    let mut newest: Vec<HealthSample> = Vec::new();
    let until = Instant::now() + Duration::from_secs_f64(wait_s.max(0.0));
    while Instant::now() < until {
        while let Some(s) = sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            let h = s.payload;
            match newest
                .iter_mut()
                .find(|n| n.node == h.node && n.pid == h.pid)
            {
                Some(n) if n.stamp_ns <= h.stamp_ns => *n = h,
                Some(_) => {}
                None => newest.push(h),
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if newest.is_empty() {
        println!(
            "no health on {prefix}/health within {wait_s} s: nothing of that stack is running"
        );
        return Ok(std::process::ExitCode::from(1));
    }
    println!(
        "{:<11} {:>7} {:<9} {:>9} {:>8} {:>7} {:>9} {:>8} {:>12} {:>12} {:>8}",
        "node",
        "pid",
        "state",
        "ticks",
        "misses",
        "stale",
        "failsafe",
        "rejected",
        "worst late",
        "worst input",
        "age"
    );
    let now = now_ns();
    for h in &newest {
        println!(
            "{:<11} {:>7} {:<9} {:>9} {:>8} {:>7} {:>9} {:>8} {:>9.1} us {:>9.1} us {:>5.0} ms",
            node_name(h.node),
            h.pid,
            state_name(h.state),
            h.ticks,
            h.deadline_misses,
            h.stale_events,
            h.failsafe_ticks,
            h.rejected,
            h.worst_lateness_ns as f64 / 1e3,
            h.worst_input_age_ns as f64 / 1e3,
            now.saturating_sub(h.stamp_ns) as f64 / 1e6
        );
    }
    Ok(std::process::ExitCode::SUCCESS)
}
