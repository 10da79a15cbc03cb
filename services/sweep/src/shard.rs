//! Campaigns across machines: `gecko sweep --shard K/N` runs scenarios K, K+N, K+2N, ... of a
//! campaign and writes `shard.json` beside its outputs; `gecko sweep merge` reads the N
//! `shard.json` and gives back the campaign's records in the order of an unsharded run, so
//! that the merged `sweep.json`, `scenarios.csv` and `failures.png` are those of the
//! unsharded run.
//!
//! `shard.json` holds which shard it is, the campaign's identity ([`Campaign`]: seed, n, the
//! base config and ranges with a digest of each as loaded, filter, planner, version and a
//! digest of the executable) and every scenario's draw and summary. Floats are written as
//! strings in Rust's shortest round-trip form (NaN with its bits), so the merge reads back
//! the very bits the shard computed: a JSON number cannot hold inf or NaN, and serde_json's
//! default number parsing does not promise the last bit.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use gecko_control::Obstacle;
use gecko_sim::Summary;
use serde::{Deserialize, Serialize};

use crate::output::Invocation;
use crate::scenario::{Placement, Shape};
use crate::{classify, Drawn, Record};

/// The name of a shard's record file, written last (by rename) so that its presence means
/// the shard finished.
pub const SHARD_FILE: &str = "shard.json";

/// The `format` of [`ShardFile`].
pub const SHARD_FORMAT: &str = "gecko-sweep-shard/2";

/// Shard `index` of `count`: the campaign's scenarios `index`, `index + count`, ...
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Shard {
    /// K, from 0 to `count - 1`.
    pub index: usize,
    /// N, at least 1.
    pub count: usize,
}

/// Why a `K/N` text is not a shard.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShardParseError {
    /// Not two numbers around a slash.
    #[error("expected K/N (shard K of N, K from 0 to N-1, e.g. 0/4), got {0:?}")]
    Syntax(String),
    /// N is 0.
    #[error("the number of shards N must be at least 1, got {0:?}")]
    NoShards(String),
    /// K is not below N.
    #[error("shard index {index} is out of range for {count} shard(s): K goes from 0 to {last}", last = .count - 1)]
    OutOfRange {
        /// K.
        index: usize,
        /// N.
        count: usize,
    },
}

impl Shard {
    /// Shard `index` of `count`, checked as `K/N` is.
    pub fn new(index: usize, count: usize) -> Result<Shard, ShardParseError> {
        if count == 0 {
            return Err(ShardParseError::NoShards(format!("{index}/{count}")));
        }
        if index >= count {
            return Err(ShardParseError::OutOfRange { index, count });
        }
        Ok(Shard { index, count })
    }

    /// The campaign indices of this shard's scenarios out of `n`, in increasing order.
    pub fn indices(self, n: usize) -> impl Iterator<Item = usize> {
        (self.index..n).step_by(self.count)
    }

    /// How many of `n` scenarios this shard runs.
    pub fn len(self, n: usize) -> usize {
        if self.index >= n {
            0
        } else {
            (n - self.index).div_ceil(self.count)
        }
    }

    /// Whether this shard runs none of `n` scenarios.
    pub fn is_empty(self, n: usize) -> bool {
        self.len(n) == 0
    }

    /// The scenario seeds of this shard in a campaign of `n` with seed `sweep_seed`.
    pub fn seeds(self, sweep_seed: u64, n: usize) -> Vec<u64> {
        self.indices(n)
            .map(|i| crate::rng::scenario_seed(sweep_seed, i as u64))
            .collect()
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = ShardParseError;

    fn from_str(s: &str) -> Result<Shard, ShardParseError> {
        let syntax = || ShardParseError::Syntax(s.to_string());
        let (k, n) = s.split_once('/').ok_or_else(syntax)?;
        let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
        if !digits(k) || !digits(n) {
            return Err(syntax());
        }
        let index: usize = k.parse().map_err(|_| syntax())?;
        let count: usize = n.parse().map_err(|_| syntax())?;
        if count == 0 {
            return Err(ShardParseError::NoShards(s.to_string()));
        }
        Shard::new(index, count)
    }
}

impl Serialize for Shard {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Shard {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Shard, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// FNV-1a (64 bit) of `bytes` as `fnv1a64:<16 hex digits>`: a fixed, documented function, so
/// that two machines agree on it (std's hasher is unspecified across releases). It tells
/// inputs apart; it is no defence against a forger.
pub fn digest(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("fnv1a64:{h:016x}")
}

/// What makes shards parts of one campaign: two shards merge only if these are equal.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Campaign {
    /// The sweep's `--seed`.
    pub seed: u64,
    /// The campaign's `--n` (all shards together).
    pub n: usize,
    /// The base config as given (`--config`); reruns name it.
    pub config: PathBuf,
    /// [`digest`] of the loaded base scenario (after `extends` and `--planner`), as the build
    /// prints it with `{:?}`.
    pub config_digest: String,
    /// The ranges file as given (None: the built-in defaults).
    pub ranges: Option<PathBuf>,
    /// [`digest`] of the loaded ranges, as `{:?}` prints them.
    pub ranges_digest: String,
    /// The filter's name.
    pub filter: String,
    /// `--planner on|off` if given.
    pub planner: Option<String>,
    /// The gecko version (the workspace's package version).
    pub version: String,
    /// [`digest`] of the gecko executable that ran the shard.
    pub build: String,
}

impl Campaign {
    /// The campaign's invocation with the outputs in `out` (for the rerun commands).
    pub fn invocation(&self, out: &Path) -> Invocation {
        Invocation {
            config: self.config.clone(),
            ranges: self.ranges.clone(),
            filter: self.filter.clone(),
            planner: self.planner.clone(),
            out: out.to_path_buf(),
        }
    }

