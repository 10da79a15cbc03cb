use std::path::Path;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};

use super::link::{collect, Collector, Rx, SenderStatus};
use super::peer::Kind;
use super::*;

fn opts(n: usize, sizes: Vec<usize>) -> IpcOptions {
    IpcOptions {
        n,
        sizes,
        pin: None,
    }
}

/// At most n latencies, at least `min` (UDP may drop on a loaded machine), all plausible.
fn check(name: &str, lat: &[u64], n: usize, min: usize) {
    assert!(lat.len() <= n, "{name}: {} > {n}", lat.len());
    assert!(lat.len() >= min, "{name}: only {} of {n}", lat.len());
    assert!(lat.iter().all(|&l| l > 0), "{name}: a latency is 0");
    // Same machine, same clock: nothing here takes a second.
    assert!(lat.iter().all(|&l| l < 1_000_000_000), "{name}");
}

#[test]
fn the_thread_transports_measure_n_positive_latencies() {
    let plan = Plan::new(&opts(300, vec![]), COMMAND_BYTES);
    // Neither can lose a message: the channel blocks, the atomic hands back.
    for (name, c) in [
        (CROSSBEAM, threads::crossbeam(&plan).unwrap()),
        (ATOMIC, threads::atomic(&plan).unwrap()),
    ] {
        check(name, &c.latencies, 300, 300);
        assert_eq!(c.partial, None, "{name}");
    }
}

/// `bench-peer ipc <args>` as `gecko bench-peer` parses it.
fn parse(args: &[String]) -> Result<crate::PeerArgs, clap::Error> {
    crate::PeerArgs::try_parse_from(
        ["bench-peer", "ipc"]
            .into_iter()
            .map(String::from)
            .chain(args.iter().cloned()),
    )
}

#[test]
fn sender_args_round_trip_through_clap_and_bad_ones_are_errors() {
    let a = SenderArgs {
        kind: Kind::UnixStream,
        size: 4096,
        total: 202,
        period_ns: 32_048,
        cpu: Some(1),
        target: "/tmp/x=y/--stream.sock".into(),
    };
    let round_trip = |a: &SenderArgs| match parse(&a.to_args()).unwrap().role {
        crate::PeerRole::Ipc(b) => b,
        other => panic!("{other:?}"),
    };
    assert_eq!(round_trip(&a), a);
    let b = SenderArgs {
        cpu: None,
        kind: Kind::IceEvent,
        ..a.clone()
    };
    assert_eq!(round_trip(&b), b);
    for kind in Kind::value_variants() {
        let c = SenderArgs {
            kind: *kind,
            ..a.clone()
        };
        assert_eq!(round_trip(&c).kind, *kind);
    }
    assert!(parse(&[]).is_err());
    assert!(parse(&["--kind=carrier-pigeon".into()]).is_err());
    let mut short = a.to_args();
    short[1] = "--size=4".into();
    assert!(parse(&short).is_err());
}

#[test]
fn the_busy_peer_parses_as_the_loop_benchmark_starts_it() {
    let p = crate::PeerArgs::try_parse_from(["bench-peer", "busy", "0.5", "1"]).unwrap();
    assert_eq!(
        p.role,
        crate::PeerRole::Busy {
            seconds: 0.5,
            cpu: Some(1)
        }
    );
    let p = crate::PeerArgs::try_parse_from(["bench-peer", "busy", "2"]).unwrap();
    assert_eq!(
        p.role,
        crate::PeerRole::Busy {
            seconds: 2.0,
            cpu: None
        }
    );
}

#[test]
fn bad_options_are_errors() {
    let exe = Path::new("/nonexistent");
    assert!(matches!(
        run(&opts(0, vec![]), exe),
        Err(IpcError::Options(_))
    ));
    assert!(matches!(
        run(&opts(10, vec![8]), exe),
        Err(IpcError::Options(_))
    ));
}

