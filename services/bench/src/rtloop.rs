//! `gecko bench loop`: a 1 kHz loop on absolute CLOCK_MONOTONIC deadlines, run for a set time
//! under default scheduling and under SCHED_FIFO with CPU pinning and mlockall, each with and
//! without a competing busy process (started here) loading the other core.

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use gecko_runtime::{now_ns, rt};

use crate::{row, BenchError, Report};

/// Lateness above this counts as a tick more than 1 ms late.
const LATE_NS: u64 = 1_000_000;

/// Spins on one CPU for `seconds` (the competing load; `gecko bench-peer busy S CPU`).
pub fn busy(seconds: f64, cpu: Option<usize>) {
    let _ = rt::apply(0, cpu, false);
    let until = now_ns() + (seconds * 1e9) as u64;
    let mut x = 0u64;
    while now_ns() < until {
        for _ in 0..10_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
    }
}

struct Variant {
    name: &'static str,
    fifo: bool,
    load: bool,
}

fn one(seconds: f64, fifo: bool) -> (Vec<u64>, u64, u64, Option<String>) {
    let handle = std::thread::spawn(move || {
        let got = if fifo {
            rt::apply(80, Some(1), true)
        } else {
            rt::apply(0, None, false)
        };
        let refused = (!got.refused.is_empty()).then(|| got.refused.join("; "));
        let period = 1_000_000u64;
        let ticks = (seconds * 1000.0) as usize;
        let mut lateness = Vec::with_capacity(ticks);
        let (mut misses, mut worst_gap, mut last) = (0u64, 0u64, now_ns());
        let mut deadline = now_ns() + period;
        for _ in 0..ticks {
            rt::sleep_until_ns(deadline);
            let now = now_ns();
            let late = now.saturating_sub(deadline);
            lateness.push(late);
            misses += u64::from(late > LATE_NS);
            worst_gap = worst_gap.max(now - last);
            last = now;
            deadline += period;
        }
        (lateness, misses, worst_gap, refused)
    });
    handle
        .join()
        .unwrap_or_else(|_| (Vec::new(), 0, 0, Some("the loop thread panicked".into())))
}

fn spawn_load(
    exe: &std::path::Path,
    seconds: f64,
    cpu: Option<usize>,
) -> Result<Child, BenchError> {
    let mut c = Command::new(exe);
    c.args(["bench-peer", "busy", &seconds.to_string()]);
    if let Some(cpu) = cpu {
        c.arg(cpu.to_string());
    }
    c.stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| BenchError::Other(format!("cannot start the load: {e}")))
}

/// Runs the four variants for `seconds` each.
pub fn run(exe: &std::path::Path, seconds: f64) -> Result<Report, BenchError> {
    let mut report = Report::new("loop");
    report
        .settings
        .push(("seconds per variant".into(), seconds.to_string()));
    report.settings.push(("period".into(), "1 ms".into()));
    let variants = [
        Variant {
            name: "default scheduling",
            fifo: false,
            load: false,
        },
        Variant {
            name: "SCHED_FIFO 80, pinned to CPU 1, mlockall",
            fifo: true,
            load: false,
        },
        Variant {
            name: "default scheduling + busy process",
            fifo: false,
            load: true,
        },
        Variant {
            name: "SCHED_FIFO, pinned + busy process on CPU 0",
            fifo: true,
            load: true,
        },
    ];
    for v in variants {
        let load = if v.load {
            Some(spawn_load(
                exe,
                seconds + 1.0,
                if v.fifo { Some(0) } else { None },
            )?)
        } else {
            None
        };
        if load.is_some() {
            std::thread::sleep(Duration::from_millis(200));
        }
        let (lateness, misses, gap, refused) = one(seconds, v.fifo);
        if let Some(mut l) = load {
            let _ = l.kill();
            let _ = l.wait();
        }
        let mut r = row(v.name, lateness);
        r.extra.push(("ticks > 1 ms late".into(), misses as f64));
        r.extra
            .push(("longest gap [us]".into(), (gap as f64 / 1e3).round()));
        report.rows.push(r);
        if let Some(why) = refused {
            report.notes.push(format!(
                "{}: the kernel refused {why}; measured without it.",
                v.name
            ));
        }
    }
    report.notes.push(
        "lateness = wake-up time minus the absolute deadline (clock_nanosleep TIMER_ABSTIME)."
            .into(),
    );
    Ok(report)
}