    /// Each field in which `self` and `other` differ, as `name: self vs other`.
    pub fn differences(&self, other: &Campaign) -> Vec<String> {
        let fields = |c: &Campaign| match serde_json::to_value(c) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        };
        let (a, b) = (fields(self), fields(other));
        a.iter()
            .filter_map(|(k, va)| {
                let vb = b.get(k).unwrap_or(&serde_json::Value::Null);
                (va != vb).then(|| format!("{k}: {va} vs {vb}"))
            })
            .collect()
    }
}

/// An f64 written as text that reads back to the same bits: Rust's shortest round-trip form
/// (`0.1`, `1e-7`, `inf`, `-inf`, `-0.0`), and NaN as `nan:0x` and its 16 hex digits.
#[derive(Debug, Clone, Copy)]
struct Exact(f64);

impl Serialize for Exact {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if self.0.is_nan() {
            s.collect_str(&format_args!("nan:0x{:016x}", self.0.to_bits()))
        } else {
            s.collect_str(&format_args!("{:?}", self.0))
        }
    }
}

impl<'de> Deserialize<'de> for Exact {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Exact, D::Error> {
        let text = String::deserialize(d)?;
        parse_exact(&text).map(Exact).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "{text:?} is not a float as shard.json writes them (e.g. \"0.25\", \"inf\", \
                 \"nan:0x7ff8000000000000\")"
            ))
        })
    }
}

fn parse_exact(text: &str) -> Option<f64> {
    if let Some(hex) = text.strip_prefix("nan:0x") {
        let v = f64::from_bits(u64::from_str_radix(hex, 16).ok()?);
        return v.is_nan().then_some(v);
    }
    // Only what `{:?}` writes: digits, sign, point, exponent, inf. Rust's parser would also
    // take "NaN" and "infinity", which shard.json never holds.
    let ok = text == "inf"
        || text == "-inf"
        || (!text.is_empty()
            && text
                .bytes()
                .all(|b| b.is_ascii_digit() || matches!(b, b'-' | b'+' | b'.' | b'e')));
    if !ok {
        return None;
    }
    text.parse().ok()
}

/// An obstacle as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredObstacle {
    centre: [Exact; 2],
    radius_m: Exact,
}

/// A [`Drawn`] as stored; the conversions name every field, so a field added to [`Drawn`]
/// does not compile until it is stored too.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredDrawn {
    seed: u64,
    shape: Shape,
    target: String,
    speed_m_s: Exact,
    obstacles: Vec<StoredObstacle>,
    placements: Vec<Placement>,
    mu: Exact,
    mu_kinetic: Exact,
    gamma_d_deg: Exact,
    heading_deg: Exact,
    pitch_deg: Exact,
    path_clearance_m: Exact,
    goal_clearance_m: Exact,
}

impl From<&Drawn> for StoredDrawn {
    fn from(d: &Drawn) -> Self {
        let Drawn {
            seed,
            shape,
            target,
            speed_m_s,
            obstacles,
            placements,
            mu,
            mu_kinetic,
            gamma_d_deg,
            heading_deg,
            pitch_deg,
            path_clearance_m,
            goal_clearance_m,
        } = d;
        StoredDrawn {
            seed: *seed,
            shape: *shape,
            target: target.clone(),
            speed_m_s: Exact(*speed_m_s),
            obstacles: obstacles
                .iter()
                .map(|o| {
                    let Obstacle { centre, radius_m } = *o;
                    StoredObstacle {
                        centre: [Exact(centre[0]), Exact(centre[1])],
                        radius_m: Exact(radius_m),
                    }
                })
                .collect(),
            placements: placements.clone(),
            mu: Exact(*mu),
            mu_kinetic: Exact(*mu_kinetic),
            gamma_d_deg: Exact(*gamma_d_deg),
            heading_deg: Exact(*heading_deg),
            pitch_deg: Exact(*pitch_deg),
            path_clearance_m: Exact(*path_clearance_m),
            goal_clearance_m: Exact(*goal_clearance_m),
        }
    }
}

