//! `gecko sweep --shard K/N` and `gecko sweep merge` through the binary: N shard processes
//! run at once into their own directories, and their merge is the unsharded run to the
//! byte; the merge's refusals and --shard's errors as a user sees them.

#[path = "campaign/common.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::{assert_same_outputs, finished, gecko_in, short_ranges, unsharded};

fn s(p: &Path) -> &str {
    p.to_str().unwrap_or_else(|| panic!("{}", p.display()))
}

/// Starts the N shards of the campaign `args` at once, shard K into `root/shard-K`, and
/// waits for all of them.
fn run_shards(root: &Path, args: &[&str], count: usize) -> Vec<PathBuf> {
    let dirs: Vec<PathBuf> = (0..count)
        .map(|k| root.join(format!("shard-{k}")))
        .collect();
    let children: Vec<_> = dirs
        .iter()
        .enumerate()
        .map(|(k, dir)| {
            Command::new(gecko_testkit::gecko_exe())
                .arg("sweep")
                .args(args)
                .args(["--shard", &format!("{k}/{count}"), "--out", s(dir)])
                .arg("--threads")
                .arg("1")
                .env("RUST_LOG", "warn")
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap_or_else(|e| panic!("{e}"))
        })
        .collect();
    for (k, c) in children.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap_or_else(|e| panic!("{e}"));
        finished(&o, &format!("shard {k}/{count}"));
    }
    dirs
}

fn merge(out: &Path, dirs: &[PathBuf]) -> std::process::Output {
    let mut args = vec!["sweep", "merge", "--out", s(out)];
    args.extend(dirs.iter().map(|d| s(d)));
    gecko_in(&gecko_testkit::repo(), &args)
}

#[test]
fn merged_shards_are_the_unsharded_run_byte_for_byte() {
    let root = gecko_testkit::scratch("shard-merge");
    let ranges = short_ranges(&root);
    let config = gecko_testkit::config_path("paper.toml");
    let campaign = [
        "--config",
        s(&config),
        "--ranges",
        s(&ranges),
        "--n",
        "7",
        "--seed",
        "4",
    ];
    let out = root.join("out");
    let reference = root.join("unsharded");
    unsharded(&gecko_testkit::repo(), &campaign, &out, &reference);
    let csv = std::fs::read_to_string(reference.join("scenarios.csv")).unwrap();
    assert_eq!(csv.lines().count(), 8, "{csv}");

    for count in [1usize, 3] {
        let dirs = run_shards(&root.join(format!("n{count}")), &campaign, count);
        for (k, d) in dirs.iter().enumerate() {
            assert!(d.join("shard.json").exists(), "shard {k}: no shard.json");
            assert!(!d.join("shard.json.partial").exists());
            let json: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(d.join("sweep.json")).unwrap())
                    .unwrap();
            assert_eq!(json["shard"], format!("{k}/{count}"));
            let own = (k..7).step_by(count).count();
            assert_eq!(json["n"], own, "shard {k}/{count}");
        }
        // Given in any order.
        let mut given = dirs.clone();
        given.reverse();
        let m = merge(&out, &given);
        finished(&m, &format!("the merge of {count}"));
        let said = String::from_utf8_lossy(&m.stdout);
        assert!(
            said.contains(&format!("merged {count} shard(s) of seed 4")),
            "{said}"
        );
        assert_same_outputs(&reference, &out);
        let timing: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("timing.json")).unwrap())
                .unwrap();
        let runs = timing["runs"].as_array().unwrap();
        assert_eq!(runs.len(), count);
        for (k, r) in runs.iter().enumerate() {
            assert_eq!(r["shard"], format!("{k}/{count}"));
            assert_eq!(r["threads"], 1);
            assert!(r["elapsed_s"].as_f64().unwrap() > 0.0);
        }
        std::fs::remove_dir_all(&out).unwrap();
    }
}

/// Exit 2 and a message holding each of `expect`.
fn refused(o: &std::process::Output, expect: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    for e in expect {
        assert!(err.contains(e), "{e:?} not in: {err}");
    }
}

