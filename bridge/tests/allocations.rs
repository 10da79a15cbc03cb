//! The bridge's hot path allocates nothing: a counting global allocator around the node's
//! updates and the ports' framing (decoding the autopilot's bytes, encoding what the node
//! sends) over two seconds of stepped time with every job and watchdog firing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use gecko_bridge::{BridgeInputs, BridgeNode, BridgeOutputs};
use gecko_control::WallState;
use gecko_mavlink::codec::{Decoder, Encoder};
use gecko_mavlink::frames::WallFrame;
use gecko_mavlink::messages;
use gecko_msgs::CommandSample;
use gecko_runtime::executor::{Node, Step, Tick};
use gecko_runtime::Received;

struct Counting;

thread_local! {
    /// Per thread, so that tests running in parallel do not count each other.
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

fn counted() {
    // try_with: the slot may be gone while a thread is being torn down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards to the system allocator and only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        counted();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const MS: u64 = 1_000_000;
const POLL: u64 = 50_000;

/// Encodes every message `out` asks for, as the ports do before sending.
fn encode_all(encoder: &mut Encoder, out: &BridgeOutputs) -> usize {
    let mut bytes = 0;
    for a in out.timesync_answers.as_slice() {
        bytes += encoder.encode(&a.message()).len();
    }
    if let Some(c) = &out.command {
        bytes += encoder.encode(&c.message()).len();
    }
    if out.heartbeat {
        bytes += encoder.encode(&messages::bridge_heartbeat()).len();
    }
    if let Some(r) = &out.timesync_request {
        bytes += encoder.encode(&r.message()).len();
    }
    bytes
}

#[test]
fn updates_and_framing_allocate_nothing_after_start_up() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/hil-udp.toml");
    let scenario = gecko_config::Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
    let mut node = BridgeNode::new(&scenario).unwrap_or_else(|e| panic!("{e}"));
    let mut inputs = BridgeInputs {
        link_open: true,
        ..Default::default()
    };
    let mut autopilot = Encoder::new(1, 1, None, 0);
    let mut decoder = Decoder::new(None);
    let mut bridge = Encoder::new(1, 191, None, 0);
    let frame = WallFrame::new(90f64.to_radians());
    let t0 = 1_000 * MS;
    let (mut counted, mut states, mut holds, mut bytes) = (0, 0, 0, 0);
    for k in 0..(2_000 * MS / POLL) {
        let now = t0 + k * POLL;
        // Outside the count: what the autopilot and the controller send this tick.
        let mut wire: Vec<Vec<u8>> = Vec::new();
        if k % (500 * MS / POLL) == 0 {
            wire.push(
                autopilot
                    .encode(&messages::autopilot_heartbeat(false))
                    .to_vec(),
            );
            let request = messages::timesync_request(now as i64, 1, 191);
            wire.push(autopilot.encode(&request).to_vec());
        }
        if k % (MS / POLL) == 0 {
            let ms = (k * POLL / MS) as u32;
            let x = WallState {
                y: 0.001 * f64::from(ms),
                z: 0.5,
                gamma: 0.2,
                ..Default::default()
            };
            let (att, pos) = messages::state_messages(&frame, &x, ms);
            wire.push(autopilot.encode(&att).to_vec());
            wire.push(autopilot.encode(&pos).to_vec());
        }
        // The controller is silent from 1.0 s to 1.2 s: the bridge holds.
        let silent = (1_000 * MS..1_200 * MS).contains(&(k * POLL));
        if k % (MS / POLL) == 0 && !silent {
            inputs.commands.push(Received {
                payload: CommandSample {
                    publish_ns: now,
                    state_seq: states,
                    thrust_n: 9.0,
                    ..Default::default()
                },
                origin: 1,
                received_ns: now,
            });
        }
        let before = allocations();
        for datagram in &wire {
            decoder.push_datagram(datagram, &mut |f| inputs.frames.push(f, now));
        }
        let tick = Tick {
            now_ns: now,
            lateness_ns: 0,
        };
        let out = match node.update(tick, &mut inputs) {
            Ok(Step::Publish(out)) => out,
            Ok(_) => panic!("the bridge always publishes"),
            Err(e) => match e {},
        };
        bytes += encode_all(&mut bridge, &out);
        counted += allocations() - before;
        states += out.states.len() as u64;
        holds += u64::from(out.command.is_some_and(|c| c.hold));
    }
    assert_eq!(counted, 0, "allocations in the bridge's hot path");
    // Every job ran: states, holds, and bytes for the autopilot.
    assert_eq!(states, 2_000);
    // Slots at 1 ms; the command of 999 ms is stale from the slot of 1020 ms to 1199 ms.
    assert_eq!(holds, 180);
    assert!(bytes > 100_000, "{bytes} bytes sent");
    assert_eq!(node.link_sample().command_stale_events, 1);
}
