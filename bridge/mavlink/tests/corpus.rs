//! Feeds the fixed corpus of bad link input (bridge/mavlink/fuzz/corpus/receive, written by
//! `cargo run -p gecko-mavlink --example make_corpus`, grown by `cargo fuzz`) to the receive
//! path: nothing panics, every refused frame is counted under its reason, and good frames
//! mixed with garbage still pass.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use gecko_mavlink::codec::{Decoder, RxCounters};

const KEY: [u8; 32] = [0x42; 32];

/// Runs one corpus input the way the fuzz target does.
fn feed(data: &[u8]) -> (RxCounters, u64) {
    let (&mode, rest) = data.split_first().unwrap_or((&0, &[]));
    let mut d = Decoder::new((mode & 1 == 1).then_some(KEY));
    let mut frames = 0;
    if mode & 2 == 0 {
        // Datagrams of (mode >> 2) bytes; 0: the whole input is one datagram.
        let size = match usize::from(mode >> 2) {
            0 => rest.len().max(1),
            n => n,
        };
        for dgram in rest.chunks(size) {
            d.push_datagram(dgram, &mut |_| frames += 1);
        }
    } else {
        for c in rest.chunks(usize::from(mode >> 2).max(1)) {
            d.push_stream(c, &mut |_| frames += 1);
        }
    }
    (d.counters, frames)
}

fn corpus() -> Vec<(String, Vec<u8>)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/receive");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read(&p).unwrap())
        })
        .collect()
}

#[test]
fn every_corpus_input_is_survived_and_accounted_for() {
    let files = corpus();
    assert!(files.len() >= 12, "corpus missing: {}", files.len());
    for (name, data) in &files {
        let (c, frames) = feed(data);
        assert_eq!(frames, c.frames_ok, "{name}");
        let counted = c.frames_ok
            + c.crc_errors
            + c.unknown_ids
            + c.bad_flags
            + c.signature_failures
            + c.decode_errors
            + c.truncated
            + c.v1_refused
            + c.junk_bytes;
        assert!(counted <= data.len() as u64, "{name}: {c:?}");
    }
}

#[test]
fn each_kind_of_bad_frame_is_counted_under_its_reason() {
    let by_name: std::collections::HashMap<_, _> = corpus().into_iter().collect();
    let run = |n: &str| feed(by_name.get(n).unwrap_or_else(|| panic!("no {n}.bin")));
    let (c, f) = run("truncated");
    assert_eq!((c.truncated, f), (1, 0), "{c:?}");
    let (c, f) = run("bad_crc");
    assert_eq!((c.crc_errors, f), (1, 0), "{c:?}");
    let (c, f) = run("unknown_id");
    assert_eq!((c.unknown_ids, f), (1, 0), "{c:?}");
    let (c, f) = run("bad_flags");
    assert_eq!((c.bad_flags, f), (1, 0), "{c:?}");
    let (c, f) = run("unsigned_to_signing_decoder");
    assert_eq!((c.signature_failures, f), (1, 0), "{c:?}");
    let (c, f) = run("wrong_key");
    assert_eq!((c.signature_failures, f), (1, 0), "{c:?}");
    // The same signed frame twice: both are stamped when the corpus was made, before this
    // decoder started, so both are refused as replays (a missing signing state means "from
    // now"), never as bad signatures.
    let (c, f) = run("replay");
    assert_eq!((c.replays, c.signature_failures, f), (2, 0, 0), "{c:?}");
    let (c, f) = run("huge_len_cut");
    assert_eq!((c.truncated, f), (1, 0), "{c:?}");
    let (_, f) = run("markers_only");
    assert_eq!(f, 0);
    let (c, f) = run("noise_then_good");
    assert_eq!(f, 3, "{c:?}");
}