impl From<StoredDrawn> for Drawn {
    fn from(d: StoredDrawn) -> Self {
        Drawn {
            seed: d.seed,
            shape: d.shape,
            target: d.target,
            speed_m_s: d.speed_m_s.0,
            obstacles: d
                .obstacles
                .iter()
                .map(|o| Obstacle {
                    centre: [o.centre[0].0, o.centre[1].0],
                    radius_m: o.radius_m.0,
                })
                .collect(),
            placements: d.placements,
            mu: d.mu.0,
            mu_kinetic: d.mu_kinetic.0,
            gamma_d_deg: d.gamma_d_deg.0,
            heading_deg: d.heading_deg.0,
            pitch_deg: d.pitch_deg.0,
            path_clearance_m: d.path_clearance_m.0,
            goal_clearance_m: d.goal_clearance_m.0,
        }
    }
}

/// A [`Summary`] as stored; as for [`StoredDrawn`], both conversions name every field.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredSummary {
    duration_s: Exact,
    ticks: u64,
    filter: String,
    min_h_obst: Exact,
    min_h_slip: Exact,
    max_slip_ratio: Exact,
    slip_distance_m: Exact,
    detached: bool,
    diverged: bool,
    diverged_at_s: Option<Exact>,
    final_tracking_error_m: Exact,
    rms_tracking_error_m: Exact,
    peak_thrust_n: Exact,
    peak_torque_nm: Exact,
    filter_active_ticks: u64,
    qp_slack_ticks: u64,
    planner: bool,
    goal_reached: bool,
    time_to_goal_s: Option<Exact>,
    final_goal_distance_m: Exact,
    reachable: bool,
    unreachable_reason: Option<String>,
    nearest_safe_point: Option<[Exact; 2]>,
    nearest_safe_distance_m: Option<Exact>,
    final_safe_point_distance_m: Option<Exact>,
    at_nearest_safe_point: bool,
    target_on_time: bool,
    planned_arrival_s: Exact,
    reachable_in_time: bool,
    longest_stall_s: Exact,
    replans: u64,
}

impl From<&Summary> for StoredSummary {
    fn from(s: &Summary) -> Self {
        let Summary {
            duration_s,
            ticks,
            filter,
            min_h_obst,
            min_h_slip,
            max_slip_ratio,
            slip_distance_m,
            detached,
            diverged,
            diverged_at_s,
            final_tracking_error_m,
            rms_tracking_error_m,
            peak_thrust_n,
            peak_torque_nm,
            filter_active_ticks,
            qp_slack_ticks,
            planner,
            goal_reached,
            time_to_goal_s,
            final_goal_distance_m,
            reachable,
            unreachable_reason,
            nearest_safe_point,
            nearest_safe_distance_m,
            final_safe_point_distance_m,
            at_nearest_safe_point,
            target_on_time,
            planned_arrival_s,
            reachable_in_time,
            longest_stall_s,
            replans,
        } = s;
        StoredSummary {
            duration_s: Exact(*duration_s),
            ticks: *ticks,
            filter: filter.clone(),
            min_h_obst: Exact(*min_h_obst),
            min_h_slip: Exact(*min_h_slip),
            max_slip_ratio: Exact(*max_slip_ratio),
            slip_distance_m: Exact(*slip_distance_m),
            detached: *detached,
            diverged: *diverged,
            diverged_at_s: diverged_at_s.map(Exact),
            final_tracking_error_m: Exact(*final_tracking_error_m),
            rms_tracking_error_m: Exact(*rms_tracking_error_m),
            peak_thrust_n: Exact(*peak_thrust_n),
            peak_torque_nm: Exact(*peak_torque_nm),
            filter_active_ticks: *filter_active_ticks,
            qp_slack_ticks: *qp_slack_ticks,
            planner: *planner,
            goal_reached: *goal_reached,
            time_to_goal_s: time_to_goal_s.map(Exact),
            final_goal_distance_m: Exact(*final_goal_distance_m),
            reachable: *reachable,
            unreachable_reason: unreachable_reason.clone(),
            nearest_safe_point: nearest_safe_point.map(|p| [Exact(p[0]), Exact(p[1])]),
            nearest_safe_distance_m: nearest_safe_distance_m.map(Exact),
            final_safe_point_distance_m: final_safe_point_distance_m.map(Exact),
            at_nearest_safe_point: *at_nearest_safe_point,
            target_on_time: *target_on_time,
            planned_arrival_s: Exact(*planned_arrival_s),
            reachable_in_time: *reachable_in_time,
            longest_stall_s: Exact(*longest_stall_s),
            replans: *replans,
        }
    }
}

