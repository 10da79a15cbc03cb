//! The wire types (gecko-msgs) as JSON messages with a JSON Schema each: what the MCAP
//! channels carry (schema encoding `jsonschema`, message encoding `json`).
//!
//! One field list per type makes its schema, its writer and its reader, so the three cannot
//! disagree. Numbers are written with the shortest text that reads back to the same `f64`
//! (and read back exactly: serde_json's `float_roundtrip`), so a replay sees bit for bit the
//! state that was recorded. JSON has no infinity or NaN: a non-finite number is written as
//! `null` and read back as NaN (the schemas say which fields can be). Padding is not written.

use serde_json::{json, Map, Value};

use gecko_msgs::{CommandSample, HealthSample, LinkSample, StateSample, TruthSample};

/// Why a message could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// Not JSON, or not an object.
    #[error("not a JSON object: {0}")]
    NotJson(String),
    /// A field is missing or of the wrong type.
    #[error("field {field:?} missing or not {expected}")]
    Field {
        /// The field.
        field: &'static str,
        /// What it should be.
        expected: &'static str,
    },
}

/// One field of a wire type: how it is written, read and described.
pub trait Field: Sized {
    /// Appends the value as JSON.
    fn write(&self, out: &mut Vec<u8>);
    /// Reads the value (None: missing or of the wrong type).
    fn read(v: &Value) -> Option<Self>;
    /// The JSON Schema of the field, with its description.
    fn schema(description: &str) -> Value;
    /// For [`DecodeError::Field`].
    const EXPECTED: &'static str;
}

fn write_f64(v: f64, out: &mut Vec<u8>) {
    if v.is_finite() {
        // Shortest round-trip text (ryu), never an error for a finite f64.
        let _ = serde_json::to_writer(&mut *out, &v);
    } else {
        out.extend_from_slice(b"null");
    }
}

fn read_f64(v: &Value) -> Option<f64> {
    match v {
        Value::Null => Some(f64::NAN),
        Value::Number(n) => n.as_f64(),
        _ => None,
    }
}

impl Field for f64 {
    fn write(&self, out: &mut Vec<u8>) {
        write_f64(*self, out);
    }
    fn read(v: &Value) -> Option<Self> {
        read_f64(v)
    }
    fn schema(description: &str) -> Value {
        json!({"type": "number", "description": description})
    }
    const EXPECTED: &'static str = "a number or null";
}

impl<const N: usize> Field for [f64; N] {
    fn write(&self, out: &mut Vec<u8>) {
        out.push(b'[');
        for (i, x) in self.iter().enumerate() {
            if i > 0 {
                out.push(b',');
            }
            write_f64(*x, out);
        }
        out.push(b']');
    }
    fn read(v: &Value) -> Option<Self> {
        let a = v.as_array().filter(|a| a.len() == N)?;
        let mut out = [0.0; N];
        for (o, x) in out.iter_mut().zip(a) {
            *o = read_f64(x)?;
        }
        Some(out)
    }
    fn schema(description: &str) -> Value {
        json!({
            "type": "array",
            "items": {"type": "number"},
            "minItems": N,
            "maxItems": N,
            "description": description,
        })
    }
    const EXPECTED: &'static str = "an array of numbers of the right length";
}

macro_rules! unsigned_field {
    ($($t:ty),*) => {$(
        impl Field for $t {
            fn write(&self, out: &mut Vec<u8>) {
                let _ = serde_json::to_writer(&mut *out, self);
            }
            fn read(v: &Value) -> Option<Self> {
                v.as_u64().and_then(|x| <$t>::try_from(x).ok())
            }
            fn schema(description: &str) -> Value {
                json!({
                    "type": "integer",
                    "minimum": 0,
                    "maximum": <$t>::MAX,
                    "description": description,
                })
            }
            const EXPECTED: &'static str = concat!("an integer that fits ", stringify!($t));
        }
    )*};
}
unsigned_field!(u8, u32, u64);

