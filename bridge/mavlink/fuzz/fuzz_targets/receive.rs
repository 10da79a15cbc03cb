//! Fuzzes the bridge's receive path: arbitrary bytes as UDP datagrams and as a serial stream
//! split anywhere, with and without signing. The decoder must never panic, and every byte
//! must be accounted for (a frame, a counted bad frame, or junk).
#![no_main]

use gecko_mavlink::codec::{Decoder, RxCounters};
use libfuzzer_sys::fuzz_target;

const KEY: [u8; 32] = [0x42; 32];

fn accounted(c: &RxCounters) -> u64 {
    c.frames_ok
        + c.crc_errors
        + c.unknown_ids
        + c.bad_flags
        + c.signature_failures
        + c.decode_errors
        + c.truncated
        + c.v1_refused
        + c.junk_bytes
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let key = (mode & 1 == 1).then_some(KEY);
    let mut d = Decoder::new(key);
    let mut frames = 0u64;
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
        let chunk = usize::from(mode >> 2).max(1);
        for c in rest.chunks(chunk) {
            d.push_stream(c, &mut |_| frames += 1);
        }
    }
    assert_eq!(frames, d.counters.frames_ok);
    // Nothing is counted that did not arrive: at most one count per byte.
    assert!(accounted(&d.counters) <= rest.len() as u64);
});