impl From<StoredSummary> for Summary {
    fn from(s: StoredSummary) -> Self {
        Summary {
            duration_s: s.duration_s.0,
            ticks: s.ticks,
            filter: s.filter,
            min_h_obst: s.min_h_obst.0,
            min_h_slip: s.min_h_slip.0,
            max_slip_ratio: s.max_slip_ratio.0,
            slip_distance_m: s.slip_distance_m.0,
            detached: s.detached,
            diverged: s.diverged,
            diverged_at_s: s.diverged_at_s.map(|v| v.0),
            final_tracking_error_m: s.final_tracking_error_m.0,
            rms_tracking_error_m: s.rms_tracking_error_m.0,
            peak_thrust_n: s.peak_thrust_n.0,
            peak_torque_nm: s.peak_torque_nm.0,
            filter_active_ticks: s.filter_active_ticks,
            qp_slack_ticks: s.qp_slack_ticks,
            planner: s.planner,
            goal_reached: s.goal_reached,
            time_to_goal_s: s.time_to_goal_s.map(|v| v.0),
            final_goal_distance_m: s.final_goal_distance_m.0,
            reachable: s.reachable,
            unreachable_reason: s.unreachable_reason,
            nearest_safe_point: s.nearest_safe_point.map(|p| [p[0].0, p[1].0]),
            nearest_safe_distance_m: s.nearest_safe_distance_m.map(|v| v.0),
            final_safe_point_distance_m: s.final_safe_point_distance_m.map(|v| v.0),
            at_nearest_safe_point: s.at_nearest_safe_point,
            target_on_time: s.target_on_time,
            planned_arrival_s: s.planned_arrival_s.0,
            reachable_in_time: s.reachable_in_time,
            longest_stall_s: s.longest_stall_s.0,
            replans: s.replans,
        }
    }
}

/// One scenario as stored: its index in the campaign, what was drawn and its summary (the
/// outcome is [`classify`] of the summary, recomputed on reading).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredRecord {
    index: usize,
    drawn: StoredDrawn,
    summary: StoredSummary,
}

impl StoredRecord {
    /// Record `r`, scenario `index` of its campaign.
    pub fn new(index: usize, r: &Record) -> Self {
        StoredRecord {
            index,
            drawn: StoredDrawn::from(&r.drawn),
            summary: StoredSummary::from(&r.outcome.summary),
        }
    }

    /// The scenario's index in its campaign.
    pub fn index(&self) -> usize {
        self.index
    }

    /// The record back, its outcome classified from the summary.
    pub fn into_record(self) -> Record {
        let summary = Summary::from(self.summary);
        Record {
            drawn: Drawn::from(self.drawn),
            outcome: classify(&summary),
        }
    }
}

/// How long a run took and on how many threads: not part of the campaign's results, so kept
/// out of `sweep.json` (which is then a function of the campaign alone).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunTiming {
    /// The shard (None: an unsharded run).
    pub shard: Option<Shard>,
    /// Worker threads.
    pub threads: usize,
    /// Wall time \[s\].
    pub elapsed_s: f64,
}

/// `shard.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardFile {
    /// [`SHARD_FORMAT`].
    pub format: String,
    /// Which shard.
    pub shard: Shard,
    /// The campaign it belongs to.
    pub campaign: Campaign,
    /// How the shard ran.
    pub timing: RunTiming,
    /// Its scenarios, in campaign order.
    pub records: Vec<StoredRecord>,
}

/// Why shards could not be merged.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// No shard directory was given.
    #[error("no shard directories given")]
    NoShards,
    /// A shard's `shard.json` cannot be read.
    #[error(
        "cannot read {file}: {source} (a shard writes shard.json when it has finished: did it \
         finish, and is this its --out?)"
    )]
    Read {
        /// The file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A shard's `shard.json` is not what a shard writes.
    #[error("{file} is corrupt: {reason}")]
    Corrupt {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Two shards were run for different campaigns.
    #[error(
        "{file} (shard {shard}) is not from the campaign of {first_file} (shard {first_shard}): \
         {differences}"
    )]
    DifferentCampaign {
        /// The shard that differs.
        file: PathBuf,
        /// Its shard.
        shard: Shard,
        /// The first shard given.
        first_file: PathBuf,
        /// Its shard.
        first_shard: Shard,
        /// The fields that differ.
        differences: String,
    },
    /// Two shards split the campaign differently.
    #[error(
        "{file} is shard {shard} but {first_file} is shard {first_shard}: all shards of a \
         campaign have the same N"
    )]
    DifferentCount {
        /// The shard that differs.
        file: PathBuf,
        /// Its shard.
        shard: Shard,
        /// The first shard given.
        first_file: PathBuf,
        /// Its shard.
        first_shard: Shard,
    },
    /// One shard was given twice.
    #[error("shard {shard} is given twice: {first} and {second}")]
    Duplicate {
        /// The shard.
        shard: Shard,
        /// The first directory holding it.
        first: PathBuf,
        /// The second.
        second: PathBuf,
    },
    /// Shards are missing.
    #[error("missing shard(s) {}: a merge needs every shard 0 to {} of the campaign", list(.missing), .count - 1)]
    Missing {
        /// The missing shards.
        missing: Vec<Shard>,
        /// N.
        count: usize,
    },
}