impl Field for i64 {
    fn write(&self, out: &mut Vec<u8>) {
        let _ = serde_json::to_writer(&mut *out, self);
    }
    fn read(v: &Value) -> Option<Self> {
        v.as_i64()
    }
    fn schema(description: &str) -> Value {
        json!({"type": "integer", "description": description})
    }
    const EXPECTED: &'static str = "an integer that fits i64";
}

/// A wire type written to MCAP as JSON.
pub trait Record: Sized + Default {
    /// The schema's name (`gecko.StateSample`, ...).
    const SCHEMA_NAME: &'static str;
    /// The JSON Schema (draft 2020-12) of the message.
    fn schema() -> Value;
    /// Appends the message as one JSON object.
    fn to_json(&self, out: &mut Vec<u8>);
    /// Reads a message written by [`Record::to_json`].
    fn from_json(data: &[u8]) -> Result<Self, DecodeError>;
    /// The sample's own time stamp \[ns\], if it has one (the MCAP publish_time).
    fn stamp_ns(&self) -> Option<u64>;
}

fn field_schema<T: Field>(_: &T, description: &str) -> Value {
    T::schema(description)
}

fn read_field<T: Field>(o: &Map<String, Value>, name: &'static str) -> Result<T, DecodeError> {
    o.get(name).and_then(T::read).ok_or(DecodeError::Field {
        field: name,
        expected: T::EXPECTED,
    })
}

macro_rules! record {
    ($ty:ident, $name:literal, $about:literal, stamp: $stamp:expr,
     { $($field:ident: $doc:literal),* $(,)? }) => {
        impl Record for $ty {
            const SCHEMA_NAME: &'static str = $name;

            fn schema() -> Value {
                let d = $ty::default();
                let mut props = Map::new();
                $( props.insert(stringify!($field).into(), field_schema(&d.$field, $doc)); )*
                json!({
                    "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": $name,
                    "description": $about,
                    "type": "object",
                    "properties": props,
                    "required": [$(stringify!($field)),*],
                })
            }

            fn to_json(&self, out: &mut Vec<u8>) {
                out.push(b'{');
                let mut first = true;
                $(
                    if !first {
                        out.push(b',');
                    }
                    first = false;
                    out.extend_from_slice(concat!("\"", stringify!($field), "\":").as_bytes());
                    Field::write(&self.$field, out);
                )*
                let _ = first;
                out.push(b'}');
            }

            // Types without padding have every field listed: the update is then empty.
            #[allow(clippy::needless_update)]
            fn from_json(data: &[u8]) -> Result<Self, DecodeError> {
                let v: Value = serde_json::from_slice(data)
                    .map_err(|e| DecodeError::NotJson(e.to_string()))?;
                let o = v
                    .as_object()
                    .ok_or_else(|| DecodeError::NotJson("not an object".into()))?;
                Ok($ty {
                    $( $field: read_field(o, stringify!($field))?, )*
                    ..Default::default()
                })
            }

            fn stamp_ns(&self) -> Option<u64> {
                let f: fn(&$ty) -> Option<u64> = $stamp;
                f(self)
            }
        }
    };
}

record!(StateSample, "gecko.StateSample",
    "The plant's (or the bridge's) state: what the controller measures.",
    stamp: |s| Some(s.stamp_ns),
{
    seq: "Sequence number, +1 per plant step",
    stamp_ns: "Sample time [ns] (CLOCK_MONOTONIC; in `gecko sim` the simulated time)",
    sim_time_s: "The plant's simulated time of this state [s]",
    y: "y [m]",
    z: "z [m]",
    y_dot: "dy/dt [m/s]",
    z_dot: "dz/dt [m/s]",
    beta: "heading beta [rad]",
    gamma: "pitch gamma [rad]",
    beta_dot: "d beta/dt [rad/s]",
    gamma_dot: "d gamma/dt [rad/s]",
});

