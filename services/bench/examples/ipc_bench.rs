//! `gecko bench ipc` without the gecko CLI: `ipc_bench [--n N] [--sizes 64,4096] [--pin TX,RX]`
//! prints p50/p99 per transport; `ipc_bench bench-peer ipc <args>` is the sending peer.

use std::process::ExitCode;

use clap::Parser;

fn percentile(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i).map_or(f64::NAN, |&v| v as f64 / 1e3)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("bench-peer") {
        // `bench-peer` stands where clap expects the program's name.
        let peer = gecko_bench::PeerArgs::parse_from(&args);
        return match peer.run() {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("bench-peer: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let mut opts = gecko_bench::ipc::IpcOptions {
        n: 20_000,
        sizes: vec![64, 4096],
        pin: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let v = it.next().map(String::as_str).unwrap_or("");
        let list: Vec<usize> = v.split(',').filter_map(|x| x.trim().parse().ok()).collect();
        match a.as_str() {
            "--n" => opts.n = list.first().copied().unwrap_or(opts.n),
            "--sizes" => opts.sizes = list,
            "--pin" if list.len() == 2 => opts.pin = Some((list[0], list[1])),
            _ => {
                eprintln!("usage: ipc_bench [--n N] [--sizes 64,4096] [--pin TX,RX]");
                return ExitCode::FAILURE;
            }
        }
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("cannot find this executable: {e}");
            return ExitCode::FAILURE;
        }
    };
    let start = std::time::Instant::now();
    match gecko_bench::ipc::run(&opts, &exe) {
        Ok(samples) => {
            println!(
                "{:<34} {:>8} {:>7} {:>9} {:>9} {:>9} {:>9}",
                "transport", "bytes", "n", "p50 us", "p90 us", "p99 us", "max us"
            );
            for s in samples {
                let mut l = s.latencies_ns.clone();
                l.sort_unstable();
                println!(
                    "{:<34} {:>8} {:>7} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                    s.name,
                    s.payload_bytes,
                    l.len(),
                    percentile(&l, 0.5),
                    percentile(&l, 0.9),
                    percentile(&l, 0.99),
                    percentile(&l, 1.0)
                );
            }
            println!("({:.1} s)", start.elapsed().as_secs_f64());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("ipc bench: {e}");
            ExitCode::FAILURE
        }
    }
}