fn list(shards: &[Shard]) -> String {
    shards
        .iter()
        .map(Shard::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

impl ShardFile {
    /// The shard file of `records`, shard `shard` of `campaign` (in the order of
    /// [`Shard::indices`]).
    pub fn new(shard: Shard, campaign: Campaign, timing: RunTiming, records: &[Record]) -> Self {
        ShardFile {
            format: SHARD_FORMAT.to_string(),
            shard,
            records: shard
                .indices(campaign.n)
                .zip(records)
                .map(|(i, r)| StoredRecord::new(i, r))
                .collect(),
            campaign,
            timing,
        }
    }

    /// Writes `dir/shard.json` through a temporary file and a rename, so that a shard that
    /// dies while writing leaves no `shard.json`.
    pub fn write(&self, dir: &Path) -> Result<(), crate::SweepError> {
        let file = dir.join(SHARD_FILE);
        let tmp = dir.join(format!("{SHARD_FILE}.partial"));
        let err = |source| crate::SweepError::Write {
            file: file.clone(),
            source,
        };
        let text = serde_json::to_string(self)
            .map_err(std::io::Error::other)
            .map_err(err)?;
        std::fs::write(&tmp, text + "\n").map_err(err)?;
        std::fs::rename(&tmp, &file).map_err(err)
    }

    /// Reads and checks `dir/shard.json`: its format, and that its records are exactly the
    /// shard's scenarios of its campaign, each with the seed the campaign gives it.
    pub fn load(dir: &Path) -> Result<ShardFile, MergeError> {
        let file = dir.join(SHARD_FILE);
        let text = std::fs::read_to_string(&file).map_err(|source| MergeError::Read {
            file: file.clone(),
            source,
        })?;
        let corrupt = |reason: String| MergeError::Corrupt {
            file: file.clone(),
            reason,
        };
        // The format first, so that another version's file says so rather than failing on a
        // field.
        let head: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| corrupt(format!("not JSON: {e}")))?;
        match head.get("format").and_then(|f| f.as_str()) {
            Some(SHARD_FORMAT) => {}
            Some(other) => {
                return Err(corrupt(format!(
                    "format {other:?}, this build reads {SHARD_FORMAT:?}"
                )))
            }
            None => return Err(corrupt(format!("no \"format\": {SHARD_FORMAT:?}"))),
        }
        let s: ShardFile = serde_json::from_value(head).map_err(|e| corrupt(e.to_string()))?;
        let expected: Vec<usize> = s.shard.indices(s.campaign.n).collect();
        if s.records.len() != expected.len() {
            return Err(corrupt(format!(
                "{} scenario(s), shard {} of a campaign of {} has {}",
                s.records.len(),
                s.shard,
                s.campaign.n,
                expected.len()
            )));
        }
        for (r, &i) in s.records.iter().zip(&expected) {
            if r.index != i {
                return Err(corrupt(format!(
                    "scenario index {} where shard {} has {i}",
                    r.index, s.shard
                )));
            }
            let seed = crate::rng::scenario_seed(s.campaign.seed, i as u64);
            if r.drawn.seed != seed {
                return Err(corrupt(format!(
                    "scenario {i} has seed {}, the campaign's seed {} gives it {seed}",
                    r.drawn.seed, s.campaign.seed
                )));
            }
        }
        Ok(s)
    }
}

/// Merged shards: the campaign and its records in the order of an unsharded run.
#[derive(Debug, Clone)]
pub struct Merged {
    /// The campaign.
    pub campaign: Campaign,
    /// Every scenario, in campaign order.
    pub records: Vec<Record>,
    /// Each shard's timing, in shard order.
    pub timings: Vec<RunTiming>,
}

/// Checks that `shards` (each with the directory it came from) are every shard of one
/// campaign, once each, and interleaves their records back into campaign order.
pub fn merge(shards: Vec<(PathBuf, ShardFile)>) -> Result<Merged, MergeError> {
    let Some((first_dir, first)) = shards.first() else {
        return Err(MergeError::NoShards);
    };
    let (first_dir, first_shard, campaign) =
        (first_dir.clone(), first.shard, first.campaign.clone());
    let count = first_shard.count;
    let mut by_index: BTreeMap<usize, (PathBuf, ShardFile)> = BTreeMap::new();
    for (dir, s) in shards {
        let file = dir.join(SHARD_FILE);
        let first_file = first_dir.join(SHARD_FILE);
        if s.shard.count != count {
            return Err(MergeError::DifferentCount {
                file,
                shard: s.shard,
                first_file,
                first_shard,
            });
        }
        let differences = campaign.differences(&s.campaign);
        if !differences.is_empty() {
            return Err(MergeError::DifferentCampaign {
                file,
                shard: s.shard,
                first_file,
                first_shard,
                differences: differences.join("; "),
            });
        }
        if let Some((seen, _)) = by_index.get(&s.shard.index) {
            return Err(MergeError::Duplicate {
                shard: s.shard,
                first: seen.clone(),
                second: dir,
            });
        }
        by_index.insert(s.shard.index, (dir, s));
    }
    let missing: Vec<Shard> = (0..count)
        .filter(|k| !by_index.contains_key(k))
        .map(|index| Shard { index, count })
        .collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing { missing, count });
    }
    let mut slots: Vec<Option<Record>> = vec![None; campaign.n];
    let mut timings = Vec::with_capacity(count);
    for (_, (_, s)) in by_index {
        timings.push(s.timing);
        for r in s.records {
            // `load` checked every index against the shard; this guards a ShardFile built
            // in memory.
            if let Some(slot) = slots.get_mut(r.index) {
                *slot = Some(r.into_record());
            }
        }
    }
    let records = slots
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            r.ok_or_else(|| MergeError::Corrupt {
                file: first_dir.join(SHARD_FILE),
                reason: format!("no shard holds scenario {i}"),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Merged {
        campaign,
        records,
        timings,
    })
}