#[test]
fn merge_refuses_other_campaigns_duplicates_missing_and_corrupt_shards() {
    let root = gecko_testkit::scratch("shard-refusals");
    let ranges = short_ranges(&root);
    let config = gecko_testkit::config_path("paper.toml");
    let campaign = |seed: &'static str| {
        vec![
            "--config".to_string(),
            s(&config).to_string(),
            "--ranges".to_string(),
            s(&ranges).to_string(),
            "--n".to_string(),
            "3".to_string(),
            "--seed".to_string(),
            seed.to_string(),
            "--no-plots".to_string(),
        ]
    };
    let args: Vec<String> = campaign("4");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let d = run_shards(&root.join("a"), &args, 3);
    let other: Vec<String> = campaign("5");
    let other: Vec<&str> = other.iter().map(String::as_str).collect();
    let o = run_shards(&root.join("b"), &other, 3);
    let out = root.join("merged");

    // The three of one campaign merge.
    finished(&merge(&out, &d), "the good merge");
    refused(
        &merge(&out, &[d[0].clone(), d[2].clone()]),
        &["missing shard(s) 1/3"],
    );
    refused(
        &merge(
            &out,
            &[d[0].clone(), d[1].clone(), d[1].clone(), d[2].clone()],
        ),
        &["shard 1/3 is given twice", s(&d[1])],
    );
    refused(
        &merge(&out, &[d[0].clone(), o[1].clone(), d[2].clone()]),
        &[
            "(shard 1/3) is not from the campaign of",
            "seed: 4 vs 5",
            s(&o[1]),
        ],
    );
    // Another N.
    let two = run_shards(&root.join("c"), &args, 2);
    refused(
        &merge(&out, &[d[0].clone(), two[1].clone(), d[2].clone()]),
        &["is shard 1/2 but", "is shard 0/3"],
    );
    // A shard that never finished, and a shard.json cut short.
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    refused(
        &merge(&out, &[d[0].clone(), empty.clone(), d[2].clone()]),
        &["cannot read", "empty/shard.json", "did it finish"],
    );
    let cut = root.join("cut");
    std::fs::create_dir_all(&cut).unwrap();
    let text = std::fs::read_to_string(d[1].join("shard.json")).unwrap();
    std::fs::write(cut.join("shard.json"), &text[..text.len() - 40]).unwrap();
    refused(
        &merge(&out, &[d[0].clone(), cut.clone(), d[2].clone()]),
        &["cut/shard.json is corrupt: not JSON"],
    );
    // Not into a shard's own directory.
    refused(&merge(&d[1], &d), &["is one of the shard directories"]);
    // A shard run again into a directory removes the shard.json there first, so that one
    // that fails (here: scenarios.csv cannot be written) leaves none.
    let stale = root.join("stale");
    std::fs::create_dir_all(stale.join("scenarios.csv")).unwrap();
    std::fs::copy(d[0].join("shard.json"), stale.join("shard.json")).unwrap();
    let mut all = vec!["sweep"];
    all.extend_from_slice(&args);
    all.extend_from_slice(&["--shard", "0/3", "--out", s(&stale)]);
    refused(&gecko_in(&root, &all), &["scenarios.csv"]);
    assert!(
        !stale.join("shard.json").exists(),
        "the stale shard.json is still there"
    );
    // merge needs its shards and --out; it takes no sweep flags.
    refused(
        &gecko_in(&root, &["sweep", "merge", "--out", s(&out)]),
        &["SHARD_DIR"],
    );
    refused(&gecko_in(&root, &["sweep", "merge", s(&d[0])]), &["--out"]);
    refused(
        &gecko_in(
            &root,
            &["sweep", "--n", "3", "merge", "--out", s(&out), s(&d[0])],
        ),
        &["cannot be used with"],
    );
}

#[test]
fn bad_shards_are_refused_with_clear_errors() {
    let root = gecko_testkit::scratch("shard-args");
    let config = gecko_testkit::config_path("paper.toml");
    let out = root.join("o");
    let run = |shard: &str, n: &str| {
        gecko_in(
            &root,
            &[
                "sweep",
                "--config",
                s(&config),
                "--n",
                n,
                "--shard",
                shard,
                "--out",
                s(&out),
            ],
        )
    };
    refused(
        &run("3/3", "9"),
        &["'3/3'", "out of range for 3 shard(s)", "0 to 2"],
    );
    refused(&run("0/0", "9"), &["'0/0'", "must be at least 1"]);
    refused(&run("a/b", "9"), &["'a/b'", "expected K/N"]);
    refused(&run("1", "9"), &["expected K/N"]);
    refused(&run("0/4", "3"), &["--shard 0/4", "use at most N = 3"]);
    refused(
        &gecko_in(
            &root,
            &[
                "sweep",
                "--config",
                s(&config),
                "--shard",
                "0/2",
                "--only",
                "7",
            ],
        ),
        &["'--shard <K/N>' cannot be used with '--only <ONLY>'"],
    );
    assert!(!out.exists(), "a refused sweep wrote {}", out.display());
}