record!(CommandSample, "gecko.CommandSample",
    "One controller tick's answer.",
    stamp: |c| (c.publish_ns > 0).then_some(c.publish_ns),
{
    seq: "Sequence number, +1 per command",
    state_seq: "The seq of the state it answers",
    state_stamp_ns: "That state's sample time [ns]",
    publish_ns: "When it was published [ns] (0 in `gecko sim`)",
    tick_lateness_ns: "How late the tick that made it started [ns] (0 in lockstep)",
    thrust_n: "Thrust f [N]",
    torque_nm: "Body torque tau^b [N m]",
    tau_beta: "Filtered virtual input tau_beta~ [rad/s^2]",
    tau_gamma: "Filtered virtual input tau_gamma~ [rad/s^2]",
    accel: "Filtered acceleration along the heading [m/s^2]",
    nominal: "Nominal tau_beta, tau_gamma, acceleration",
    h_obst: "The controller's h_obst of the nearest obstacle [m^2] (null: no obstacle)",
    h_slip: "The controller's h_slip [N]",
    slack: "Joint QP slack",
    reference_m: "The point the tracking law followed [y, z] [m]",
    filter_status: "0 nominal, 1 active, 2 slack, 3 degenerate, 4 infeasible, 5 solver fallback",
    flags: "1 failsafe hold, 2 start-up press, 4 saturated",
});

record!(TruthSample, "gecko.TruthSample",
    "The plant's truth for one step: the safety figures come from here.",
    stamp: |_| None,
{
    seq: "The seq of the state at the start of the step",
    command_seq: "The seq of the command applied (18446744073709551615: the plant's own hold)",
    command_received_ns: "When the plant first saw that command [ns] (0: on an earlier step, or in `gecko sim`)",
    thrust_n: "Applied thrust [N]",
    torque_nm: "Applied body torque [N m]",
    lambda1: "Tangential wheel force lambda1 [N]",
    lambda2: "Normal force lambda2 [N]",
    h_slip: "mu lambda2 - |lambda1| [N]",
    h_obst: "True h_obst of the nearest obstacle [m^2] (null: no obstacle)",
    slide_distance_m: "Total sideways slide [m]",
    slide_speed_m_s: "Sideways slide speed [m/s]",
    slipping: "1: the wheels slid during the step",
    detached: "1: the drone left the wall",
    holding: "1: the plant applied its own hold",
});

record!(HealthSample, "gecko.HealthSample",
    "Health of one process, at 10 Hz.",
    stamp: |h| Some(h.stamp_ns),
{
    node: "1 controller, 2 plant, 3 bridge, 4 sim-autopilot",
    state: "0 starting, 1 running, 2 failsafe, 3 stopping",
    pid: "Process id",
    stamp_ns: "Sample time [ns]",
    ticks: "Loop iterations so far",
    deadline_misses: "Ticks started more than a period late",
    over_budget: "Ticks whose compute exceeded the budget",
    stale_events: "Times the input went stale",
    failsafe_ticks: "Ticks in failsafe / hold",
    rejected: "Input samples rejected",
    worst_lateness_ns: "Worst tick lateness [ns]",
    worst_compute_ns: "Worst compute time [ns]",
    worst_input_age_ns: "Worst input age [ns]",
    last_seq: "The last seq published",
});