/// Loads `dirs` ([`ShardFile::load`]) and [`merge`]s them.
pub fn merge_dirs(dirs: &[PathBuf]) -> Result<Merged, MergeError> {
    let shards = dirs
        .iter()
        .map(|d| ShardFile::load(d).map(|s| (d.clone(), s)))
        .collect::<Result<Vec<_>, _>>()?;
    merge(shards)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shard(k: usize, n: usize) -> Shard {
        Shard::new(k, n).unwrap()
    }

    #[test]
    fn shards_partition_the_campaign_in_strides() {
        assert_eq!(shard(1, 3).indices(10).collect::<Vec<_>>(), [1, 4, 7]);
        assert_eq!(shard(0, 3).indices(10).collect::<Vec<_>>(), [0, 3, 6, 9]);
        assert_eq!(shard(0, 1).indices(4).collect::<Vec<_>>(), [0, 1, 2, 3]);
        for n in 0..40 {
            for count in 1..8 {
                let mut seen = vec![0; n];
                for k in 0..count {
                    let s = shard(k, count);
                    let idx: Vec<usize> = s.indices(n).collect();
                    assert_eq!(idx.len(), s.len(n), "{s} of {n}");
                    assert_eq!(s.is_empty(n), idx.is_empty());
                    for i in idx {
                        assert_eq!(i % count, k);
                        seen[i] += 1;
                    }
                }
                assert!(
                    seen.iter().all(|&c| c == 1),
                    "{count} shards of {n}: {seen:?}"
                );
            }
        }
        assert_eq!(shard(4, 5).len(3), 0);
    }

    #[test]
    fn a_shards_seeds_are_the_campaigns_at_its_indices() {
        let all = crate::seeds(7, 11);
        let s = shard(2, 4);
        let expected: Vec<u64> = s.indices(11).map(|i| all[i]).collect();
        assert_eq!(s.seeds(7, 11), expected);
        assert_eq!(expected.len(), 3);
    }

    #[test]
    fn shard_text_is_k_slash_n_and_bad_text_says_why() {
        assert_eq!("2/5".parse::<Shard>(), Ok(shard(2, 5)));
        assert_eq!(shard(2, 5).to_string(), "2/5");
        assert_eq!(
            "3/3".parse::<Shard>(),
            Err(ShardParseError::OutOfRange { index: 3, count: 3 })
        );
        let e = "3/3".parse::<Shard>().unwrap_err().to_string();
        assert!(e.contains("out of range") && e.contains("0 to 2"), "{e}");
        assert!(matches!(
            "0/0".parse::<Shard>(),
            Err(ShardParseError::NoShards(_))
        ));
        assert!(matches!(
            "5/0".parse::<Shard>(),
            Err(ShardParseError::NoShards(_))
        ));
        for bad in [
            "a/b", "1", "", "/", "1/", "/2", "-1/2", "1/-2", "+1/2", " 1/2", "1/2/3", "1.0/2",
        ] {
            assert!(
                matches!(bad.parse::<Shard>(), Err(ShardParseError::Syntax(_))),
                "{bad:?}"
            );
        }
        assert!(matches!(
            "99999999999999999999999/2".parse::<Shard>(),
            Err(ShardParseError::Syntax(_))
        ));
        let j = serde_json::to_string(&shard(1, 3)).unwrap();
        assert_eq!(j, "\"1/3\"");
        assert!(serde_json::from_str::<Shard>("\"3/3\"").is_err());
    }

    #[test]
    fn floats_read_back_to_the_same_bits() {
        let values = [
            0.1 + 0.2,
            -0.0,
            0.0,
            5e-324,
            f64::MIN_POSITIVE,
            f64::MAX,
            -f64::MAX,
            1e16,
            123_456.789e-300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -f64::NAN,
            f64::from_bits(0x7ff0_0000_0000_0001),
        ];
        for v in values {
            let text = serde_json::to_string(&Exact(v)).unwrap();
            let back: Exact = serde_json::from_str(&text).unwrap();
            assert_eq!(back.0.to_bits(), v.to_bits(), "{v:?} as {text}");
        }
        for bad in [
            "\"NaN\"",
            "\"infinity\"",
            "\"0x10\"",
            "\"\"",
            "\"1,5\"",
            "0.5",
            "\"nan:0x0\"",
        ] {
            assert!(serde_json::from_str::<Exact>(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_digest_is_fnv1a_64() {
        // The published FNV-1a 64 test vectors.
        assert_eq!(digest(b""), "fnv1a64:cbf29ce484222325");
        assert_eq!(digest(b"a"), "fnv1a64:af63dc4c8601ec8c");
        assert_eq!(digest(b"foobar"), "fnv1a64:85944171f73967e8");
    }

    fn campaign(n: usize) -> Campaign {
        Campaign {
            seed: 9,
            n,
            config: PathBuf::from("configs/paper.toml"),
            config_digest: digest(b"paper"),
            ranges: None,
            ranges_digest: digest(b"ranges"),
            filter: "joint".to_string(),
            planner: None,
            version: "0.1.0".to_string(),
            build: digest(b"build"),
        }
    }

    /// Records for a campaign of `n`: drawn from the default ranges, with summaries that
    /// differ in their floats (and an infinity) so that a mix-up would show.
    fn campaign_records(n: usize) -> Vec<Record> {
        let base = gecko_config::Scenario::from_toml(
            include_str!("../../../configs/paper.toml"),
            Path::new("configs/paper.toml"),
        )
        .unwrap();
        let ranges = crate::Ranges::defaults().unwrap();
        crate::seeds(9, n)
            .into_iter()
            .enumerate()
            .map(|(i, seed)| {
                let mut s = crate::test_summary();
                s.min_h_obst = 0.1 / (i as f64 + 3.0);
                s.min_h_slip = if i == 1 { f64::INFINITY } else { 0.7 };
                s.goal_reached = i % 2 == 0;
                s.time_to_goal_s = s.goal_reached.then_some(1.0 / 3.0);
                s.unreachable_reason = (i == 2).then(|| "enclosed, \"really\"".to_string());
                s.reachable = i != 2;
                Record {
                    drawn: crate::generate(&base, &ranges, seed).1,
                    outcome: classify(&s),
                }
            })
            .collect()
    }

    fn shard_file(k: usize, count: usize, c: &Campaign, all: &[Record]) -> ShardFile {
        let s = shard(k, count);
        let mine: Vec<Record> = s.indices(c.n).map(|i| all[i].clone()).collect();
        let timing = RunTiming {
            shard: Some(s),
            threads: 2,
            elapsed_s: 1.5 + k as f64,
        };
        ShardFile::new(s, c.clone(), timing, &mine)
    }

    fn shards(count: usize, c: &Campaign, all: &[Record]) -> Vec<(PathBuf, ShardFile)> {
        (0..count)
            .map(|k| {
                (
                    PathBuf::from(format!("out/shard-{k}")),
                    shard_file(k, count, c, all),
                )
            })
            .collect()
    }

    #[test]
    fn merged_shards_give_back_the_campaign_in_order() {
        let c = campaign(7);
        let all = campaign_records(7);
        for count in [1, 3, 7] {
            let mut given = shards(count, &c, &all);
            given.reverse();
            let m = merge(given).unwrap();
            assert_eq!(m.records, all, "{count} shards");
            assert_eq!(m.campaign, c);
            let order: Vec<Option<Shard>> = m.timings.iter().map(|t| t.shard).collect();
            let expected: Vec<Option<Shard>> = (0..count).map(|k| Some(shard(k, count))).collect();
            assert_eq!(order, expected);
        }
    }

    #[test]
    fn merge_refuses_shards_of_another_campaign_and_names_the_difference() {
        let c = campaign(6);
        let all = campaign_records(6);
        let mut given = shards(3, &c, &all);
        given[2].1.campaign.seed = 10;
        given[2].1.campaign.build = digest(b"other build");
        let e = merge(given).unwrap_err();
        assert!(matches!(e, MergeError::DifferentCampaign { .. }), "{e:?}");
        let text = e.to_string();
        assert!(
            text.contains("out/shard-2/shard.json (shard 2/3)")
                && text.contains("seed: 9 vs 10")
                && text.contains("build: ")
                && !text.contains("config:"),
            "{text}"
        );
        let mut given = shards(3, &c, &all);
        given[1].1.shard = shard(1, 4);
        let e = merge(given).unwrap_err();
        assert!(matches!(e, MergeError::DifferentCount { .. }), "{e:?}");
        assert!(e.to_string().contains("shard 1/4"), "{e}");
    }

    #[test]
    fn merge_refuses_a_shard_given_twice_and_names_both_directories() {
        let c = campaign(6);
        let all = campaign_records(6);
        let mut given = shards(3, &c, &all);
        let again = (PathBuf::from("elsewhere/shard-1"), given[1].1.clone());
        given.push(again);
        let e = merge(given).unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, MergeError::Duplicate { .. }), "{e:?}");
        assert!(
            text.contains("shard 1/3 is given twice: out/shard-1 and elsewhere/shard-1"),
            "{text}"
        );
    }

    #[test]
    fn merge_refuses_missing_shards_and_lists_them() {
        let c = campaign(9);
        let all = campaign_records(9);
        let mut given = shards(4, &c, &all);
        given.remove(3);
        given.remove(1);
        let e = merge(given).unwrap_err();
        assert!(
            matches!(&e, MergeError::Missing { missing, count: 4 } if missing == &[shard(1, 4), shard(3, 4)]),
            "{e:?}"
        );
        assert!(e.to_string().contains("missing shard(s) 1/4, 3/4"), "{e}");
        assert!(matches!(merge(Vec::new()), Err(MergeError::NoShards)));
    }

    /// A fresh directory under the system's temporary directory.
    fn scratch(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("gecko-sweep-shard-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_written_shard_loads_back_to_the_same_records() {
        let c = campaign(5);
        let all = campaign_records(5);
        let root = scratch("roundtrip");
        let mut dirs = Vec::new();
        for k in 0..2 {
            let d = root.join(format!("shard-{k}"));
            std::fs::create_dir_all(&d).unwrap();
            shard_file(k, 2, &c, &all).write(&d).unwrap();
            assert!(!d.join("shard.json.partial").exists());
            dirs.push(d);
        }
        let m = merge_dirs(&dirs).unwrap();
        assert_eq!(m.records, all);
        assert_eq!(m.records[1].outcome.summary.min_h_slip, f64::INFINITY);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn load_refuses_missing_and_corrupt_shard_files() {
        let c = campaign(5);
        let all = campaign_records(5);
        let root = scratch("corrupt");
        let good = serde_json::to_value(shard_file(1, 2, &c, &all)).unwrap();
        let text = serde_json::to_string(&good).unwrap();
        let cases: Vec<(&str, String, &str)> = vec![
            ("truncated", text[..text.len() / 2].to_string(), "not JSON"),
            (
                "format",
                text.replace(SHARD_FORMAT, "gecko-sweep-shard/0"),
                "format \"gecko-sweep-shard/0\"",
            ),
            (
                "no-format",
                text.replace("\"format\"", "\"formats\""),
                "no \"format\"",
            ),
            (
                "float",
                text.replacen("\"mu\":\"", "\"mu\":\"x", 1),
                "is not a float",
            ),
            ("shard", text.replace("\"1/2\"", "\"2/2\""), "out of range"),
            ("field", text.replacen("\"ticks\"", "\"tocks\"", 1), "tocks"),
            (
                "index",
                {
                    let mut v = good.clone();
                    v["records"][0]["index"] = serde_json::json!(0);
                    v.to_string()
                },
                "scenario index 0 where shard 1/2 has 1",
            ),
            (
                "seed",
                {
                    let mut v = good.clone();
                    v["records"][1]["drawn"]["seed"] = serde_json::json!(12345);
                    v.to_string()
                },
                "scenario 3 has seed 12345",
            ),
            (
                "count",
                {
                    let mut v = good.clone();
                    v["records"].as_array_mut().unwrap().pop();
                    v.to_string()
                },
                "1 scenario(s), shard 1/2 of a campaign of 5 has 2",
            ),
        ];
        for (name, body, expect) in cases {
            assert_ne!(body, text, "{name} changed nothing");
            let d = root.join(name);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(SHARD_FILE), body).unwrap();
            let e = ShardFile::load(&d).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, MergeError::Corrupt { .. }), "{name}: {e:?}");
            assert!(
                msg.contains(expect) && msg.contains(&format!("{name}/shard.json")),
                "{name}: {msg}"
            );
        }
        let e = ShardFile::load(&root.join("nothing-here")).unwrap_err();
        assert!(matches!(e, MergeError::Read { .. }), "{e:?}");
        assert!(e.to_string().contains("did it finish"), "{e}");
        // The good text itself loads.
        let d = root.join("good");
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(SHARD_FILE), &text).unwrap();
        assert_eq!(ShardFile::load(&d).unwrap().records.len(), 2);
        let _ = std::fs::remove_dir_all(&root);
    }
}
