//! `ipc::run` end to end with real processes: the `ipc_bench` example is the peer executable
//! (`cargo test` builds the examples next to the test binaries).

use std::path::PathBuf;
use std::time::{Duration, Instant};

fn example() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let path = exe.parent()?.parent()?.join("examples").join("ipc_bench");
    path.exists().then_some(path)
}

#[test]
fn run_measures_every_transport_between_two_processes_quickly() {
    let Some(exe) = example() else {
        eprintln!("SKIPPED: the ipc_bench example is not built (run the whole `cargo test -p gecko-bench`)");
        return;
    };
    let start = Instant::now();
    let opts = gecko_bench::ipc::IpcOptions {
        n: 200,
        sizes: vec![64, 4096],
        pin: None,
    };
    let samples = gecko_bench::ipc::run(&opts, &exe).unwrap();
    let took = start.elapsed();
    let names: Vec<&str> = samples.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "iceoryx2 (polling)",
            "iceoryx2 (event, WaitSet)",
            "UDP loopback",
            "Unix datagram",
            "crossbeam channel (threads)",
            "atomic (threads, floor)",
            "iceoryx2 (polling) 64 B",
            "UDP loopback 64 B",
            "iceoryx2 (polling) 4096 B",
            "UDP loopback 4096 B",
        ]
    );
    for s in &samples {
        assert!(
            s.latencies_ns.len() <= 200,
            "{}: {}",
            s.name,
            s.latencies_ns.len()
        );
        assert!(
            s.latencies_ns.len() >= 100,
            "{}: only {}",
            s.name,
            s.latencies_ns.len()
        );
        assert!(
            s.latencies_ns.iter().all(|&l| l > 0 && l < 1_000_000_000),
            "{}",
            s.name
        );
    }
    assert!(took < Duration::from_secs(10), "took {took:?}");
}