record!(LinkSample, "gecko.LinkSample",
    "The MAVLink bridge's link health, at 10 Hz.",
    stamp: |l| Some(l.stamp_ns),
{
    stamp_ns: "Sample time [ns]",
    frames_ok: "Frames received that passed CRC (and signature)",
    crc_errors: "Frames whose CRC did not match",
    unknown_ids: "Frames with a message id outside the dialect",
    seq_lost: "Frames lost (gaps in the sender's sequence)",
    signature_failures: "Frames refused by signing",
    replays: "Signed frames refused as replayed",
    rejected: "Frames whose values were refused",
    commands_sent: "Commands sent to the autopilot",
    clamped: "Commands clamped to the actuator limits",
    hold_sent: "Holds sent by the bridge itself",
    command_stale_events: "Transitions into command stale",
    command_stale_since_ns: "When the newest command stale began [ns] (0: never)",
    link_lost_events: "Transitions into link lost",
    states_published: "State samples published",
    timesync_rtt_ns: "Newest TIMESYNC round trip [ns]",
    timesync_offset_ns: "Newest TIMESYNC offset, autopilot minus ours [ns]",
    peer_refused: "Frames refused by the peer checks",
    peer_address_changes: "Times the peer's address was pinned or changed",
    autopilot_clock_jumps: "Times the autopilot's clock went back or leapt ahead",
    link: "0 waiting, 1 up, 2 lost",
    heartbeat_on: "1: heartbeats are being sent",
});

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<T: Record + PartialEq + std::fmt::Debug>(x: T) {
        let mut buf = Vec::new();
        x.to_json(&mut buf);
        let back =
            T::from_json(&buf).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&buf)));
        assert_eq!(back, x);
    }

    #[test]
    fn every_type_reads_back_bit_for_bit() {
        round_trip(StateSample {
            seq: 7,
            stamp_ns: 123_456_789,
            sim_time_s: 0.007,
            y: 0.1 + 0.2,
            z: -1.0 / 3.0,
            y_dot: 1e-300,
            z_dot: 123456.789e10,
            beta: std::f64::consts::PI,
            gamma: f64::MIN_POSITIVE,
            beta_dot: -0.0,
            gamma_dot: 5e-324,
        });
        round_trip(CommandSample {
            seq: 1,
            state_seq: u64::MAX,
            thrust_n: 9.2,
            torque_nm: [1.0 / 7.0, -2.5, 3e-9],
            nominal: [0.1, 0.2, 0.3],
            reference_m: [1.5, -0.25],
            filter_status: 5,
            flags: 6,
            ..Default::default()
        });
        round_trip(TruthSample {
            command_seq: u64::MAX,
            slipping: 1,
            ..Default::default()
        });
        round_trip(HealthSample {
            node: 3,
            pid: u32::MAX,
            ..Default::default()
        });
        round_trip(LinkSample {
            timesync_offset_ns: -42,
            link: 2,
            ..Default::default()
        });
    }

    #[test]
    fn a_non_finite_number_is_null_and_reads_back_as_nan() {
        let c = CommandSample {
            h_obst: f64::INFINITY,
            ..Default::default()
        };
        let mut buf = Vec::new();
        c.to_json(&mut buf);
        let text = String::from_utf8_lossy(&buf).to_string();
        assert!(text.contains("\"h_obst\":null"), "{text}");
        assert!(serde_json::from_slice::<Value>(&buf).is_ok());
        assert!(CommandSample::from_json(&buf).unwrap().h_obst.is_nan());
    }

    #[test]
    fn a_missing_or_mistyped_field_is_an_error_that_names_it() {
        let e = StateSample::from_json(br#"{"seq": 1}"#).unwrap_err();
        assert!(e.to_string().contains("stamp_ns"), "{e}");
        let e = StateSample::from_json(br#"{"seq": "one"}"#).unwrap_err();
        assert!(e.to_string().contains("\"seq\""), "{e}");
        assert!(StateSample::from_json(b"[1,2]").is_err());
        assert!(StateSample::from_json(b"\x89MCAP").is_err());
    }

    #[test]
    fn the_schema_lists_every_written_field_as_required() {
        let s = CommandSample::schema();
        let props = s["properties"].as_object().unwrap();
        let mut buf = Vec::new();
        CommandSample::default().to_json(&mut buf);
        let v: Value = serde_json::from_slice(&buf).unwrap();
        let written: Vec<&String> = v.as_object().unwrap().keys().collect();
        assert_eq!(written.len(), props.len());
        for k in written {
            assert!(props.contains_key(k), "{k} not in the schema");
        }
        assert_eq!(s["required"].as_array().unwrap().len(), props.len());
        assert_eq!(props["torque_nm"]["maxItems"], 3);
    }
}
