//! Writes the fixed corpus of bad link input to `bridge/mavlink/fuzz/corpus/receive/` (the seed
//! corpus of the fuzz target, and the input of `tests/corpus.rs`):
//! `cargo run -p gecko-mavlink --example make_corpus`.
//!
//! Each file is one fuzz input: a mode byte (bit 0: the decoder verifies signatures with
//! [`KEY`]; bit 1: a stream rather than datagrams; bits 2..: the size of each stream chunk or
//! datagram, 0 for one datagram of everything) and the bytes.

use gecko_mavlink::codec::Encoder;
use gecko_mavlink::messages;

/// The key the signed corpus files are made and checked with.
pub const KEY: [u8; 32] = [0x42; 32];

fn main() -> std::io::Result<()> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/receive");
    std::fs::create_dir_all(&dir)?;
    let hb = messages::autopilot_heartbeat(false);
    let ts = messages::timesync_request(123, 1, 1);
    let mut plain = Encoder::new(1, 1, None, 0);
    let mut signed = Encoder::new(1, 1, Some(KEY), 1);
    let good: Vec<u8> = plain.encode(&hb).to_vec();
    let good_signed: Vec<u8> = signed.encode(&ts).to_vec();
    let stream = |chunk: u8, signed: bool| (chunk << 2) | 2 | u8::from(signed);
    let mut files: Vec<(&str, u8, Vec<u8>)> = Vec::new();

    let mut x = 0x2545_f491_4f6c_dd1du64;
    let mut noise = Vec::new();
    for i in 0..4096 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        noise.push(if i % 37 == 0 { 0xFD } else { (x >> 32) as u8 });
    }
    files.push(("random", stream(7, false), noise.clone()));
    files.push(("truncated", 0, good[..good.len() - 4].to_vec()));
    let mut bad_crc = good.clone();
    let n = bad_crc.len();
    bad_crc[n - 2] ^= 0x01;
    files.push(("bad_crc", 0, bad_crc));
    let mut unknown = good.clone();
    unknown[7] = 0x99; // message id 0x99_99_00: not in common
    unknown[8] = 0x99;
    files.push(("unknown_id", 0, unknown));
    let mut bad_flags = good.clone();
    bad_flags[2] = 0x80;
    files.push(("bad_flags", 0, bad_flags));
    files.push(("unsigned_to_signing_decoder", 1, good.clone()));
    let mut wrong_key = Encoder::new(1, 1, Some([0x43; 32]), 1);
    files.push(("wrong_key", 1, wrong_key.encode(&hb).to_vec()));
    // The same signed frame twice in one stream: the second is a replay.
    files.push((
        "replay",
        stream(64, true),
        [good_signed.clone(), good_signed.clone()].concat(),
    ));
    // A marker claiming a 255-byte payload, then nothing.
    files.push(("huge_len_cut", 0, vec![0xFD, 0xFF, 0, 0, 0, 1, 1, 0, 0, 0]));
    files.push(("markers_only", stream(1, false), vec![0xFD; 600]));
    files.push(("empty_datagram", 0, Vec::new()));
    // Noise, then good frames split one byte at a time: the good ones must pass.
    let mut mixed = noise[..300].to_vec();
    // A stray marker claims 16 bytes of payload over each good frame's start. A frame that
    // a stray candidate overlaps is found once the candidate's bytes have all arrived (and
    // failed), so 32 idle bytes end the stream.
    for m in [&hb, &ts, &hb] {
        mixed.extend_from_slice(&[0xFD, 0x10, 0x00]);
        mixed.extend_from_slice(plain.encode(m));
    }
    mixed.extend_from_slice(&[0x55; 32]);
    files.push(("noise_then_good", stream(1, false), mixed));
    for (name, mode, bytes) in files {
        let mut data = vec![mode];
        data.extend_from_slice(&bytes);
        std::fs::write(dir.join(format!("{name}.bin")), data)?;
    }
    println!("wrote {}", dir.display());
    Ok(())
}