#[test]
fn a_peer_that_cannot_start_fails_or_sends_nothing_is_an_error_not_a_hang() {
    let start = Instant::now();
    let e = run(&opts(50, vec![]), Path::new("/nonexistent/gecko")).unwrap_err();
    assert!(
        matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::Spawn { .. })),
        "{e}"
    );
    // `false bench-peer ipc ...` exits 1 at once.
    let e = run(&opts(50, vec![]), Path::new("false")).unwrap_err();
    assert!(
        matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::Peer(_))),
        "{e}"
    );
    // `true bench-peer ipc ...` succeeds without sending anything.
    let e = run(&opts(50, vec![]), Path::new("true")).unwrap_err();
    assert!(
        matches!(&e, IpcError::In { source, .. } if matches!(**source, IpcError::NoSamples { received: 0 })),
        "{e}"
    );
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn every_transport_and_size_in_process() {
    let start = Instant::now();
    let n = 200;
    let samples = run_with(&opts(n, vec![64, 4096, 70_000]), &Launcher::Thread).unwrap();
    let names: Vec<&str> = samples.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            ICE_POLL,
            ICE_EVENT,
            UDP,
            UNIX_DGRAM,
            CROSSBEAM,
            ATOMIC,
            "iceoryx2 (polling) 64 B",
            "UDP loopback 64 B",
            "iceoryx2 (polling) 4096 B",
            "UDP loopback 4096 B",
            "iceoryx2 (polling) 70000 B",
            "Unix stream 70000 B",
        ]
    );
    assert_eq!(samples[0].payload_bytes, 168);
    assert_eq!(samples[5].payload_bytes, 8);
    assert_eq!(samples[11].payload_bytes, 70_000);
    for s in &samples {
        check(&s.name, &s.latencies_ns, n, n / 4);
        assert_eq!(s.partial, None, "{}", s.name);
    }
    assert!(
        start.elapsed() < Duration::from_secs(10),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn pinning_to_a_cpu_that_does_not_exist_is_an_error() {
    let plan = Plan::new(
        &IpcOptions {
            n: 10,
            sizes: vec![],
            pin: Some((0, 100_000)),
        },
        COMMAND_BYTES,
    );
    assert!(matches!(threads::atomic(&plan), Err(IpcError::Pin { .. })));
    assert!(matches!(
        threads::crossbeam(&plan),
        Err(IpcError::Pin { .. })
    ));
    // The sender's pinning fails first: its error is the one reported.
    let plan = Plan {
        sender_cpu: Some(100_000),
        receiver_cpu: None,
        ..plan
    };
    assert!(matches!(threads::atomic(&plan), Err(IpcError::Pin { .. })));
    assert!(matches!(
        threads::crossbeam(&plan),
        Err(IpcError::Pin { .. })
    ));
}

/// A receiver that gets message `seq` every `every`, forever; its sender never ends.
struct Trickle {
    seq: u64,
    every: Duration,
    until: u64,
}

impl Rx for Trickle {
    fn step(&mut self, c: &mut Collector) -> Result<(), IpcError> {
        std::thread::sleep(self.every);
        if self.seq < self.until {
            let t = gecko_runtime::now_ns();
            c.push(self.seq, t.saturating_sub(1000), t);
            self.seq += 1;
        }
        Ok(())
    }
}

struct Running;

impl SenderStatus for Running {
    fn ended(&mut self) -> Option<Result<(), String>> {
        None
    }
}

#[test]
fn a_receiver_past_its_budget_keeps_what_it_measured_as_partial() {
    let plan = Plan {
        budget_ns: 50_000_000,
        ..Plan::new(&opts(1000, vec![]), COMMAND_BYTES)
    };
    let mut rx = Trickle {
        seq: 0,
        every: Duration::from_millis(1),
        until: u64::MAX,
    };
    let c = collect(&plan, &mut rx, &mut Running).unwrap();
    let why = c.partial.unwrap_or_default();
    assert!(why.starts_with("timed out after "), "{why}");
    assert!(why.ends_with(" of 1010 messages"), "{why}");
    // 50 ms at one message a ms, 10 of them warm-up: fewer than n, more than none.
    assert!(
        !c.latencies.is_empty() && c.latencies.len() < 100,
        "{}",
        c.latencies.len()
    );
    assert!(c.latencies.iter().all(|&l| l == 1000));
}

#[test]
fn a_receiver_that_hears_nothing_for_a_second_from_a_live_sender_is_partial() {
    let plan = Plan::new(&opts(100, vec![]), COMMAND_BYTES);
    let mut rx = Trickle {
        seq: 0,
        every: Duration::from_millis(1),
        until: 50,
    };
    let c = collect(&plan, &mut rx, &mut Running).unwrap();
    let why = c.partial.unwrap_or_default();
    assert!(
        why.contains("for the next message after 50 of 102"),
        "{why}"
    );
    assert_eq!(c.latencies.len(), 48);
}

#[test]
fn a_thread_transport_out_of_time_reports_partial_and_its_sender_stops() {
    let start = Instant::now();
    for transport in [threads::crossbeam, threads::atomic] {
        let plan = Plan {
            budget_ns: 100_000_000,
            warmup: 2,
            ..Plan::new(&opts(100_000, vec![]), COMMAND_BYTES)
        };
        let c = transport(&plan).unwrap();
        let why = c.partial.unwrap_or_default();
        assert!(why.starts_with("timed out after "), "{why}");
        // 100 ms at 50 us a message (fewer on a loaded machine), 2 of them warm-up.
        assert!(!c.latencies.is_empty() && c.latencies.len() < 100_000);
    }
    // The senders stopped with their receivers (101,000 messages would take 5 s each).
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn a_partial_sample_gets_a_marked_row_and_a_warning_and_keeps_the_reference_ratio() {
    let sample = |name: &str, partial: Option<&str>| Sample {
        name: name.into(),
        payload_bytes: 168,
        latencies_ns: vec![1000, 2000, 3000],
        partial: partial.map(String::from),
    };
    let r = report(
        &opts(20_000, vec![]),
        vec![
            sample(ICE_POLL, Some("timed out after 3 of 20200 messages")),
            sample(CROSSBEAM, None),
        ],
    );
    let names: Vec<&str> = r.rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["iceoryx2 (polling) (partial)", CROSSBEAM]);
    assert_eq!(r.rows[0].n, 3);
    assert_eq!(r.rows[1].ratio_p50, Some(1.0));
    assert_eq!(r.notes.len(), 1);
    assert!(
        r.notes[0].starts_with("warning: iceoryx2 (polling) is partial (timed out after 3 of"),
        "{}",
        r.notes[0]
    );
    assert!(r
        .markdown()
        .contains("| iceoryx2 (polling) (partial) | 3 |"));
    let complete = report(&opts(3, vec![]), vec![sample(ICE_POLL, None)]);
    assert!(complete.notes.is_empty());
    assert_eq!(complete.rows[0].name, ICE_POLL);
    assert_eq!(
        complete.settings,
        [
            ("n".to_string(), "3".to_string()),
            ("pinned".to_string(), "false".to_string())
        ]
    );
}
