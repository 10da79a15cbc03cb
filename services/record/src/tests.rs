use std::io::Cursor;

use gecko_msgs::{CommandSample, HealthSample, StateSample};

use crate::reader;
use crate::replay::replay;
use crate::writer::{topics, McapWriter};

fn bytes_of(f: impl FnOnce(&mut McapWriter<Cursor<Vec<u8>>>)) -> Vec<u8> {
    let mut w = McapWriter::new(Cursor::new(Vec::new())).unwrap();
    f(&mut w);
    w.finish().unwrap().into_inner()
}

fn state(seq: u64) -> StateSample {
    StateSample {
        seq,
        stamp_ns: seq * 1_000_000,
        sim_time_s: seq as f64 * 1e-3,
        y: 0.1 * seq as f64,
        z: 1.0 / 3.0,
        ..Default::default()
    }
}

#[test]
fn a_recording_reads_back_as_written_with_channels_added_as_they_come() {
    let bytes = bytes_of(|w| {
        for k in 0..5000 {
            w.write(topics::STATE, k * 1_000_000, &state(k)).unwrap();
            let c = CommandSample {
                seq: k + 1,
                state_seq: k,
                thrust_n: 0.1 + k as f64 / 7.0,
                ..Default::default()
            };
            w.write(topics::COMMAND, k * 1_000_000 + 5, &c).unwrap();
            if k % 100 == 0 {
                w.write(topics::HEALTH, k * 1_000_000, &HealthSample::default())
                    .unwrap();
            }
        }
    });
    let s = reader::read(&bytes).unwrap();
    assert_eq!(s.states.len(), 5000);
    assert_eq!(s.commands.len(), 5000);
    assert_eq!(s.states[4321], state(4321));
    assert_eq!(s.commands[10].thrust_n, 0.1 + 10.0 / 7.0);
    let count = |t: &str| s.topics.iter().find(|(n, _)| n == t).map(|(_, n)| *n);
    assert_eq!(count("/health"), Some(50));
    assert_eq!(count("/link"), None);
}

#[test]
fn bad_files_are_errors_that_say_what_is_wrong() {
    let not_mcap = reader::read(b"t_s,y_m\n0.0,1.0\n").unwrap_err().to_string();
    assert!(not_mcap.contains("not an MCAP file"), "{not_mcap}");
    let good = bytes_of(|w| {
        for k in 0..3000 {
            w.write(topics::STATE, k, &state(k)).unwrap();
        }
    });
    for cut in [good.len() / 2, good.len() - 3, 9] {
        let e = reader::read(&good[..cut]).unwrap_err().to_string();
        assert!(e.contains("cut short"), "{cut}: {e}");
    }
    // The end magic is there, the middle is damaged.
    let mut damaged = good.clone();
    let mid = damaged.len() / 2;
    damaged[mid..mid + 64].fill(0xff);
    assert!(reader::read(&damaged).is_err());
    let no_state = bytes_of(|w| {
        w.write(topics::HEALTH, 1, &HealthSample::default())
            .unwrap();
    });
    let e = reader::read(&no_state).unwrap_err().to_string();
    assert!(
        e.contains("no messages on /state") && e.contains("/health (1)"),
        "{e}"
    );
}

#[test]
fn a_state_channel_of_another_type_is_refused() {
    let bytes = bytes_of(|w| {
        w.write(topics::STATE, 1, &HealthSample::default()).unwrap();
    });
    let e = reader::read(&bytes).unwrap_err().to_string();
    assert!(e.contains("not gecko.StateSample"), "{e}");
}

fn scenario() -> gecko_config::Scenario {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/paper.toml");
    let mut s = gecko_config::Scenario::from_file(path).unwrap();
    // 3 s: the start-up press and the first two seconds of the track.
    s.duration_s = 3.0;
    s.goal_time_factor = 1.0;
    s
}

fn sim_recording(s: &gecko_config::Scenario, name: &str) -> reader::Streams {
    let run = gecko_sim::simulate(s).unwrap();
    let dir = std::env::temp_dir().join(format!("gecko-record-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.mcap");
    crate::sim::write_sim(&path, &run.trace, s.controller.dt_s, &s.name).unwrap();
    let streams = reader::read_file(&path).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(streams.states.len(), run.trace.len());
    streams
}

#[test]
fn replaying_a_simulated_run_with_its_config_gives_the_same_commands_bit_for_bit() {
    let s = scenario();
    let rec = sim_recording(&s, "same");
    let r = replay(&s, &rec.states, &rec.commands, 1e-9).unwrap();
    assert_eq!(r.ticks, rec.states.len() as u64);
    assert_eq!(r.compared, rec.states.len() as u64);
    assert_eq!(r.max_command_diff, 0.0, "{r:?}");
    assert_eq!(r.differing_ticks, 0);
    assert!(r.identical);
}

#[test]
fn replaying_with_another_gain_finds_where_the_commands_part() {
    let s = scenario();
    let rec = sim_recording(&s, "gain");
    let mut changed = s.clone();
    changed.controller.gains.kp = [
        s.controller.gains.kp[0] * 2.0,
        s.controller.gains.kp[1] * 2.0,
    ];
    let r = replay(&changed, &rec.states, &rec.commands, 1e-9).unwrap();
    assert!(!r.identical);
    assert!(r.max_command_diff > 1e-6, "{r:?}");
    assert!(r.differing_ticks > 100, "{r:?}");
    let first = r.first_difference.unwrap();
    // The press holds position for its first second: the tracking gain acts after it.
    assert!(
        first.sim_time_s >= 0.0 && first.sim_time_s < 3.0,
        "{first:?}"
    );
}

/// A disk that is full after `room` bytes.
struct FullAfter {
    data: Cursor<Vec<u8>>,
    room: u64,
}

impl std::io::Write for FullAfter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.data.position() + buf.len() as u64 > self.room {
            return Err(std::io::Error::from_raw_os_error(28));
        }
        self.data.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl std::io::Seek for FullAfter {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.data.seek(pos)
    }
}

#[test]
fn a_write_error_ends_the_recording_without_failing_the_writes_and_finish_reports_it() {
    let disk = FullAfter {
        data: Cursor::new(Vec::new()),
        room: 300_000,
    };
    let w = McapWriter::new(disk).unwrap();
    let mut r = crate::RunRecorder::new(w, &[("source", "test")]).unwrap();
    for k in 0..50_000 {
        r.write(topics::STATE, k, &state(k));
    }
    assert!(r.failed());
    assert!(r.messages() < 50_000, "{}", r.messages());
    let e = r.finish().unwrap_err().to_string();
    assert!(e.contains("MCAP"), "{e}");
}
